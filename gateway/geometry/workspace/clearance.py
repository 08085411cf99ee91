"""Clearance between two robots over whole segments of motion, and the clearance safety
needs. Pure numpy, vectorized.

**The swept gap, bounded.** A robot's path is joint waypoints Q[0..n]; segment i is the
joint-linear motion Q[i] -> Q[i + 1] (gateway/geometry/workspace/capsules.py). Over any part of a
segment, a sub-interval of length 1 / 2^L of it, no axis point of part p moves further from
its place at the sub-interval's middle than h = part_motion_bounds(dQ_i)[p] / 2^(L + 1)
(the lever-arm bound, whatever the timing law). So for two sub-intervals, one of each
robot, and parts p, p':

    least gap over them >= gap at the two middles - h_p - h_p'          (a lower bound)
    least gap over them <= gap at the two middles                       (an upper bound)

where a gap is the axes' distance (gateway/geometry/workspace/segdist.py) minus both radii.
`conflict_map` refines by halving: a pair whose lower bound clears the threshold is clear,
a pair whose upper bound does not is a conflict for certain, and the rest are halved (the
sub-interval of the robot that moves more in it) until every h is at most
SAMPLE_BOUND_MM, after which the lower bound decides (a conflict unless clear). The answer
is therefore never "clear" for segments that come within the threshold, and "conflict"
only for segments that come within the threshold plus 2 SAMPLE_BOUND_MM.

**The clearance safety needs.** The threshold for segment i of a and j of b is
margin_a[i] + margin_b[j]: each robot's stopping margin at the speed it moves there,

    margin = tracking + v (reaction) + braking(v),

- tracking: how far a moving robot is off its planned path (servo error, blends);
- v: the fastest any point of the robot moves in that segment, mm/s;
- reaction: from a stop's cause to braking. For cellsync's own protocol it is the
  controller's reaction alone: no decision there rests on where the other robot was seen
  (a robot moves only in segments granted against the other's plan, PROTOCOL.md
  section 8), so a late report delays motion and never makes it unsafe. A policy that
  decides from positions (the paper's, a zone lock's clear-of-zone line) acts on
  positions late by the I/O scan and the link's p99 delay too, and adds them;
- braking(v): each joint decelerating at its joint_accel from its speed in the segment
  turns by w^2 / (2 a); the robot's points move by at most the lever-arm bound of that.
  A controlled stop stays on the path; the margin covers a stop that does not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gateway.config import BasePose, Body
from gateway.geometry.kinematics import ScaraModel
from gateway.geometry.workspace.capsules import PARTS, capsule_axes, part_motion_bounds, radii
from gateway.geometry.workspace.segdist import segment_distance_soa

Array = NDArray[np.float64]

# Refinement stops when no point moves more than this within a sub-interval (mm): the
# most by which the map is more cautious than the geometry.
SAMPLE_BOUND_MM = 1.0
# Halvings at most (a 4 deg segment of an s600 needs about 6 to reach 1 mm).
MAX_LEVELS = 12


@dataclass(frozen=True)
class Mover:
    """One robot as the geometry sees it."""

    model: ScaraModel
    body: Body
    base: BasePose
    joint_accel: tuple[float, float, float, float] = (2000.0, 4000.0, 4000.0, 6000.0)


@dataclass(frozen=True)
class Sweep:
    """A path's segments: start joints q (n, 4), step dq (n, 4), each part's motion bound
    over the whole segment (n, PARTS), and each segment's stopping margin (n,), mm."""

    mover: Mover
    q: Array
    dq: Array
    bounds: Array
    margin: Array

    @property
    def segments(self) -> int:
        return int(self.q.shape[0])

    def axes(self, seg: NDArray[np.intp], frac: Array) -> Array:
        """Capsule axes of segment seg at fraction frac of it: (k, PARTS, 2, 3)."""
        q = self.q[seg] + frac[:, None] * self.dq[seg]
        m = self.mover
        return capsule_axes(m.model, m.body, m.base, q)


