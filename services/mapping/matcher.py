"""Scan-to-map localisation: Gauss-Newton on the interpolated map, coarse to fine.

Toda matched scans to the map with ICP and notes that the LI update does not depend on
the matcher. robotd matches each scan to the occupancy map itself the way Hector SLAM does
(Kohlbrecher et al. 2011) rather than with ICP, because:

* the map *is* the lateral-inhibited grid: matching against it is what puts LI in the loop
  (an ICP against stored points would never see the filter);
* it needs no nearest-neighbour search and no map point set: one bilinear lookup and its
  analytic gradient per beam per iteration, summed in C (``_bilinear.c``, a few us for 682
  beams; numpy's ``_sums_numpy`` where no compiler was at install, about 60 us), so the whole
  update (match + ray update + Eq. 1) takes about 1 ms at 4 cm cells;
* it is sub-cell accurate (bilinear interpolation) and has a wide basin when started on the
  2x and 4x coarser levels of the map, which is what odometry-free matching needs.

The cost is Hector's, sum_i (1 - M(S_i(xi)))^2 with M the occupancy probability of the
inhibited map, plus, when a prior pose is given (odometry), a quadratic pull toward it with
weights in 1/m^2 and 1/rad^2 (Cartographer's translation/rotation weights do the same).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from services.mapping import means
from services.mapping.interpolation import sample as _sample
from services.mapping.interpolation import sample_bicubic as _sample_bicubic

try:  # the inner sums compiled (_bilinear.c); numpy's when no compiler was at install
    import services.mapping._bilinear as _bilinear
except ImportError:  # pragma: no cover - the build needs gcc and Python's headers
    _bilinear = None  # type: ignore[assignment]


def compiled() -> bool:
    """Whether the matcher's sums run compiled (``_bilinear.c`` was built at install)."""
    return _bilinear is not None


class MatchField(Protocol):
    """What the matcher reads of a map: an :class:`~services.mapping.grid.OccupancyGrid`,
    or a finished submap's frozen copy of its matching pyramid."""

    levels: int
    pyramid: list[Any]
    resolution: float
    origin: tuple[float, float]


Array = np.ndarray[Any, Any]
#: The upper triangle of a symmetric 3 x 3 matrix (h00, h01, h02, h11, h12, h22).
Upper = tuple[float, float, float, float, float, float]
Sums = tuple[float, float, Upper, tuple[float, float, float]]


@dataclass(frozen=True)
class MatchSettings:
    """Iterations per pyramid level (coarsest first) and the convergence limits."""

    iterations: tuple[int, ...] = (3, 4, 12)
    #: Stop a level when a step moves less than this (metres) and this (radians). Tight,
    #: so a match converges to its minimum rather than stopping near it: stopping at 0.1 mm
    #: left each pose a different 0.1 mm short, which the map carried on, and fr079's
    #: benchmark error spread from 0.040 to 0.090 m between starts a nanometre apart
    #: (bench/chaos.py; 0.0402-0.0405 m now, for 0.7 ms more per scan).
    tolerance_m: float = 1e-6
    tolerance_rad: float = 2e-7
    #: Largest rotation one iteration may take (Hector clamps to 0.2 rad).
    max_step_rad: float = 0.2
    #: Prior weights (dimensionless cost per m^2 and per rad^2, scaled by beam count).
    prior_weight_xy: float = 0.0
    prior_weight_theta: float = 0.0
    #: Final iterations on the finest level with bicubic interpolation (see
    #: services/mapping/interpolation.py): 0.4 ms each for 682 beams, so off by default and
    #: on for long static runs.
    bicubic_iterations: int = 0
    #: Last iterations on the walls' lines below a cell (services/mapping/means.py), on a
    #: map that keeps its endpoints' moments (``GridSettings.endpoint_means``).
    line_iterations: int = 0
    #: Heading search on the coarsest level before Gauss-Newton: +- this many degrees.
    search_deg: float = 10.0
    search_step_deg: float = 2.0
    #: With odometry, the search is held to this + ``search_per_turn`` x the wheels' turn
    #: (degrees): over one scan a wheel's heading is good to a fraction of its turn, where
    #: a +-10 degree search can jump to another wall's alignment in a corridor, so the
    #: match takes no heading jump that the odometry and the scan do not both support.
    odometry_search_deg: float = 3.0
    search_per_turn: float = 0.5


@dataclass(frozen=True)
class Match:
    """The pose found (world metres, radians) and how well the scan fits."""

    x: float
    y: float
    theta: float
    #: Mean map probability under the scan's endpoints (1.0 = every beam on a wall).
    score: float
    iterations: int
    #: 3 x 3 Gauss-Newton Hessian (information) at the solution, finest level.
    hessian: Array

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.theta)


