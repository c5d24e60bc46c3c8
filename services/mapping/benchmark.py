"""The Freiburg SLAM benchmark's metric (Kümmerle et al. 2009, "On measuring the accuracy of
SLAM algorithms").

A ``.relations`` file lists manually verified relative poses: ``t1 t2 x y z roll pitch yaw``,
the pose at time ``t2`` in the frame of the pose at ``t1`` (seconds, metres, radians). For
every relation whose two stamps both match a pose of the estimated trajectory (the nearest
pose within ``tolerance_s``, which may be given per pose: a log whose stamps differ in
precision; nothing interpolated) the error is ``e = relation^-1 (+) estimate``;
the metric is the mean and standard deviation of |e_xy| (m) and |e_theta| (deg), and of
their squares, over all matched relations. Relations joining poses more than
``REVISIT_S`` apart are places seen again after a loop (the "revisit" subset); the rest
are "local".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.mapping.mapper import Pose, relative

Array = np.ndarray[Any, Any]

#: Relations whose stamps are further apart than this (seconds) join a place revisited.
REVISIT_S = 10.0


@dataclass(frozen=True)
class Relation:
    t1: float
    t2: float
    pose: Pose  # the pose at t2 in the frame of the pose at t1


class RelationsError(ValueError):
    """A line of a relations file is not ``t1 t2 x y z roll pitch yaw``; names file and line."""


def read_relations(path: Path) -> list[Relation]:
    relations = []
    for number, line in enumerate(path.read_text(encoding="ascii").splitlines(), 1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        try:
            if len(tokens) != 8:
                raise ValueError(f"{len(tokens)} columns, not 8")
            t1, t2, x, y, _z, _roll, _pitch, yaw = (float(t) for t in tokens)
            if not all(math.isfinite(v) for v in (t1, t2, x, y, yaw)):
                raise ValueError("a value is not finite")
        except ValueError as error:
            raise RelationsError(f"{path}:{number}: {error}") from None
        relations.append(Relation(t1, t2, (x, y, yaw)))
    return relations


@dataclass(frozen=True)
class Errors:
    """Mean +- std of the translational (m) and rotational (deg) errors, and of squares."""

    relations: int
    trans_m: tuple[float, float]
    rot_deg: tuple[float, float]
    trans_sq_m2: tuple[float, float]
    rot_sq_deg2: tuple[float, float]

    def line(self) -> str:
        return (
            f"{self.trans_m[0]:.4f} +- {self.trans_m[1]:.4f} m, "
            f"{self.rot_deg[0]:.3f} +- {self.rot_deg[1]:.3f} deg ({self.relations} relations)"
        )


def _errors(trans: Array, rot: Array) -> Errors:
    def ms(a: Array) -> tuple[float, float]:
        return (float(a.mean()), float(a.std())) if len(a) else (math.nan, math.nan)

    return Errors(len(trans), ms(trans), ms(rot), ms(trans**2), ms(rot**2))


@dataclass(frozen=True)
class Score:
    all: Errors
    local: Errors
    revisit: Errors
    #: Relations of the file with a stamp that matched no pose.
    unmatched: int


def score(
    times_s: Array,
    poses: Array,
    relations: list[Relation],
    *,
    tolerance_s: float | Array = 1e-4,
) -> Score:
    """The metric for a trajectory (``times_s`` (N,), ``poses`` (N, 3) x, y, yaw;
    ``tolerance_s``: one for every pose, or (N,), each pose's own)."""
    times = np.asarray(times_s, dtype=np.float64)
    order = np.argsort(times, kind="stable")
    sorted_t = times[order]
    tolerance = np.broadcast_to(np.asarray(tolerance_s, dtype=np.float64), times.shape)[order]
    widest = float(tolerance.max(initial=0.0))
    trans, rot, revisit = [], [], []
    unmatched = 0

    def find(t: float) -> int | None:
        # The nearest pose whose own tolerance reaches t (a coarse stamp can be the match
        # where a precise one beside it is not).
        lo = int(np.searchsorted(sorted_t, t - widest, side="left"))
        hi = int(np.searchsorted(sorted_t, t + widest, side="right"))
        off = np.abs(sorted_t[lo:hi] - t)
        ok = np.nonzero(off <= tolerance[lo:hi])[0]
        if not len(ok):
            return None
        return int(order[lo + ok[np.argmin(off[ok])]])

    for r in relations:
        a, b = find(r.t1), find(r.t2)
        if a is None or b is None:
            unmatched += 1
            continue
        estimate = relative(tuple(poses[a]), tuple(poses[b]))
        e = relative(r.pose, estimate)
        trans.append(math.hypot(e[0], e[1]))
        rot.append(abs(math.degrees(e[2])))
        revisit.append(abs(r.t2 - r.t1) > REVISIT_S)
    t, w, v = np.array(trans), np.array(rot), np.array(revisit, dtype=bool)
    return Score(_errors(t, w), _errors(t[~v], w[~v]), _errors(t[v], w[v]), unmatched)