def sweep(mover: Mover, q: ArrayLike, margin: ArrayLike | float = 0.0) -> Sweep:
    """The joint path q (n + 1, 4) as n segments, each with its stopping margin (mm)."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4 or q.shape[0] < 2:
        raise ValueError(f"a path is (n + 1, 4) joint waypoints with n >= 1, got {q.shape}")
    dq = np.diff(q, axis=0)
    n = dq.shape[0]
    return Sweep(
        mover=mover,
        q=q[:-1].copy(),
        dq=dq,
        bounds=part_motion_bounds(mover.model, mover.body, dq),
        margin=np.broadcast_to(np.asarray(margin, dtype=float), (n,)).copy(),
    )


# Segment pairs refined together: bounds the temporaries (a few hundred bytes per pair
# and level) whatever the paths' lengths.
PAIRS_PER_BATCH = 4096


def conflict_map(a: Sweep, b: Sweep, extra: float = 0.0, floor: float = 0.0) -> NDArray[np.bool_]:
    """Whether segment i of a and segment j of b may come within their threshold,
    max(a.margin[i] + b.margin[j] + extra, floor) (mm): (n_a, n_b). See the module
    docstring."""
    out = np.zeros((a.segments, b.segments), dtype=bool)
    ia, ib = (
        g.ravel() for g in np.meshgrid(np.arange(a.segments), np.arange(b.segments), indexing="ij")
    )
    for lo in range(0, ia.size, PAIRS_PER_BATCH):
        _refine(
            a, b, ia[lo : lo + PAIRS_PER_BATCH], ib[lo : lo + PAIRS_PER_BATCH], extra, floor, out
        )
    return out


def _refine(
    a: Sweep,
    b: Sweep,
    ia: NDArray[np.intp],
    ib: NDArray[np.intp],
    extra: float,
    floor: float,
    out: NDArray[np.bool_],
) -> None:
    """Decide the pairs (ia, ib) into `out`, halving the sub-interval of whichever robot
    moves more in it (its part bound is the larger) until each pair is decided."""
    la = np.zeros(ia.size, dtype=np.int64)  # halvings of a's sub-interval so far
    lb = np.zeros(ib.size, dtype=np.int64)
    sa = np.zeros(ia.size, dtype=np.int64)  # which sub-interval, at that level
    sb = np.zeros(ib.size, dtype=np.int64)
    ra, rb = radii(a.mover.body), radii(b.mover.body)
    for _ in range(2 * MAX_LEVELS + 1):
        if ia.size == 0:
            return
        wa, wb = 2.0**la, 2.0**lb
        axa = a.axes(ia, np.asarray((sa + 0.5) / wa, dtype=np.float64))
        axb = b.axes(ib, np.asarray((sb + 0.5) / wb, dtype=np.float64))
        gap = _part_gaps(axa, axb) - ra[None, :, None] - rb[None, None, :]
        ha = a.bounds[ia] / (2.0 * wa[:, None])  # (k, PARTS): half a sub-interval's motion
        hb = b.bounds[ib] / (2.0 * wb[:, None])
        threshold = np.maximum(a.margin[ia] + b.margin[ib] + extra, floor)
        upper = gap.min(axis=(1, 2))
        lower = (gap - ha[:, :, None] - hb[:, None, :]).min(axis=(1, 2))
        certain = upper < threshold
        out[ia[certain], ib[certain]] = True
        ma, mb = ha.max(axis=1), hb.max(axis=1)
        finest = np.maximum(ma, mb) <= SAMPLE_BOUND_MM
        deep = (la >= MAX_LEVELS) & (lb >= MAX_LEVELS)
        open_ = ~certain & (lower < threshold) & ~out[ia, ib]
        stop = open_ & (finest | deep)
        out[ia[stop], ib[stop]] = True  # at the finest: a conflict unless clear
        keep = open_ & ~stop
        ia, ib, la, lb, sa, sb = ia[keep], ib[keep], la[keep], lb[keep], sa[keep], sb[keep]
        split_a = (ma[keep] >= mb[keep]) & (la < MAX_LEVELS) | (lb >= MAX_LEVELS)
        # Two children each: the halves of the split robot's sub-interval.
        ia, ib = np.repeat(ia, 2), np.repeat(ib, 2)
        half = np.tile(np.array([0, 1]), keep.sum())
        sa2, sb2 = np.repeat(sa, 2), np.repeat(sb, 2)
        la2, lb2 = np.repeat(la, 2), np.repeat(lb, 2)
        split2 = np.repeat(split_a, 2)
        sa = np.where(split2, sa2 * 2 + half, sa2)
        sb = np.where(split2, sb2, sb2 * 2 + half)
        la = np.where(split2, la2 + 1, la2)
        lb = np.where(split2, lb2, lb2 + 1)


def gaps_at(axes_a: Array, axes_b: Array, body_a: Body, body_b: Body) -> Array:
    """The surface gap of two robots at matching instants: axes (k, PARTS, 2, 3) -> (k,)."""
    gap = _part_gaps(axes_a, axes_b) - radii(body_a)[None, :, None] - radii(body_b)[None, None, :]
    return np.asarray(gap.min(axis=(1, 2)))


def _part_gaps(axa: Array, axb: Array) -> Array:
    """Axis distance of every part of a to every part of b: (k, PARTS, PARTS)."""
    k = axa.shape[0]
    ea = np.broadcast_to(axa[:, :, None], (k, PARTS, PARTS, 2, 3)).reshape(-1, 2, 3)
    eb = np.broadcast_to(axb[:, None, :], (k, PARTS, PARTS, 2, 3)).reshape(-1, 2, 3)
    d = segment_distance_soa(
        np.ascontiguousarray(ea[:, 0].T),
        np.ascontiguousarray(ea[:, 1].T),
        np.ascontiguousarray(eb[:, 0].T),
        np.ascontiguousarray(eb[:, 1].T),
    )
    return d.reshape(k, PARTS, PARTS)


# --- the clearance safety needs ----------------------------------------------------------


def stop_margins(mover: Mover, dq: ArrayLike, duration: ArrayLike, reaction_s: float) -> Array:
    """Each segment's stopping margin (module docstring), mm: dq (n, 4), duration (n,)."""
    dq = np.abs(np.asarray(dq, dtype=float))
    dur = np.asarray(duration, dtype=float)
    rate = dq / np.where(dur > 0, dur, np.inf)[:, None]  # deg/s (mm/s for J3)
    speed = part_motion_bounds(mover.model, mover.body, rate).max(axis=-1)  # mm/s
    turn = rate * rate / (2.0 * np.asarray(mover.joint_accel))
    braking = part_motion_bounds(mover.model, mover.body, turn).max(axis=-1)
    return np.asarray(mover.body.tracking_mm + speed * reaction_s + braking)


