"""The scan matcher's last step, below a cell: each beam on the line through its walls'
endpoints, not on the interpolated field's peak.

The matching field is interpolated bilinearly (services/mapping/matcher.py), so its maxima
sit on cell centres. Where a wall lies off a centre (its endpoints split 62/38 % between
two rows of 4 cm cells, say), a scan is pulled toward the heavier row's centre, by up to
half a cell. Where other walls say nothing along that direction (a corridor's end wall,
seen first at the edge of the URG's range), nothing pulls it back, and each later scan goes
into the map at the pulled pose: measured on the simulated hall, a robot's map fell 2.0 cm
behind it, for good, in the metre where the strip's north wall came into range, which is
why each robot's map of its strip came out 2-5 cm short (docs/fleet.md).

This step starts from the field's match and minimises the beams' distances to the lines
their walls' endpoints lie on (point-to-line ICP, with lines from the grid's per-cell
moments, as the normal distributions transform of Biber and Straßer builds them): each
beam's line is the mean and principal direction of the endpoints in the 3 x 3 cells about
it, found once per match; a patch whose endpoints are not along a line (a corner, a few
strays) is left out; a Cauchy weight (half a cell) keeps far beams from pulling. The
position moves, the field's heading is kept (:func:`refine`). Residuals are in cells and weigh
one each, the field's own stiffness (its slope is about one per cell), so the prior toward
the odometry keeps the weight it has in the field's match.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

Array = np.ndarray[Any, Any]

#: Endpoints a 3 x 3 patch needs before its line is used.
MIN_ENDPOINTS = 6.0
#: A patch is a line when its spread across is at most this share of its spread along.
MAX_ACROSS_SHARE = 0.25
#: Cauchy scale of the residuals (cells).
CAUCHY_CELLS = 0.5
#: Largest translation of the whole step (cells): it refines the field's match, no more.
MAX_MOVE_CELLS = 0.75

_OFFSETS = [(a, b) for b in (-1, 0, 1) for a in (-1, 0, 1)]


def lines(moments: Array, cells: Array) -> tuple[Array, Array, Array]:
    """For continuous cell coordinates ``cells`` (N, 2: column, row; centres at +0.5): the
    mean of the endpoints in the 3 x 3 cells about each (offset from its own cell's centre,
    cells), the unit normal of their line, and whether there is a line."""
    rows, cols = moments.shape[:2]
    index = np.clip(cells.astype(np.intp), 1, (cols - 2, rows - 2))
    pooled = np.zeros((len(cells), 6))
    for a, b in _OFFSETS:
        m = moments[index[:, 1] + b, index[:, 0] + a]
        n, su, sv = m[:, 0], m[:, 1], m[:, 2]
        pooled[:, 0] += n
        pooled[:, 1] += su + a * n
        pooled[:, 2] += sv + b * n
        pooled[:, 3] += m[:, 3] + 2 * a * su + a * a * n
        pooled[:, 4] += m[:, 4] + a * sv + b * su + a * b * n
        pooled[:, 5] += m[:, 5] + 2 * b * sv + b * b * n
    n = np.maximum(pooled[:, 0], 1e-12)
    mu = pooled[:, 1:3] / n[:, None]
    cuu = pooled[:, 3] / n - mu[:, 0] ** 2
    cuv = pooled[:, 4] / n - mu[:, 0] * mu[:, 1]
    cvv = pooled[:, 5] / n - mu[:, 1] ** 2
    # The 2 x 2 covariance's eigenvalues; the normal is the smaller one's eigenvector.
    half_trace = 0.5 * (cuu + cvv)
    root = np.sqrt(np.maximum(0.25 * (cuu - cvv) ** 2 + cuv**2, 0.0))
    small, large = half_trace - root, half_trace + root
    angle = 0.5 * np.arctan2(2.0 * cuv, cuu - cvv)  # the principal (along) direction
    normal = np.stack((-np.sin(angle), np.cos(angle)), axis=1)
    ok = (pooled[:, 0] >= MIN_ENDPOINTS) & (small <= MAX_ACROSS_SHARE * np.maximum(large, 1e-12))
    # The mean, relative to each point's own cell's centre (the clipped index's, then back).
    mu = mu + (index - cells.astype(np.intp))
    return mu, normal, ok


def refine(
    moments: Array,
    origin: tuple[float, float],
    resolution: float,
    pts: Array,
    pose: tuple[float, float, float],
    *,
    prior: tuple[float, float, float] | None,
    weights: tuple[float, float],
    iterations: int,
) -> tuple[float, float, float]:
    """``pose`` moved so the beams ``pts`` ((N, 2) metres, base frame) lie on their walls'
    lines, with the prior's pull (``weights``: per m^2 and per rad^2 per beam, as the
    field's match has them). The heading is solved with the position, so that a heading a
    little off does not move the position, but the field's is kept: taken from the lines,
    a robot's heading wandered 1.45 degrees up a hall strip, and its map's walls with it
    (70 % within 6 cm, against 98 %). ``pose`` itself where no line is seen, or where the
    lines would move it more than ``MAX_MOVE_CELLS``."""
    x0, y0, th0 = pose
    x, y, th = pose
    n = max(1, len(pts)) if prior is not None else 0
    w_xy, w_th = weights[0] * n, weights[1] * n
    px, py, pth = prior if prior is not None else pose
    scale = 1.0 / resolution
    # Each beam's line is found once, where the field's match put it: the step moves it
    # under a cell, so its 3 x 3 patch stays the one about it (found again every
    # iteration, the fleet's robots took 11 ms a scan, against 2 ms).
    c, s = math.cos(th), math.sin(th)
    cells = (pts @ np.array(((c, s), (-s, c))) + np.array((x, y)) - origin) * scale
    mu, normal, ok = lines(moments, cells)
    if not np.any(ok):
        return pose
    beams, nrm = pts[ok], normal[ok]
    # The lines' points in world metres: the cell's centre plus the mean's offset.
    on_line = origin + (cells[ok].astype(np.intp) + 0.5 + mu[ok]) * resolution
    for _ in range(iterations):
        c, s = math.cos(th), math.sin(th)
        turned = beams @ np.array(((c, s), (-s, c)))  # R q, metres
        e = np.einsum("ij,ij->i", nrm, turned + np.array((x, y)) - on_line) * scale  # cells
        w = 1.0 / (1.0 + (e / CAUCHY_CELLS) ** 2)
        q = turned * scale
        jac = np.stack((nrm[:, 0] * scale, nrm[:, 1] * scale,
                        nrm[:, 1] * q[:, 0] - nrm[:, 0] * q[:, 1]), axis=1)  # fmt: skip
        dth = math.atan2(math.sin(pth - th), math.cos(pth - th))
        h = (jac * w[:, None]).T @ jac + np.diag((w_xy, w_xy, w_th))
        g = -(jac * w[:, None]).T @ e + (w_xy * (px - x), w_xy * (py - y), w_th * dth)
        try:
            step = np.linalg.solve(h + 1e-9 * np.eye(3), g)
        except np.linalg.LinAlgError:  # the lines all one way: nothing to say
            break
        x, y, th = x + float(step[0]), y + float(step[1]), th + float(step[2])
        if math.hypot(step[0], step[1]) < 1e-6 and abs(step[2]) < 1e-7:
            break
    if math.hypot(x - x0, y - y0) > MAX_MOVE_CELLS * resolution:
        return pose  # not a refinement: the field's match stands
    return x, y, th0
