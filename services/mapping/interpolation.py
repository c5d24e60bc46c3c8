"""The matching field's value and gradient between its cells: bilinear (every match) and
Catmull-Rom bicubic (a match's last iterations, where asked for), in numpy; the matcher's C
sums (``_bilinear.c``) compute the same, and are tested against these."""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np

Array = np.ndarray[Any, Any]


def sample(field: Array, uv: Array) -> tuple[Array, Array, Array]:
    """Bilinear value and gradient (per cell) of ``field`` at (N, 2) continuous cell coords.

    ``uv[:, 0]`` is the column, ``uv[:, 1]`` the row coordinate, cell centres at integers.
    Points beyond the edge read the edge (the grid always extends past every mapped cell).
    """
    cols = field.shape[1]
    uv = np.maximum(uv, 0.0)
    np.minimum(uv, _last(field.shape), out=uv)
    cell = uv.astype(np.intp)
    frac = uv - cell
    fu, fv = frac[:, 0], frac[:, 1]
    corners = field.take((cell[:, 1] * cols + cell[:, 0])[:, None] + _corners(cols))
    # In float64 from the corners on (the map is float32, a finished submap's float16), as
    # _bilinear.c computes: the two differ only in the order of their sums.
    m00, m01, m10, m11 = corners.astype(np.float64, copy=False).T
    d_top = m01 - m00
    d_bottom = m11 - m10
    top = m00 + fu * d_top
    dv = (m10 + fu * d_bottom) - top
    value = top + fv * dv
    du = d_top + fv * (d_bottom - d_top)
    return value, du, dv


def sample_bicubic(field: Array, uv: Array) -> tuple[Array, Array, Array]:
    """Catmull-Rom bicubic value and gradient over the 4 x 4 nearest cells.

    Bilinear interpolation has corners (its maxima sit on cell centres, and it is flat
    between two equal cells); over a long static run the pose creeps along them. Bicubic
    over the last iterations halves that (measured: 3.2 mm instead of 5.4 mm after 6,000
    static scans in the room); Cartographer's matcher interpolates bicubically too.
    """
    rows, cols = field.shape
    uv = np.minimum(np.maximum(uv, 1.0), (cols - 2.000001, rows - 2.000001))
    cell = uv.astype(np.intp)
    frac = uv - cell
    wu, du_w = _catmull_rom(frac[:, 0])
    wv, dv_w = _catmull_rom(frac[:, 1])
    base = (cell[:, 1] - 1) * cols + (cell[:, 0] - 1)
    patch = np.take(field, base[:, None] + _taps(cols))  # (N, 16): rows of 4 columns
    n = len(base)
    value = np.einsum("ij,ij->i", patch, (wv[:, :, None] * wu[:, None, :]).reshape(n, 16))
    du = np.einsum("ij,ij->i", patch, (wv[:, :, None] * du_w[:, None, :]).reshape(n, 16))
    dv = np.einsum("ij,ij->i", patch, (dv_w[:, :, None] * wu[:, None, :]).reshape(n, 16))
    return value, du, dv


@cache
def _taps(cols: int) -> Array:
    """Flat offsets of a 4 x 4 patch in a grid ``cols`` wide."""
    offsets: Array = (np.arange(4)[:, None] * cols + np.arange(4)[None, :]).ravel()
    return offsets


@cache
def _corners(cols: int) -> Array:
    """Flat offsets of a cell's four bilinear corners in a grid ``cols`` wide."""
    return np.array((0, 1, cols, cols + 1), dtype=np.intp)


@cache
def _last(shape: tuple[int, int]) -> Array:
    """The last coordinates (column, row) a bilinear lookup may start from in a grid of
    ``shape``, just inside its last cell."""
    rows, cols = shape
    return np.array((cols - 1.000001, rows - 1.000001))


#: Catmull-Rom as a matrix: weights of the taps at -1, 0, 1, 2 are [1, t, t^2, t^3] @ _CR.
_CR = 0.5 * np.array(
    [[0.0, 2.0, 0.0, 0.0], [-1.0, 0.0, 1.0, 0.0], [2.0, -5.0, 4.0, -1.0], [-1.0, 3.0, -3.0, 1.0]]
)


def _catmull_rom(t: Array) -> tuple[Array, Array]:
    """Weights of the four taps for fractions ``t``, and their derivatives in ``t``."""
    t2 = t * t
    powers = np.stack((np.ones_like(t), t, t2, t2 * t), axis=1)
    slopes = np.stack((np.zeros_like(t), np.ones_like(t), 2.0 * t, 3.0 * t2), axis=1)
    weights: Array = powers @ _CR
    derivatives: Array = slopes @ _CR
    return weights, derivatives
