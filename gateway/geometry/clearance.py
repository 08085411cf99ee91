"""Clearance between two robots over whole segments of motion, and the clearance safety
needs. Pure numpy, vectorized.

**Swept gap, by bounded sampling.** A robot's path is joint waypoints Q[0..n]; segment i
is the joint-linear motion Q[i] -> Q[i+1] (gateway/geometry/capsules.py). Each segment is
sampled at m + 1 evenly spaced joint vectors. Any instant of the segment is within half a
sub-step of a sample, and over half a sub-step no point of the robot moves further than
h_i = motion_bound(dQ_i / (2 m)) (the lever-arm bound, whatever the timing law). So for
every instant of segment i of robot a and every instant of segment j of robot b,

    distance(robot a, robot b) >= min over sample pairs of the capsule gap - h_a,i - h_b,j

where a capsule gap is axis distance (gateway/geometry/segdist.py) minus both radii. This
`gap` is conservative (never above the truth) and within h_a + h_b of it; m is chosen so
that h is at most SAMPLE_BOUND_MM. Pairs whose bounding spheres are further apart than the
clearance need no sampling: their gap is only bounded below ("clear").

**The clearance safety needs** (`required_clearance`). A decision to let a robot move is
taken on information that is late by the reaction time: the I/O scan, the link delay
(p99) and the controller's own reaction. Until a stop takes hold the other robot can
cover v t_react, and then brakes over v^2 / (2 a). Both robots may move toward each other,
so the clearance is the sum of both robots' distances. The capsules' radii are not in it:
the gap is measured between surfaces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gateway.config import BasePose, Body
from gateway.geometry.capsules import PARTS, capsule_axes, motion_bound, radii
from gateway.geometry.kinematics import ScaraModel
from gateway.geometry.segdist import segment_distance_soa

Array = NDArray[np.float64]

# The most any point of a robot moves between an instant and its nearest sample (mm): the
# sampled gap's conservatism. 1 mm is well under any clearance worth running with.
SAMPLE_BOUND_MM = 1.0
# No segment is sampled finer than this (a very long segment is a planning error, and the
# sampling would not be bounded in memory otherwise).
MAX_SAMPLES = 64


@dataclass(frozen=True)
class Mover:
    """One robot as the geometry sees it."""

    model: ScaraModel
    body: Body
    base: BasePose


@dataclass(frozen=True)
class Sweep:
    """A path's segments, sampled: `axes` (n, m + 1, PARTS, 2, 3), `slack` (n,) mm."""

    axes: Array
    slack: Array
    radii: Array

    @property
    def segments(self) -> int:
        return int(self.axes.shape[0])


def sweep(mover: Mover, q: ArrayLike) -> Sweep:
    """Sample every segment of the joint path q (n + 1, 4) finely enough for SAMPLE_BOUND_MM."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4 or q.shape[0] < 2:
        raise ValueError(f"a path is (n + 1, 4) joint waypoints with n >= 1, got {q.shape}")
    dq = np.diff(q, axis=0)
    whole = motion_bound(mover.model, mover.body, dq)
    m = int(min(MAX_SAMPLES, max(1, math.ceil(float(whole.max()) / (2 * SAMPLE_BOUND_MM)))))
    frac = np.linspace(0.0, 1.0, m + 1)
    samples = q[:-1, None, :] + frac[None, :, None] * dq[:, None, :]
    axes = capsule_axes(mover.model, mover.body, mover.base, samples)
    return Sweep(axes=axes, slack=whole / (2 * m), radii=radii(mover.body))


def at_rest(mover: Mover, q: ArrayLike) -> Sweep:
    """A robot standing still at q (4,): one segment of zero length."""
    q = np.asarray(q, dtype=float).reshape(1, 4)
    return sweep(mover, np.vstack([q, q]))


def conflict_map(a: Sweep, b: Sweep, clearance: float) -> NDArray[np.bool_]:
    """Whether segment i of a and segment j of b may come within `clearance` (n_a, n_b).

    Decided in three steps, each only for the pairs the one before left open:
    bounding spheres further apart than the clearance are clear; a pair of segment ends
    (both robots at a sample) closer than it is a conflict for certain; the rest get the
    full sampled gap minus both slacks (conservative: a conflict unless it is clear).
    """
    out = np.zeros((a.segments, b.segments), dtype=bool)
    ca, ra = _spheres(a)
    cb, rb = _spheres(b)
    centre = np.linalg.norm(ca[:, None, :] - cb[None, :, :], axis=-1)
    near = np.argwhere(centre - ra[:, None] - rb[None, :] < clearance)
    if near.size == 0:
        return out
    ta, tb = _Table(a), _Table(b)
    ends_a = np.array([0, a.axes.shape[1] - 1])
    ends_b = np.array([0, b.axes.shape[1] - 1])
    g = _min_gap(ta, tb, near, ends_a, ends_b)
    hit = g < clearance
    out[near[hit, 0], near[hit, 1]] = True
    rest = near[~hit]
    if rest.size:
        full = _min_gap(ta, tb, rest, np.arange(a.axes.shape[1]), np.arange(b.axes.shape[1]))
        full -= a.slack[rest[:, 0]] + b.slack[rest[:, 1]]
        bad = full < clearance
        out[rest[bad, 0], rest[bad, 1]] = True
    return out


def min_gap(a: Sweep, b: Sweep) -> float:
    """The smallest surface gap over all sample pairs of all segment pairs (mm), minus the
    slack: a lower bound on the two paths' gap, for reports and benches."""
    near = np.argwhere(np.ones((a.segments, b.segments), dtype=bool))
    full = _min_gap(
        _Table(a), _Table(b), near, np.arange(a.axes.shape[1]), np.arange(b.axes.shape[1])
    )
    full -= a.slack[near[:, 0]] + b.slack[near[:, 1]]
    return float(full.min())