def _sums_numpy(
    field: Array,
    beams: Array,
    c: float,
    sn: float,
    shift_u: float,
    shift_v: float,
    scale: float,
    sample: Any = _sample,
) -> Sums:
    """One Gauss-Newton iteration's sums, as ``_bilinear.sums`` computes them in C: the
    beams ((N, 2), cells) rotated by (c, sn) and shifted, the map sampled under them; the
    cost sum (1 - M)^2, the mean M, J^T J's upper triangle and J^T r (J's rows: d/dx and
    d/dy with ``scale`` cells per metre, and d/dtheta through the beam turned a quarter)."""
    q = beams @ np.array(((c, sn), (-sn, c)))  # rotated beams, cells
    m, du, dv = sample(field, q + np.array((shift_u, shift_v)))
    r = 1.0 - m
    # Written into one buffer: np.stack costs more than the arithmetic here.
    jac = np.empty((3, len(r)))
    np.multiply(du, scale, out=jac[0])
    np.multiply(dv, scale, out=jac[1])
    np.subtract(dv * q[:, 0], du * q[:, 1], out=jac[2])
    (a, b, c_), (_, d, e), (_, _, f) = (jac @ jac.T).tolist()
    g0, g1, g2 = (jac @ r).tolist()
    mean = float(m.mean()) if len(m) else 0.0
    return float(r @ r), mean, (a, b, c_, d, e, f), (g0, g1, g2)


def _solve3(
    h: Upper, g: tuple[float, float, float], damping: float = 0.0
) -> tuple[float, float, float] | None:
    """Solve the 3 x 3 symmetric system ``h x = g`` (``h``: its upper triangle) with
    Levenberg-Marquardt's ``damping`` added to the diagonal (Cramer's rule, on Python floats:
    numpy's solve, and numpy's scalars, cost more in call overhead than the arithmetic);
    None when singular."""
    a, b, c, d, e, f = h
    a += damping * (a + 1e-9)
    d += damping * (d + 1e-9)
    f += damping * (f + 1e-9)
    det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
    if not math.isfinite(det) or abs(det) < 1e-300:
        return None
    g0, g1, g2 = g
    x0 = (g0 * (d * f - e * e) - b * (g1 * f - e * g2) + c * (g1 * e - d * g2)) / det
    x1 = (a * (g1 * f - e * g2) - g0 * (b * f - e * c) + c * (b * g2 - g1 * c)) / det
    x2 = (a * (d * g2 - g1 * e) - b * (b * g2 - g1 * c) + g0 * (b * e - d * c)) / det
    return x0, x1, x2