@dataclass(frozen=True)
class Clearance:
    """What the margins of one robot's path are made of, at its fastest segment (mm, s)."""

    robot: str
    speed_mmps: float
    reaction_s: float
    reaction_mm: float
    braking_mm: float
    tracking_mm: float
    margin_mm: float

    def summary(self) -> dict[str, object]:
        return {
            "robot": self.robot,
            "speed_mmps": round(self.speed_mmps, 1),
            "reaction_ms": round(self.reaction_s * 1000, 3),
            "reaction_mm": round(self.reaction_mm, 3),
            "braking_mm": round(self.braking_mm, 3),
            "tracking_mm": round(self.tracking_mm, 3),
            "margin_mm": round(self.margin_mm, 3),
        }


def clearance_summary(
    robot: str, mover: Mover, dq: ArrayLike, duration: ArrayLike, reaction_s: float
) -> Clearance:
    """The margin of the path's fastest segment, with its parts."""
    dq = np.abs(np.asarray(dq, dtype=float))
    dur = np.asarray(duration, dtype=float)
    rate = dq / np.where(dur > 0, dur, np.inf)[:, None]
    speed = part_motion_bounds(mover.model, mover.body, rate).max(axis=-1)
    k = int(np.argmax(speed)) if speed.size else 0
    turn = rate[k] * rate[k] / (2.0 * np.asarray(mover.joint_accel))
    braking = float(part_motion_bounds(mover.model, mover.body, turn).max())
    v = float(speed[k]) if speed.size else 0.0
    track = mover.body.tracking_mm
    return Clearance(
        robot, v, reaction_s, v * reaction_s, braking, track, track + v * reaction_s + braking
    )