class _Table:
    """A sweep's capsule axes flattened to (3, n * k * PARTS) arrays, for gathering."""

    def __init__(self, s: Sweep) -> None:
        flat = s.axes.reshape(-1, 2, 3)
        self.p0 = np.ascontiguousarray(flat[:, 0].T)
        self.p1 = np.ascontiguousarray(flat[:, 1].T)
        self.k = s.axes.shape[1]
        self.radii = s.radii


# Segment pairs per gathered batch: bounds the temporaries (16 part pairs per sample pair).
_BATCH_PAIRS = 1 << 15


def _min_gap(a: _Table, b: _Table, pairs: NDArray[np.intp], ka: NDArray[np.intp],
             kb: NDArray[np.intp]) -> Array:  # fmt: skip
    """For each (segment of a, segment of b) pair: the least capsule gap over samples ka of
    a's segment, kb of b's, and every part pair (mm)."""
    parts = np.arange(PARTS)
    # Offsets inside one segment pair's block: (sample a, sample b, part a, part b).
    sa, sb, qa, qb = np.meshgrid(ka, kb, parts, parts, indexing="ij")
    off_a = (sa * PARTS + qa).ravel()
    off_b = (sb * PARTS + qb).ravel()
    rad = (a.radii[qa] + b.radii[qb]).ravel()
    per = off_a.size
    out = np.empty(len(pairs))
    step = max(1, _BATCH_PAIRS // max(1, per // 16))
    for lo in range(0, len(pairs), step):
        chunk = pairs[lo : lo + step]
        ia = (chunk[:, 0, None] * (a.k * PARTS) + off_a[None, :]).ravel()
        ib = (chunk[:, 1, None] * (b.k * PARTS) + off_b[None, :]).ravel()
        d = segment_distance_soa(a.p0[:, ia], a.p1[:, ia], b.p0[:, ib], b.p1[:, ib])
        d = d.reshape(len(chunk), per) - rad[None, :]
        out[lo : lo + step] = d.min(axis=1)
    return out


def _spheres(s: Sweep) -> tuple[Array, Array]:
    """A ball around each segment's whole swept volume: (centres (n, 3), radii (n,))."""
    pts = s.axes.reshape(s.segments, -1, 3)
    centre = 0.5 * (pts.min(axis=1) + pts.max(axis=1))
    reach = np.linalg.norm(pts - centre[:, None, :], axis=-1).max(axis=1)
    return centre, reach + float(s.radii.max()) + s.slack


@dataclass(frozen=True)
class Clearance:
    """The surface gap the shared workspace keeps, and what it is made of (mm, s)."""

    total_mm: float
    per_robot_mm: tuple[float, float]
    reaction_s: tuple[float, float]
    speed_mmps: tuple[float, float]
    braking_mm: tuple[float, float]

    def summary(self) -> dict[str, object]:
        return {
            "clearance_mm": round(self.total_mm, 3),
            "reaction_ms": [round(t * 1000, 3) for t in self.reaction_s],
            "speed_mmps": [round(v, 3) for v in self.speed_mmps],
            "braking_mm": [round(b, 3) for b in self.braking_mm],
            "per_robot_mm": [round(p, 3) for p in self.per_robot_mm],
        }


def required_clearance(
    speeds_mmps: tuple[float, float],
    scan_s: tuple[float, float],
    link_p99_s: float,
    bodies: tuple[Body, Body],
) -> Clearance:
    """Reaction distance plus braking distance, for both robots (module docstring)."""
    react = tuple(
        scan + link_p99_s + body.reaction_s for scan, body in zip(scan_s, bodies, strict=True)
    )
    brake = tuple(
        v * v / (2 * body.braking_decel) for v, body in zip(speeds_mmps, bodies, strict=True)
    )
    per = tuple(v * t + d for v, t, d in zip(speeds_mmps, react, brake, strict=True))
    return Clearance(
        total_mm=float(sum(per)),
        per_robot_mm=(per[0], per[1]),
        reaction_s=(react[0], react[1]),
        speed_mmps=speeds_mmps,
        braking_mm=(brake[0], brake[1]),
    )
