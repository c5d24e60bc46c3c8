"""A 2D log-odds occupancy grid sharpened after every update by lateral inhibition (Toda).

Frame and storage: world x east, y north, metres. Cell ``(row, col)`` covers
``x in [origin_x + col * res, origin_x + (col + 1) * res)`` and the same for y with ``row``;
row 0 is the southern edge (the ROS map_server convention for ``origin``; the PGM writer flips
rows). The grid grows in whole blocks when a scan reaches past its edge, unless a fixed extent
is configured, in which case what falls outside is dropped and counted.

Why one module: the layers below are one state, updated together window by window (the
evidence, its Eq. 1 image, the endpoint density and the matching pyramid); apart, each
part would reach into the others' arrays.

Layers:

* ``evidence``: clamped log-odds per cell, the sum of every scan's hits and misses (OctoMap's
  constants: hit 0.7 -> +0.85, miss 0.4 -> -0.41, clamp [-2, +3.5]). Each cell gets at most one
  update per scan and a hit overrides a miss, as Hector and Cartographer do.
* ``inhibited``: Eq. 1 of Toda, the 3 x 3 lateral-inhibition kernel (centre 1, the eight
  neighbours -1/20) applied to ``evidence`` after every update. This is the occupancy map
  that is published and saved.
* ``hits``: the density of beam endpoints, and ``pyramid``, what the matcher aligns scans to
  at full, half and quarter resolution (see "What the matcher aligns to" below). A rebuild
  from many scans can defer both filters to its end (:meth:`OccupancyGrid.deferred_filter`).

Why the kernel acts on log-odds and why its output is not fed back into ``evidence``. The
kernel's gain on a uniform patch is 1 - 8/20 = 0.6. On log-odds, 0 (unknown) is a fixed
point, free and occupied keep their sign,
and a cell's value is lowered by the evidence of its neighbours: a wall one cell thick
keeps most of its value while the cells beside it, with occupied neighbours on one side,
are pushed toward free; the wall band becomes one cell thin (Fig. 1c of the paper).
On probabilities the same kernel would pull unknown (0.5) down to 0.3, i.e. turn
unexplored space into "probably free", and needs an ad-hoc re-normalisation; log-odds does
not. Fed back recurrently (``evidence <- L * evidence`` every update, the paper's Fig. 3
read literally), the 0.6 gain makes the grid a leaky integrator with a memory of
1 / (1 - 0.6) = 2.5 updates: every cell out of view fades by 0.6 per scan, so the other room
is forgotten within a second and the map no longer anchors the pose (``inhibition =
"recurrent"``; measured: a static lidar's pose was 46 cm off after 100 scans). Applying Eq. 1 to the accumulated
evidence after every update keeps the sharpening and the long memory, and is exact when done
only on the window a scan touched: the kernel is linear and local, so the filtered value can
change only within one cell of a changed cell (tests prove window == whole grid).

What the matcher aligns to (``field``). Toda's creep, measured in ``bench/drift.py``:
matching the inhibited occupancy map itself (``field = "occupancy"``) walks a static lidar
away along its axis at 0.6 mm per scan in the room, 1.4 mm among the trees, with Eq. 1
only 11-14 % slower than without. Free space carved to each noisy range wears the near face
of every wall, the clamped log-odds saturate the wall into a band 2-3 cells wide, and Eq. 1
on a saturated band enhances its edges, the near edge most, not its centre, so the matcher
follows the drifting edge. ``field = "endpoints"`` (the default) matches to Eq. 1 applied to
the density of beam endpoints instead: each endpoint split bilinearly over its four nearest
cell centres (so the layer's centroid is exact), Eq. 1, the positive part divided by its
local maximum within ``_NORMALISE`` cells. That profile stays peaked at the wall's mean
position however long the wall is seen, and free space cannot erode it; the static hour
then stays within 1.01 cm and 0.10 deg throughout (bench/drift.py). ``free_stop_m`` ends each beam's free update that far
before its range (the textbook inverse sensor model) for a cleaner published map; it does
not stop the creep by itself.

What is published (``wall_peak``). Cells behind a wall are never crossed by a beam, so a
stray hit there (the URG's noise is 2-4 cm at 3-5 m) stays as evidence for good: with the
true poses, 12 % of a simulated hall strip's occupied cells lay 6-10 cm behind its walls.
With ``wall_peak`` such a cell is published as unknown unless the endpoint field (above)
reaches that share of its local maximum there, i.e. unless it is where the beams end most:
the walls come out one or two cells thin, on the wall's mean position (100 % within 6 cm
with the true poses, 94 % in the daemon's own map of the strip). The evidence, the
matching and the occupancy layer are unchanged; only :meth:`OccupancyGrid.probability`
reads it.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np

Array = np.ndarray[Any, Any]

#: Eq. 1 of Toda: centre 1, the eight neighbours -1/20.
TODA_EQ1_CENTRE = 1.0
TODA_EQ1_NEIGHBOUR = -1.0 / 20.0

Inhibition = Literal["eq1", "none", "recurrent"]

_BLOCK = 64  # cells the grid grows by at least, per side, when a scan reaches its edge
_FREE, _HIT = 1, 2
_NORMALISE = 3  # cells: the endpoint field is divided by its maximum within this radius


def inhibition_kernel(
    centre: float = TODA_EQ1_CENTRE, neighbour: float = TODA_EQ1_NEIGHBOUR
) -> Array:
    """The 3 x 3 lateral-inhibition kernel of Eq. 1 as float32."""
    kernel = np.full((3, 3), neighbour, dtype=np.float32)
    kernel[1, 1] = centre
    return kernel


def lateral_inhibition(grid: Array, kernel: Array | None = None) -> Array:
    """Eq. 1 over a whole grid: ``sum_mn grid(x + m, y + n) L(m, n)``; beyond the edge is 0."""
    k = inhibition_kernel() if kernel is None else np.asarray(kernel, dtype=np.float32)
    out: Array = cv2.filter2D(
        np.asarray(grid, dtype=np.float32), -1, k, borderType=cv2.BORDER_CONSTANT
    )
    return out


@dataclass(frozen=True)
class GridSettings:
    """How the grid is built; defaults are Toda's (4 cm cells, Eq. 1 kernel)."""

    resolution_m: float = 0.04
    hit: float = 0.85  # log-odds added by a beam ending in the cell (p = 0.7)
    miss: float = -0.41  # log-odds added by a beam passing through (p = 0.4)
    clamp_min: float = -2.0
    clamp_max: float = 3.5
    inhibition: Inhibition = "eq1"
    centre: float = TODA_EQ1_CENTRE
    neighbour: float = TODA_EQ1_NEIGHBOUR
    #: Free-space updates end this far before the measured range (metres); see module doc.
    free_stop_m: float = 0.06
    #: Free-space updates reach at most this far (metres); long beams cost time, not accuracy.
    free_max_m: float = 12.0
    #: What the matcher aligns scans to: "endpoints" or "occupancy" (see module doc).
    field: Literal["endpoints", "occupancy"] = "endpoints"
    #: With ``field = "endpoints"``: a cell the evidence calls occupied is published as a
    #: wall only where the endpoint field reaches this share of its local maximum, else as
    #: unknown (None: every such cell is a wall); see "What is published" above.
    wall_peak: float | None = None
    #: Keep each cell's endpoint count, mean and spread (:attr:`OccupancyGrid.moments`), for
    #: the matcher's last, sub-cell step (services/mapping/means.py). 48 bytes a cell, twice
    #: the other layers together: the 20 x 25 m hall at 4 cm is 15 MB more.
    endpoint_means: bool = False
    #: Fixed extent (min_x, min_y, max_x, max_y) in metres, or None to grow as needed.
    extent: tuple[float, float, float, float] | None = None

    def validate(self) -> None:
        if not 0.005 <= self.resolution_m <= 1.0:
            raise ValueError(f"resolution_m: expected 0.005-1.0 m, got {self.resolution_m}")
        if self.hit <= 0 or self.miss >= 0:
            raise ValueError("hit must be > 0 and miss < 0 (log-odds)")
        if not self.clamp_min < 0 < self.clamp_max:
            raise ValueError("clamp_min < 0 < clamp_max expected")
        if self.free_stop_m < 0:
            raise ValueError(f"free_stop_m: expected >= 0, got {self.free_stop_m}")


