"""Where a stopped run can go on from: each robot located in the plan by its pose.

After a fault (or a stop, or a gateway that died mid-segment) the robots stand at the
end of the segment each last completed, or stopped together inside one segment. A run
resumes only when every robot stands at the same plan point, or at the same fraction of
the same segment (within the start tolerance, the mismatch lockstep tolerates at every
segment start anyway). Pure: poses and plans in, a resume point or a refusal out.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gateway.geometry.carry.planner import Plan
from gateway.geometry.frames import pose_error
from gateway.run.errors import CarryRefused
from protocol import messages as m

Pose = tuple[float, float, float, float]
NOWHERE = (-1, 0.0)  # at no plan point and inside no segment


@dataclass(frozen=True)
class ResumePoint:
    point: int  # the plan point the run goes on from (the last completed segment)
    fraction: float  # 0.0 at that point; else the robots stand this far into segment point+1
    counted: Mapping[str, int]  # per robot, the last segment the controller or journal counted
    here: Mapping[str, Pose] | None  # the robots' poses, when they stand inside the segment


def near(
    pose: Sequence[float] | NDArray[np.float64],
    point: Sequence[float] | NDArray[np.float64],
    tol: float,
) -> bool:
    """Within ``tol`` mm of the point and ``tol`` degrees of its yaw."""
    mm, deg = pose_error(pose, point)
    return mm <= tol and deg <= tol


def locate(
    points: NDArray[np.float64], pose: Sequence[float], k0: int, tol: float
) -> tuple[int, float]:
    """Where a robot stands near plan point k0: (k, 0.0) at point k, (k, f) a fraction f
    into segment k + 1 (both robots stopped together inside it, as when the gateway died
    mid-segment), NOWHERE at neither."""
    here = np.asarray(pose, dtype=float)
    for k in (k0, k0 + 1, k0 - 1):
        if 0 <= k < len(points) and near(here, points[k], tol):
            return (k, 0.0)
    for k in (k0, k0 - 1):
        if 0 <= k < len(points) - 1:
            a, b = points[k], points[k + 1]
            span = b[:3] - a[:3]
            length2 = float(span @ span)
            f = float((here[:3] - a[:3]) @ span / length2) if length2 > 0 else 0.0
            if 0.0 < f < 1.0 and near(here, a + f * (b - a), tol):
                return (k, f)
    return NOWHERE


def spread(the_plan: Plan, at: Mapping[str, tuple[int, float]], common: float) -> float:
    """The farthest any robot stands from the common fraction of its segment, mm."""
    worst = 0.0
    for rp in the_plan.robots:
        k, f = at[rp.robot]
        if 0 <= k < the_plan.segments:
            length = float(np.linalg.norm(rp.points[k + 1][:3] - rp.points[k][:3]))
            worst = max(worst, abs(f - common) * length)
    return worst


def resume_point(
    the_plan: Plan,
    states: Mapping[str, m.State],
    counted: Mapping[str, int],
    tol: float,
    run_id: int,
) -> ResumePoint:
    """Where run ``run_id`` goes on from, given each robot's state and the last segment
    counted for it (by its controller, or the journal if the controller lost the run)."""
    at = {
        rp.robot: locate(rp.points, states[rp.robot].pose, counted[rp.robot], tol)
        for rp in the_plan.robots
    }
    points = {k for k, _ in at.values()}
    common = sum(f for _, f in at.values()) / len(at)
    if len(points) != 1 or NOWHERE[0] in points or spread(the_plan, at, common) > tol:
        where = ", ".join(
            f"{n} is at no plan point or segment"
            if k < 0
            else f"{n} stands at point {k}"
            if f == 0.0
            else f"{n} stands {f:.0%} into segment {k + 1}"
            for n, (k, f) in sorted(at.items())
        )
        raise CarryRefused(
            f"run {run_id}: the robots are not at one plan point ({where}); bring them to the "
            "same point (the end of the segment the first one finished) before the carry "
            "can go on"
        )
    j = points.pop()
    if j >= the_plan.segments:
        raise CarryRefused(f"run {run_id}: every segment is done")
    here = {n: states[n].pose for n in states} if common > 0.0 else None
    return ResumePoint(point=j, fraction=common, counted=dict(counted), here=here)