class ScanMatcher:
    """Finds the pose at which a scan (points in the sensor frame) best fits the map."""

    def __init__(self, settings: MatchSettings | None = None) -> None:
        self.settings = settings or MatchSettings()

    def match(
        self,
        grid: MatchField,
        points: Array,
        guess: tuple[float, float, float],
        *,
        prior: tuple[float, float, float] | None = None,
        weights: tuple[float, float] | None = None,
        search_deg: float | None = None,
    ) -> Match:
        """Refine ``guess`` (x, y, theta) so ``points`` ((N, 2) metres, sensor frame) fit,
        pulled toward ``prior`` with ``weights`` (per m^2, per rad^2; default: the settings'),
        after a heading search of +-``search_deg`` (default: the settings')."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        kept = self._refine(grid, pts, guess, prior, weights)
        width = (
            self.settings.search_deg
            if search_deg is None
            else min(search_deg, self.settings.search_deg)
        )
        if width <= 0:
            return kept
        levels = min(grid.levels, len(self.settings.iterations))
        heading = self._search_heading(grid, pts, guess, levels - 1, width)
        if heading == guess[2]:
            return kept
        # The coarse level's best heading must also fit better on the finest level than the
        # guess refined as it is: a jump the scan does not support is not taken.
        other = self._refine(grid, pts, (guess[0], guess[1], heading), prior, weights)
        return other if other.score > kept.score else kept

    def _refine(
        self,
        grid: MatchField,
        pts: Array,
        guess: tuple[float, float, float],
        prior: tuple[float, float, float] | None,
        weights: tuple[float, float] | None,
    ) -> Match:
        """Gauss-Newton from ``guess``, coarse to fine, with no heading search."""
        s = self.settings
        x, y, th = guess
        n = max(1, len(pts))
        levels = min(grid.levels, len(s.iterations))
        total = 0
        hessian: Upper = (1.0, 0.0, 0.0, 1.0, 0.0, 1.0)
        score = 0.0
        wxy, wth = (s.prior_weight_xy, s.prior_weight_theta) if weights is None else weights
        use_prior = prior is not None and bool(wxy or wth)
        prior_x, prior_y, prior_th = prior if prior is not None else guess
        w_xy, w_th = wxy * n, wth * n
        passes = [(lv, s.iterations[levels - 1 - lv], _sample) for lv in range(levels - 1, -1, -1)]
        if s.bicubic_iterations:
            passes.append((0, s.bicubic_iterations, _sample_bicubic))
        for level, iterations, sample in passes:
            field = grid.pyramid[level]
            cell = grid.resolution * (1 << level)
            # Coarse levels see blocks of 2^level cells: every 2^level-th beam is enough.
            scale = 1.0 / cell  # cells per metre at this level
            sub = pts[:: 1 << level] * scale  # beams in cells, base frame
            kernel = None
            if _bilinear is not None:
                kernel = _bilinear.sums if sample is _sample else _bilinear.sums_bicubic
            # Levenberg-Marquardt on Hector's cost: a step that raises the cost is undone
            # and retried with more damping, so a weak, young map cannot throw the pose
            # metres away; translation steps are also held to one cell of the level.
            damping = 1e-3
            best_cost = math.inf
            best = (x, y, th)
            h: Upper = (1.0, 0.0, 0.0, 1.0, 0.0, 1.0)
            g = (0.0, 0.0, 0.0)
            for _ in range(iterations):
                shift = ((x - grid.origin[0]) * scale - 0.5, (y - grid.origin[1]) * scale - 0.5)
                c, sn = math.cos(th), math.sin(th)
                if kernel is not None:
                    cost, mean, hs, gs = kernel(field, sub, c, sn, *shift, scale)
                else:
                    cost, mean, hs, gs = _sums_numpy(field, sub, c, sn, *shift, scale, sample)
                if use_prior:
                    dth_prior = math.atan2(math.sin(prior_th - th), math.cos(prior_th - th))
                    cost += w_xy * ((prior_x - x) ** 2 + (prior_y - y) ** 2) + w_th * dth_prior**2
                total += 1
                if cost > best_cost:
                    x, y, th = best  # reject: back to the best pose, damp harder
                    damping *= 10.0
                else:
                    best_cost, best = cost, (x, y, th)
                    score = mean
                    damping = max(damping / 3.0, 1e-6)
                    h, g = hs, gs
                    if use_prior:  # the pull toward the prior, on the diagonal
                        h = (h[0] + w_xy, h[1], h[2], h[3] + w_xy, h[4], h[5] + w_th)
                        g = (
                            g[0] + w_xy * (prior_x - x),
                            g[1] + w_xy * (prior_y - y),
                            g[2] + w_th * dth_prior,
                        )
                    hessian = h
                solved = _solve3(h, g, damping)
                if solved is None:
                    break
                sx, sy, sth = solved
                moved = math.hypot(sx, sy)
                if moved > cell:
                    sx, sy = sx * cell / moved, sy * cell / moved
                sth = max(-s.max_step_rad, min(s.max_step_rad, sth))
                # Coarse levels only need to bring the pose into the next level's basin.
                if moved < s.tolerance_m * (1 << level) and abs(sth) < s.tolerance_rad * (
                    1 << level
                ):
                    break
                x, y, th = best[0] + sx, best[1] + sy, best[2] + sth
            x, y, th = best
        moments = getattr(grid, "moments", None)
        if s.line_iterations and moments is not None:
            x, y, th = means.refine(moments, grid.origin, grid.resolution, pts, (x, y, th),
                                    prior=prior if use_prior else None, weights=(wxy, wth),
                                    iterations=s.line_iterations)  # fmt: skip
        th = math.atan2(math.sin(th), math.cos(th))
        a, b, c, d, e, f = hessian
        return Match(x, y, th, score, total, np.array(((a, b, c), (b, d, e), (c, e, f))))

    def _search_heading(
        self,
        grid: MatchField,
        pts: Array,
        guess: tuple[float, float, float],
        level: int,
        width_deg: float,
    ) -> float:
        """Best heading within +-``width_deg`` of the guess on the coarsest level, in steps
        of ``search_step_deg`` (finer for a narrow window: three steps each side at least).

        Gauss-Newton's rotational basin is a few degrees; a robot turning on slipping
        wheels (BreezySLAM's exp2 odometry turns twice as far as the map does) needs more.
        """
        s = self.settings
        sub = pts[:: 1 << level]
        step = min(s.search_step_deg, max(0.5, width_deg / 3.0))
        offsets = np.radians(np.arange(-width_deg, width_deg + 1e-9, step))
        # All candidate headings in one lookup: (headings, beams).
        heads = guess[2] + offsets[:, None]
        c, sn = np.cos(heads), np.sin(heads)
        wx = c * sub[:, 0] - sn * sub[:, 1] + guess[0]
        wy = sn * sub[:, 0] + c * sub[:, 1] + guess[1]
        scale = 1.0 / (grid.resolution * (1 << level))
        uv = np.stack(
            ((wx - grid.origin[0]) * scale - 0.5, (wy - grid.origin[1]) * scale - 0.5), axis=-1
        )
        value, _, _ = _sample(grid.pyramid[level], uv.reshape(-1, 2))
        scores = value.reshape(len(offsets), -1).mean(axis=1)
        best = int(np.argmax(scores))
        # Keep the guess unless another heading is clearly better (flat maps, corridors).
        centre = int(np.argmin(np.abs(offsets)))
        if scores[best] <= scores[centre] + 1e-3:
            return guess[2]
        return guess[2] + float(offsets[best])