class OccupancyGrid:
    """The map: log-odds evidence plus its lateral-inhibited image (see module docstring).

    Pyramid levels (each halving the size) of the matching field are kept for the
    coarse-to-fine scan matcher; all layers are updated only in the window a scan touched.
    """

    def __init__(self, settings: GridSettings | None = None, *, levels: int = 3) -> None:
        self.settings = settings or GridSettings()
        self.settings.validate()
        self.resolution = self.settings.resolution_m
        self.levels = levels
        self._align = 1 << (levels - 1)
        self.kernel = inhibition_kernel(self.settings.centre, self.settings.neighbour)
        self._dilate = np.ones((2 * _NORMALISE + 1, 2 * _NORMALISE + 1), dtype=np.uint8)
        self.dropped_beams = 0
        self.updates = 0
        self._deferred = False
        ext = self.settings.extent
        if ext is None:
            self.origin = (-4.0, -4.0)
            self._allocate(
                self._aligned(int(8.0 / self.resolution)), self._aligned(int(8.0 / self.resolution))
            )
        else:
            self.origin = (ext[0], ext[1])
            self._allocate(
                self._aligned(math.ceil((ext[3] - ext[1]) / self.resolution)),
                self._aligned(math.ceil((ext[2] - ext[0]) / self.resolution)),
            )

    # ------------------------------------------------------------------ storage

    def _aligned(self, n: int) -> int:
        return max(self._align, -(-n // self._align) * self._align)

    def _block(self, needed: int) -> int:
        """Cells to add on one side: none, or at least a block (growing is a full copy)."""
        return 0 if needed == 0 else self._aligned(max(needed + 2, _BLOCK))

    def _allocate(self, rows: int, cols: int) -> None:
        self.evidence = np.zeros((rows, cols), dtype=np.float32)
        self.inhibited = np.zeros((rows, cols), dtype=np.float32)
        self.hits = np.zeros((rows, cols), dtype=np.float32)
        self.hits_inhibited = np.zeros((rows, cols), dtype=np.float32)
        self.pyramid: list[Array] = [
            np.zeros((rows >> k, cols >> k), dtype=np.float32) for k in range(self.levels)
        ]
        #: Per cell, of the endpoints in it: count, sums of (du, dv), of du^2, du dv, dv^2
        #: (du, dv: column and row offsets from the cell's centre, in cells); None unless
        #: ``endpoint_means``. Sums, so a window's update is exact and cheap.
        self.moments: Array | None = (
            np.zeros((rows, cols, 6)) if self.settings.endpoint_means else None
        )

    @property
    def shape(self) -> tuple[int, int]:
        rows, cols = self.evidence.shape
        return int(rows), int(cols)

    def _grow_to(self, min_x: float, min_y: float, max_x: float, max_y: float) -> None:
        res = self.resolution
        rows, cols = self.shape
        ox, oy = self.origin
        add_left = max(0, math.ceil((ox - min_x) / res))
        add_bottom = max(0, math.ceil((oy - min_y) / res))
        add_right = max(0, math.ceil((max_x - (ox + cols * res)) / res))
        add_top = max(0, math.ceil((max_y - (oy + rows * res)) / res))
        if not (add_left or add_bottom or add_right or add_top):
            return
        left, bottom, right, top = (
            self._block(n) for n in (add_left, add_bottom, add_right, add_top)
        )
        evidence = np.zeros((rows + bottom + top, cols + left + right), dtype=np.float32)
        evidence[bottom : bottom + rows, left : left + cols] = self.evidence
        hits = np.zeros_like(evidence)
        hits[bottom : bottom + rows, left : left + cols] = self.hits
        moments = self.moments
        self.origin = (ox - left * res, oy - bottom * res)
        self._allocate(*evidence.shape)
        self.evidence = evidence
        self.hits = hits
        if moments is not None and self.moments is not None:
            self.moments[bottom : bottom + rows, left : left + cols] = moments
        if not self._deferred:
            self._refresh(0, 0, *self.shape)

    # ------------------------------------------------------------------ coordinates

    def to_cells(self, xy: Array) -> Array:
        """World (N, 2) metres -> continuous (col, row) cell coordinates (cell centres at +0.5)."""
        cells: Array = (np.asarray(xy, dtype=np.float64) - self.origin) / self.resolution
        return cells

    def cell_centres(self, rows: Array, cols: Array) -> Array:
        """World coordinates (N, 2) of cell centres."""
        res = self.resolution
        return np.stack(
            [
                self.origin[0] + (np.asarray(cols) + 0.5) * res,
                self.origin[1] + (np.asarray(rows) + 0.5) * res,
            ],
            axis=-1,
        )

    # ------------------------------------------------------------------ update

    def update(self, sensor_xy: tuple[float, float], hits_xy: Array, ranges_m: Array) -> None:
        """Add one scan: beams from ``sensor_xy`` to each of ``hits_xy`` (N, 2, world metres).

        ``ranges_m`` are the beams' lengths (used to stop free space ``free_stop_m`` short).
        Then Eq. 1 is applied to the window the scan touched.
        """
        s = self.settings
        hits = np.asarray(hits_xy, dtype=np.float64).reshape(-1, 2)
        ranges = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
        if not len(hits):
            return
        sx, sy = sensor_xy
        if s.extent is None:
            lo = np.minimum(hits.min(axis=0), (sx, sy))
            hi = np.maximum(hits.max(axis=0), (sx, sy))
            self._grow_to(lo[0], lo[1], hi[0], hi[1])
        rows, cols = self.shape
        res = self.resolution
        sensor_cell = ((sx - self.origin[0]) / res, (sy - self.origin[1]) / res)
        cells = self.to_cells(hits)
        inside = (
            (cells[:, 0] >= 0) & (cells[:, 1] >= 0) & (cells[:, 0] < cols) & (cells[:, 1] < rows)
        )
        self.dropped_beams += int(len(cells) - np.count_nonzero(inside))
        cells, ranges = cells[inside], ranges[inside]
        if not len(cells):
            return
        # The window: every cell a beam can touch, plus one ring.
        c0 = max(0, int(min(cells[:, 0].min(), sensor_cell[0])) - 2)
        r0 = max(0, int(min(cells[:, 1].min(), sensor_cell[1])) - 2)
        c1 = min(cols, int(max(cells[:, 0].max(), sensor_cell[0])) + 3)
        r1 = min(rows, int(max(cells[:, 1].max(), sensor_cell[1])) + 3)
        mask = np.zeros((r1 - r0, c1 - c0), dtype=np.uint8)
        # Free space: each beam from the sensor to free_stop_m short of its end (or
        # free_max_m), drawn as one cv2.polylines call in 1/16-cell fixed point.
        length = np.minimum(ranges - s.free_stop_m, s.free_max_m)
        carve = length > 0
        if np.any(carve):
            start = np.array(sensor_cell) - (c0, r0)
            unit = (cells[carve] - sensor_cell) / np.maximum(ranges[carve, None], 1e-9) * res
            ends = start + unit * (length[carve, None] / res)
            segments = np.empty((len(ends), 2, 2), dtype=np.int32)
            segments[:, 0] = np.round((start - 0.5) * 16)
            segments[:, 1] = np.round((ends - 0.5) * 16)
            cv2.polylines(mask, list(segments), False, _FREE, 1, cv2.LINE_8, 4)
        # Hits override misses; each cell is updated once per scan.
        mask[cells[:, 1].astype(np.intp) - r0, cells[:, 0].astype(np.intp) - c0] = _HIT
        lut = np.array([0.0, s.miss, s.hit], dtype=np.float32)
        window = self.evidence[r0:r1, c0:c1]
        window += lut[mask]
        np.clip(window, s.clamp_min, s.clamp_max, out=window)
        self._splat_hits(cells, r0, c0, r1, c1)
        if self.moments is not None:
            self._add_moments(cells)
        self.updates += 1
        if s.inhibition == "recurrent":
            # The paper's Fig. 3 read literally: the filtered grid replaces the evidence,
            # everywhere (out-of-view cells fade by the kernel's 0.6 gain every update).
            self.evidence = lateral_inhibition(self.evidence, self.kernel)
            np.clip(self.evidence, s.clamp_min, s.clamp_max, out=self.evidence)
            self._refresh(0, 0, rows, cols)
        elif not self._deferred:
            self._refresh(r0, c0, r1, c1)

    @contextlib.contextmanager
    def deferred_filter(self) -> Iterator[None]:
        """Updates inside add evidence only; Eq. 1 and the pyramid follow once, on the whole
        grid: the same map (to float rounding), twice as fast, for rebuilding a map."""
        # "recurrent" filters the evidence itself, every update: it cannot wait.
        deferred = self._deferred = self.settings.inhibition != "recurrent"
        try:
            yield
        except GeneratorExit:  # given up unfinished (a rebuild restarted): nobody reads it
            deferred = False
            raise
        finally:
            self._deferred = False
            if deferred:
                self.refilter()

    def _splat_hits(self, cells: Array, r0: int, c0: int, r1: int, c1: int) -> None:
        """Add each endpoint to the hit layer split bilinearly over the four nearest cell
        centres, so the layer's interpolated centroid is the endpoints' mean: counting a hit
        at its cell's centre would snap walls to the grid, and the matcher would follow
        the snapped walls by up to half a cell (1.5 cm and 0.3 deg in 100 static scans)."""
        h, w = r1 - r0, c1 - c0
        u = np.clip(cells[:, 0] - 0.5 - c0, 0.0, w - 1.000001)
        v = np.clip(cells[:, 1] - 0.5 - r0, 0.0, h - 1.000001)
        iu = u.astype(np.intp)
        iv = v.astype(np.intp)
        fu = u - iu
        fv = v - iv
        right = np.minimum(iu + 1, w - 1)
        up = np.minimum(iv + 1, h - 1)
        index = np.concatenate((iv * w + iu, iv * w + right, up * w + iu, up * w + right))
        weight = np.concatenate(((1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv))
        self.hits[r0:r1, c0:c1] += np.bincount(index, weight, minlength=h * w).reshape(h, w)

    def _add_moments(self, cells: Array) -> None:
        """Each endpoint's offset from its own cell's centre into that cell's moments."""
        assert self.moments is not None
        index = cells.astype(np.intp)
        du, dv = (cells - index - 0.5).T
        cols = self.shape[1]
        # Summed per cell first (np.add.at on the grid is ten times slower).
        cell, slot = np.unique(index[:, 1] * cols + index[:, 0], return_inverse=True)
        terms = (np.ones_like(du), du, dv, du * du, du * dv, dv * dv)
        sums = np.stack([np.bincount(slot, t, minlength=len(cell)) for t in terms], axis=1)
        self.moments.reshape(-1, 6)[cell] += sums

    def refilter(self) -> None:
        """Recompute the inhibited map and the matching pyramid over the whole grid: what
        the windowed updates after each scan must equal (they are exact, and cheaper)."""
        self._refresh(0, 0, *self.shape)

    def _refresh(self, r0: int, c0: int, r1: int, c1: int) -> None:
        """Recompute the inhibited map and the matching pyramid over a changed window."""
        rows, cols = self.shape
        # The filtered value changes within one cell of a changed cell; filtering needs one
        # more ring of inputs (zero beyond the grid's edge, as the whole-grid filter has).
        a0, b0, a1, b1 = max(0, r0 - 1), max(0, c0 - 1), min(rows, r1 + 1), min(cols, c1 + 1)
        e0, f0, e1, f1 = max(0, a0 - 1), max(0, b0 - 1), min(rows, a1 + 1), min(cols, b1 + 1)
        if self.settings.inhibition == "eq1":
            filtered = cv2.filter2D(
                self.evidence[e0:e1, f0:f1], -1, self.kernel, borderType=cv2.BORDER_CONSTANT
            )
            self.inhibited[a0:a1, b0:b1] = filtered[a0 - e0 : a1 - e0, b0 - f0 : b1 - f0]
        else:
            self.inhibited[a0:a1, b0:b1] = self.evidence[a0:a1, b0:b1]
        step = self._align
        if self.settings.field == "endpoints":
            # Endpoint density: Eq. 1 on the per-cell hit counts (slims the wall's
            # distribution, Fig. 1c), its positive part divided by the local maximum within
            # NORMALISE cells, so a wall's profile keeps its shape however long it is seen.
            g0, h0, g1, h1 = max(0, a0 - 1), max(0, b0 - 1), min(rows, a1 + 1), min(cols, b1 + 1)
            hits_li = (
                cv2.filter2D(
                    self.hits[g0:g1, h0:h1], -1, self.kernel, borderType=cv2.BORDER_CONSTANT
                )
                if self.settings.inhibition == "eq1"
                else self.hits[g0:g1, h0:h1]
            )
            self.hits_inhibited[a0:a1, b0:b1] = np.maximum(
                hits_li[a0 - g0 : a1 - g0, b0 - h0 : b1 - h0], 0.0
            )
            n = _NORMALISE
            a0, b0, a1, b1 = max(0, a0 - n), max(0, b0 - n), min(rows, a1 + n), min(cols, b1 + n)
            a0, b0 = (a0 // step) * step, (b0 // step) * step
            a1, b1 = min(rows, -(-a1 // step) * step), min(cols, -(-b1 // step) * step)
            g0, h0, g1, h1 = max(0, a0 - n), max(0, b0 - n), min(rows, a1 + n), min(cols, b1 + n)
            source = self.hits_inhibited[g0:g1, h0:h1]
            local_max = cv2.dilate(
                source, self._dilate, borderType=cv2.BORDER_CONSTANT, borderValue=0.0
            )[a0 - g0 : a1 - g0, b0 - h0 : b1 - h0]
            self.pyramid[0][a0:a1, b0:b1] = self.hits_inhibited[a0:a1, b0:b1] / np.maximum(
                local_max, 1.0
            )
        else:
            # Occupancy: the inhibited log-odds as probability above 0.5, free and unknown 0
            a0, b0 = (a0 // step) * step, (b0 // step) * step
            a1, b1 = min(rows, -(-a1 // step) * step), min(cols, -(-b1 // step) * step)
            block = self.inhibited[a0:a1, b0:b1]
            self.pyramid[0][a0:a1, b0:b1] = np.maximum(2.0 / (1.0 + np.exp(-block)) - 1.0, 0.0)
        # Coarser levels: 2x2 maxima (a mean would dilute a one-cell wall).
        for k in range(1, self.levels):
            src = self.pyramid[k - 1][a0 >> (k - 1) : a1 >> (k - 1), b0 >> (k - 1) : b1 >> (k - 1)]
            np.maximum(
                np.maximum(src[0::2, 0::2], src[0::2, 1::2]),
                np.maximum(src[1::2, 0::2], src[1::2, 1::2]),
                out=self.pyramid[k][a0 >> k : a1 >> k, b0 >> k : b1 >> k],
            )

    # ------------------------------------------------------------------ reading

    def probability(self) -> Array:
        """Occupancy probability per cell from the inhibited map (0.5 = unknown).

        Divided by the kernel's gain on a uniform patch (0.6 for Eq. 1) first, so open free
        space keeps the probability its evidence says (0.12 at the -2 clamp) and only the
        contrast at edges is the filter's; otherwise free space at 0.23 would read as
        unknown against map_server's free threshold of 0.196.
        """
        gain = float(self.kernel.sum()) if self.settings.inhibition == "eq1" else 1.0
        scaled = self.inhibited.astype(np.float64) / (gain if gain > 0.05 else 1.0)
        p: Array = 1.0 / (1.0 + np.exp(-scaled))
        peak = self.settings.wall_peak
        if peak is not None and self.settings.field == "endpoints":
            rows, cols = p.shape
            off_peak = (p > 0.5) & (self.pyramid[0][:rows, :cols] < peak)
            p[off_peak] = 0.5
        return p

    def known(self) -> Array:
        mask: Array = self.evidence != 0
        return mask

    def snapshot(self) -> OccupancyGrid:
        """A copy that :meth:`probability`, :meth:`known` and the writers can read in another
        thread while this grid goes on being updated (the matching pyramid is not copied, but
        for its finest level when ``wall_peak`` makes :meth:`probability` read it)."""
        copy = object.__new__(OccupancyGrid)
        copy.__dict__.update(self.__dict__)
        copy.evidence = self.evidence.copy()
        copy.inhibited = self.inhibited.copy()
        if self.settings.wall_peak is not None:  # what probability() reads of the pyramid
            copy.pyramid = [self.pyramid[0].copy()]
        return copy
