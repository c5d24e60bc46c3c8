"""Açıkel & Gökçen Tables 1 and 2, reproduced from their sensor columns, and the filters' behaviour."""

from __future__ import annotations

import random

import pytest

from services.filters import (
    SEED001_EKF_GAIN,
    ExponentialMovingAverage,
    FilterName,
    KalmanFilter1D,
    MedianFilter,
    MovingAverage,
    Seed001Ekf,
    make_filter,
)

# Açıkel & Gökçen Table 1: ten readings of a point at 150 cm, and its "moving average filter" column.
TABLE1_SENSOR = [149.3, 150.3, 152.6, 148.1, 151.2, 150.5, 149.2, 153.1, 149.9, 149.8]
TABLE1_FILTERED = [
    149.3,
    149.657,
    150.708,
    149.777,
    150.285,
    150.362,
    149.947,
    151.073,
    150.654,
    150.349,
]
# Açıkel & Gökçen Table 2: a point at 263 cm; moving-average and "EKF" columns.
TABLE2_SENSOR = [258, 260, 260, 258, 257, 259, 265, 262, 256, 268, 259, 264, 262, 264]
TABLE2_MOVING_AVERAGE = [
    258, 258.714, 259.173, 258.754, 258.128, 258.439, 260.782,
    261.217, 259.354, 262.442, 261.213, 262.208, 262.134, 262.8,
]  # fmt: skip
TABLE2_EKF = [
    258, 258.947368428092, 258.947368428092, 258, 257.526315789483, 258.473684217575,
    261.315789473619, 259.894736842068, 257.052631586010, 262.736842112228,
    258.473684217575, 260.842105263102, 259.894736842068, 260.842105263102,
]  # fmt: skip


def test_table1_is_an_exponential_moving_average() -> None:
    got = ExponentialMovingAverage().trace(TABLE1_SENSOR)
    assert got == pytest.approx(TABLE1_FILTERED, abs=0.002)


def test_table2_moving_average_column_is_the_same_ema() -> None:
    got = ExponentialMovingAverage().trace([float(v) for v in TABLE2_SENSOR])
    assert got == pytest.approx(TABLE2_MOVING_AVERAGE, abs=0.002)


def test_table2_ekf_column_never_advanced_past_the_first_sample() -> None:
    got = Seed001Ekf().trace([float(v) for v in TABLE2_SENSOR])
    assert got == pytest.approx(TABLE2_EKF, abs=0.002)
    # Every row is 258 + K (z - 258): the prior was reset to the first reading each time.
    for z, ekf in zip(TABLE2_SENSOR, TABLE2_EKF, strict=True):
        assert ekf == pytest.approx(258 + SEED001_EKF_GAIN * (z - 258), abs=1e-6)
    # Why its model "occupied a lower area": the final estimate sits below the truth (263).
    assert got[-1] < 261 < ExponentialMovingAverage().estimate([float(v) for v in TABLE2_SENSOR])


def test_equation3_windowed_mean_differs_from_the_tabulated_numbers() -> None:
    got = MovingAverage(10).trace(TABLE1_SENSOR)
    assert got[-1] == pytest.approx(sum(TABLE1_SENSOR) / 10)
    assert abs(got[-1] - TABLE1_FILTERED[-1]) > 0.04  # 150.400 vs 150.349


def test_a_correct_kalman_filter_converges_on_table2() -> None:
    kalman = KalmanFilter1D(measurement_variance=10.0, process_variance=0.0)
    estimate = kalman.estimate([float(v) for v in TABLE2_SENSOR])
    # With no process noise it is the running mean: 260.857 after 14 readings.
    assert estimate == pytest.approx(sum(TABLE2_SENSOR) / len(TABLE2_SENSOR), abs=1e-9)
    assert abs(estimate - 263) < abs(Seed001Ekf().estimate([float(v) for v in TABLE2_SENSOR]) - 263)


def test_median_ignores_an_outlier_that_drags_the_mean() -> None:
    samples = [2.00, 2.01, 1.99, 2.02, 3.40, 2.00, 1.98, 2.01, 2.00, 1.99]
    assert MedianFilter().estimate(samples) == pytest.approx(2.0, abs=0.01)
    assert MovingAverage(10).estimate(samples) > 2.1


def test_filters_reduce_noise_on_emulated_lidar_samples() -> None:
    rng = random.Random(5)
    errors: dict[str, float] = {}
    names: tuple[FilterName, ...] = ("median", "mean", "ema", "kalman")
    for name in names:
        f = make_filter(name)
        total = 0.0
        for _ in range(400):
            samples = [3.0 + rng.gauss(0, 0.0125) for _ in range(10)]
            total += (f.estimate(samples) - 3.0) ** 2
        errors[name] = (total / 400) ** 0.5
    for filter_name, rms in errors.items():
        assert rms < 0.0125, filter_name  # every filter beats a single reading's σ
    assert errors["mean"] < errors["ema"]  # the EMA weights late samples: more noise


def test_bad_filter_parameters() -> None:
    with pytest.raises(ValueError, match="alpha"):
        ExponentialMovingAverage(0.0)
    with pytest.raises(ValueError, match="at least one sample"):
        MedianFilter().estimate([])
    with pytest.raises(ValueError, match="unknown filter"):
        make_filter("lowpass")  # type: ignore[arg-type]
