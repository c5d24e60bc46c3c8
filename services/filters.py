"""Range filters for the N samples taken at each sweep step (Açıkel & Gökçen §2.2.1, Tables 1-2).

Açıkel & Gökçen take ten LIDAR readings per 1° servo step and uses "the last value obtained from
the filter" as the step's range. Its equation 3 is the windowed moving average (the mean of
the last N samples); its tables, however, were produced by something else, which a user
comparing numbers should know:

* **Table 1 and the moving-average column of Table 2** are reproduced, to 0.0005, by an
  exponential moving average seeded with the first sample, ``y_k = y_(k-1) + α (x_k - y_(k-1))``
  with α = 0.3571 (5/14). The windowed mean of Eq. 3 gives other numbers (150.400 instead of
  150.349 for the tenth value of Table 1).
* **The "EKF" column of Table 2** equals ``258 + K (z_k - 258)`` with K = 9/19 for every row:
  a Kalman update whose state never advanced past the first sample (the prior is reset to
  258 before every measurement). Its output is therefore a shrunken copy of each raw reading
  pulled toward the first one, which is why the paper's EKF model "occupied a lower area in
  volume": the true distance was 263 cm, the first reading 258 cm.

:class:`KalmanFilter1D` here is a correct scalar Kalman filter (random-walk state, the
posterior carried to the next step). :class:`MedianFilter` is robust to the occasional
wild return (multipath, an edge) that a mean follows.

Every filter consumes one step's samples and gives one range; :func:`make_filter` builds the
configured one. Units are whatever the samples are in (metres in robotd).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

#: α that reproduces Açıkel & Gökçen's tabulated "moving average" (fit to Tables 1 and 2).
SEED001_ALPHA = 5.0 / 14.0
#: Gain of Açıkel & Gökçen's Table 2 "EKF" column.
SEED001_EKF_GAIN = 9.0 / 19.0

FilterName = Literal["median", "mean", "ema", "kalman"]


class RangeFilter(Protocol):
    """Turns one step's samples into one range; ``trace`` gives the running output."""

    def trace(self, samples: Sequence[float]) -> list[float]: ...

    def estimate(self, samples: Sequence[float]) -> float: ...


class _Traced:
    def estimate(self, samples: Sequence[float]) -> float:
        """The filter's last output over the samples (Açıkel & Gökçen: "the last value")."""
        if not samples:
            raise ValueError("a filter needs at least one sample")
        return self.trace(samples)[-1]

    def trace(self, samples: Sequence[float]) -> list[float]:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass(frozen=True)
class MovingAverage(_Traced):
    """Açıkel & Gökçen Eq. 3: the mean of the last ``window`` samples (fewer at the start)."""

    window: int = 10

    def trace(self, samples: Sequence[float]) -> list[float]:
        out, total = [], 0.0
        for k, x in enumerate(samples):
            total += x
            if k >= self.window:
                total -= samples[k - self.window]
            out.append(total / min(k + 1, self.window))
        return out


@dataclass(frozen=True)
class ExponentialMovingAverage(_Traced):
    """``y_k = y_(k-1) + α (x_k - y_(k-1))``, seeded with the first sample."""

    alpha: float = SEED001_ALPHA

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"EMA alpha {self.alpha} outside (0, 1]")

    def trace(self, samples: Sequence[float]) -> list[float]:
        out: list[float] = []
        for x in samples:
            out.append(x if not out else out[-1] + self.alpha * (x - out[-1]))
        return out


@dataclass(frozen=True)
class KalmanFilter1D(_Traced):
    """Scalar Kalman filter for a constant (slowly wandering) distance.

    :param measurement_variance: the sensor's noise variance (m²); the LIDAR-Lite v3's
        ±2.5 cm below 5 m reads as σ ≈ 1.25 cm, 1.6e-4 m².
    :param process_variance: how much the true range may wander between samples (m²).
    :param initial_variance: variance of the first sample's estimate; None: the
        measurement variance (the first sample is taken as the first estimate).
    """

    measurement_variance: float = 1.6e-4
    process_variance: float = 1e-6
    initial_variance: float | None = None

    def trace(self, samples: Sequence[float]) -> list[float]:
        out: list[float] = []
        x = p = 0.0
        for k, z in enumerate(samples):
            if k == 0:
                x = z
                p = (
                    self.measurement_variance
                    if self.initial_variance is None
                    else self.initial_variance
                )
            else:
                p += self.process_variance  # predict
                gain = p / (p + self.measurement_variance)  # update
                x += gain * (z - x)
                p *= 1.0 - gain
            out.append(x)
        return out


@dataclass(frozen=True)
class Seed001Ekf(_Traced):
    """The filter behind Açıkel & Gökçen's Table 2 "EKF" column, kept to document the finding:
    every output is ``first + K (z_k - first)``; the state never advances."""

    gain: float = SEED001_EKF_GAIN

    def trace(self, samples: Sequence[float]) -> list[float]:
        first = samples[0]
        return [first + self.gain * (z - first) for z in samples]


@dataclass(frozen=True)
class MedianFilter(_Traced):
    """Running median of the samples so far: one wild return cannot move it far."""

    def trace(self, samples: Sequence[float]) -> list[float]:
        return [statistics.median(samples[: k + 1]) for k in range(len(samples))]

    def estimate(self, samples: Sequence[float]) -> float:
        if not samples:
            raise ValueError("a filter needs at least one sample")
        return float(statistics.median(samples))


def make_filter(
    name: FilterName,
    *,
    window: int = 10,
    alpha: float = SEED001_ALPHA,
    measurement_variance: float = 1.6e-4,
    process_variance: float = 1e-6,
) -> RangeFilter:
    """The configured filter (``[filter]`` in the configuration)."""
    if name == "median":
        return MedianFilter()
    if name == "mean":
        return MovingAverage(window)
    if name == "ema":
        return ExponentialMovingAverage(alpha)
    if name == "kalman":
        return KalmanFilter1D(measurement_variance, process_variance)
    raise ValueError(f"unknown filter {name!r}; expected median, mean, ema or kalman")


def finite(values: Iterable[float | None]) -> list[float]:
    """The usable samples: drops None (failed readings) and NaN."""
    return [v for v in values if v is not None and not math.isnan(v)]
