"""Where a stopped workspace run goes on from: each robot located on its own path by its
joints, the rest of both paths, and their conflict map anew. Pure: poses, joints and
plans in, a plan to run or a refusal out.

Unlike a carry's robots, a workspace run's robots stand at different points of their own
paths when it stops (each at or inside its reservation). Each is found near the segment
its controller (or the journal) last counted: at a path point, or a fraction into the
next segment (ABORT braked it there). A joint-interpolated MOVE moves every joint by the
same fraction of its segment, so the joints give the fraction and the pose confirms it.
NOT CONFIRMED for the real controller: that ABORT's deceleration stays on that line (the
simulated arms' does). If it does not, the robot is found on no segment and the resume is
refused, naming it: never a guess.

The resumed run's path for each robot starts where it stands and follows the rest of the
original path. Like every path it begins with a zero-time rest (the robot standing where
it is: the diagram's start cell is both robots standing, not both moving); that rest is
the original segment the robot last completed, already journalled by the run before. The
conflict map is computed for these paths, and the start must be viable (some schedule
lets both finish moving forward), else the resume is refused, naming who blocks whom.

A stop or a fault leaves both robots inside their reservations. Those never conflict and
their far corner is viable, so every cell between is viable too (both can go forward to
the corner): a resume after either never needs a retreat. Robots moved by hand since may
stand where no order lets both finish: then the refusal says so.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gateway.config import CellConfig
from gateway.geometry.frames import pose_error
from gateway.geometry.kinematics import ScaraModel, forward
from gateway.geometry.workspace.plan import coordinate
from gateway.geometry.workspace.task import RobotPath
from protocol.errors import CellsyncError

Array = NDArray[np.float64]
NOWHERE = (-1, 0.0)


class ResumeRefused(CellsyncError):
    """Why the run cannot go on from where the robots stand (nothing was moved)."""


@dataclass(frozen=True)
class ResumedPlan:
    """The rest of a workspace run, as a workspace run executes it (WorkspaceRun)."""

    paths: tuple[RobotPath, RobotPath]
    conflict: NDArray[np.bool_]
    viable: NDArray[np.bool_]
    offsets: tuple[int, int]  # per robot: the original segment before this run's segment 1
    standing: tuple[bool, bool]  # per robot: its segment 1 is the rest where it stood


def locate(
    model: ScaraModel, q: Array, joints: Sequence[float], pose: Sequence[float], k0: int, tol: float
) -> tuple[int, float]:
    """Where a robot stands on its path q (n + 1, 4) near point k0 (the last segment
    counted for it): (k, 0.0) at point k, (k, f) a fraction f into segment k + 1, or
    NOWHERE; within ``tol`` mm and degrees of the pose. Point k0 is tried first: a dwell
    repeats its point, and a dwell run again is safe where one skipped is not."""
    here = np.asarray(joints, dtype=float)
    n = len(q) - 1
    for k in (k0, k0 + 1, k0 - 1):
        if 0 <= k <= n and _near(model, q[k], pose, tol):
            return (k, 0.0)
    for k in (k0, k0 + 1, k0 - 1):
        if 0 <= k < n:
            dq = q[k + 1] - q[k]
            big = int(np.argmax(np.abs(dq)))
            if abs(float(dq[big])) < 1e-9:
                continue
            f = float((here[big] - q[k][big]) / dq[big])  # every joint shares the fraction
            if 0.0 < f < 1.0 and _near(model, q[k] + f * dq, pose, tol):
                return (k, f)
    return NOWHERE


def _near(model: ScaraModel, q: Array, pose: Sequence[float], tol: float) -> bool:
    mm, deg = pose_error(forward(model, q[None, :])[0], pose)
    return mm <= tol and deg <= tol


def rest_of(
    path: RobotPath, k: int, f: float, joints: Sequence[float]
) -> tuple[RobotPath, int, bool]:
    """The path from where the robot stands (point k, or f into segment k + 1, at
    ``joints``) to its end, its offset (the original segment before its segment 1), and
    whether its segment 1 is a rest where it stands (original segment k, done before).
    At point 0 the path is the original (it starts with its own rest); at its end, only
    the rest."""
    if k == 0 and f == 0.0:
        return path, 0, False
    n = path.segments
    here = np.asarray(joints, dtype=float) if f > 0.0 else path.q[k]
    q = np.concatenate((here[None, :], here[None, :], path.q[k + 1 :]))
    duration = np.concatenate(([0.0], path.duration[k:]))
    if f > 0.0 and k < n:  # its next segment starts inside, and lasts what is left of it
        duration[1] *= 1.0 - f
    dwell = np.concatenate(([True], path.dwell[k:]))
    step = (path.step[k - 1], *path.step[k:])
    rest = RobotPath(
        robot=path.robot, q=q, duration=duration, dwell=dwell, step=step, speed_mmps=path.speed_mmps
    )
    return rest, k - 1, True


def plan_rest(
    cell: CellConfig,
    paths: tuple[RobotPath, RobotPath],
    at: Mapping[str, tuple[int, float]],
    joints: Mapping[str, Sequence[float]],
    floor: float,
    run_id: int,
) -> ResumedPlan:
    """Both robots' rests and their conflict map; refused if they cannot both finish."""
    lost = [
        f"{p.robot} stands on no point or segment of its path near where it stopped"
        for p in paths
        if at[p.robot][0] < 0
    ]
    if lost:
        raise ResumeRefused(
            f"run {run_id}: " + "; ".join(lost) + ": it was moved since. "
            "`cellsync run approach` brings both to the task's start (the task "
            "then runs again from its beginning)"
        )
    rests = [rest_of(p, *at[p.robot], joints[p.robot]) for p in paths]
    new = (rests[0][0], rests[1][0])
    _, conflict, ok = coordinate(cell, new, floor)
    a, b = new
    if conflict[0, 0]:
        raise ResumeRefused(
            f"run {run_id}: {a.robot} and {b.robot} stand closer than their "
            "clearance: jog one of them clear first"
        )
    if not ok[0, 0]:
        raise ResumeRefused(
            f"run {run_id}: from where they stand, no order lets both robots finish "
            f"({a.robot} at its {a.step[0]!r}, {b.robot} at its {b.step[0]!r}): they were "
            "moved since; `cellsync run approach` brings both to the task's start"
        )
    return ResumedPlan(new, conflict, ok, (rests[0][1], rests[1][1]), (rests[0][2], rests[1][2]))
