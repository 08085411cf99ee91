"""A workspace task: two robots working independently in one space, planned into paths.

Each robot repeats a job `cycles` times: from above its own stack, down to pick (dwell), up,
across to above a fixture, down to place (dwell), up, and back above its stack, where it
is parked between jobs.
Fixtures are named and may be shared. Poses are in the cell frame (mm, degrees); the robot
works in its `arm` configuration from the cell file.

Every motion between two of those waypoints is joint-linear (V+ MOVE between precision
points; the vertical ones change J3 alone), cut into segments no joint of which moves more
than `max_segment_deg` (mm for J3): the unit at which the privilege protocol decides
(PROTOCOL.md, section 8). A dwell is a segment that stays put; so are the first and the
last segment of a path (no time): the coordination diagram then has a cell for "standing
at the start" and one for "parked at the end". Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gateway.config import CellConfig, RobotConfig
from gateway.errors import LocatedError
from gateway.geometry.frames import to_robot
from gateway.geometry.kinematics import ScaraModel, Unreachable, inverse
from gateway.geometry.workspace.capsules import motion_bound
from protocol.errors import CellsyncError
from protocol.messages import MAX_POINT_DURATION_S

Array = NDArray[np.float64]
Pose = tuple[float, float, float, float]


class TaskError(LocatedError):
    """A task that cannot be planned."""


@dataclass(frozen=True)
class Fixture:
    name: str
    pose: Pose


@dataclass(frozen=True)
class RobotJob:
    robot: str
    stack: Pose  # the top pick pose of its stack
    fixtures: tuple[str, ...]  # placed on in turn, cycling
    stack_pitch_mm: float = 0.0  # how much lower each next pick is
    dwell_s: float = 0.3  # at each pick and each place
    start_s: float = 0.0  # when it starts, after the run's start (a phase)


@dataclass(frozen=True)
class TaskSettings:
    cycles: int = 3
    approach_mm: float = 60.0  # above a pick or place pose: where vertical moves begin
    max_segment_deg: float = 4.0  # the largest joint step of a segment (mm for J3)
    speed_fraction: float = 0.5  # of each joint's speed (cell file's joint_speed)
    clearance_mm: float | None = None  # None: the clearance safety needs (clearance.py)


@dataclass(frozen=True)
class WorkspaceTask:
    name: str
    settings: TaskSettings
    jobs: tuple[RobotJob, RobotJob]
    fixtures: tuple[Fixture, ...]
    source: str = "<memory>"

    def fixture(self, name: str) -> Fixture:
        for f in self.fixtures:
            if f.name == name:
                return f
        raise KeyError(name)


@dataclass(frozen=True)
class RobotPath:
    """One robot's whole run: joint waypoints q (n + 1, 4); segment k is q[k] -> q[k + 1]
    in duration[k] seconds; `dwell[k]` marks a segment that stands still (pick or place);
    `step[k]` names the step it belongs to (for the journal and the pictures)."""

    robot: str
    q: Array
    duration: Array
    dwell: NDArray[np.bool_]
    step: tuple[str, ...]
    start_s: float = 0.0
    speed_mmps: float = 0.0  # the fastest any point of the robot moves on this path

    @property
    def segments(self) -> int:
        return int(self.duration.shape[0])


@dataclass(frozen=True)
class _Waypoint:
    pose: Pose
    step: str
    dwell_s: float = 0.0


def waypoints(task: WorkspaceTask, job: RobotJob) -> list[_Waypoint]:
    up = task.settings.approach_mm
    out = [_Waypoint(_above(job.stack, up), "start")]
    for c in range(task.settings.cycles):
        pick = _lower(job.stack, c * job.stack_pitch_mm)
        fx = task.fixture(job.fixtures[c % len(job.fixtures)])
        out += [
            _Waypoint(pick, f"cycle {c + 1}: pick", job.dwell_s),
            _Waypoint(_above(pick, up), f"cycle {c + 1}: lift"),
            _Waypoint(_above(fx.pose, up), f"cycle {c + 1}: above {fx.name}"),
            _Waypoint(fx.pose, f"cycle {c + 1}: place on {fx.name}", job.dwell_s),
            _Waypoint(_above(fx.pose, up), f"cycle {c + 1}: clear of {fx.name}"),
            _Waypoint(_above(job.stack, up), f"cycle {c + 1}: back above stack"),
        ]
    return out


def _above(p: Pose, dz: float) -> Pose:
    return (p[0], p[1], p[2] + dz, p[3])


def _lower(p: Pose, dz: float) -> Pose:
    return (p[0], p[1], p[2] - dz, p[3])


def plan_paths(cell: CellConfig, task: WorkspaceTask) -> tuple[RobotPath, RobotPath]:
    """Both robots' paths; every problem (unknown robot or fixture, an unreachable pose)
    is reported at once, naming the job and the step."""
    problems: list[str] = []
    paths: list[RobotPath] = []
    names = [r.name for r in cell.robots]
    for n, job in enumerate(task.jobs):
        key = f"robot[{n}]"
        if job.robot not in names:
            problems.append(f"{key}.name: {job.robot!r} is not a robot of the cell {names}")
            continue
        missing = [f for f in job.fixtures if f not in {x.name for x in task.fixtures}]
        if missing:
            problems.append(f"{key}.fixtures: no fixture named {missing[0]!r}")
            continue
        try:
            paths.append(_path(cell.robot(job.robot), task, job))
        except Unreachable as e:
            step = waypoints(task, job)[e.index].step
            problems.append(f"{key} ({job.robot}), {step}: {e}")
        except TooManySegments as e:
            problems.append(
                f"task.max_segment_deg: {job.robot}'s path would be cut into {e} (raise it)"
            )
    if not problems and task.jobs[0].robot == task.jobs[1].robot:
        problems.append(f"robot[1].name: both jobs are for {task.jobs[0].robot!r}")
    for p in paths:  # what plans must download: a point line carries up to an hour
        longest = float(p.duration.max())
        if longest > MAX_POINT_DURATION_S:
            problems.append(
                f"task.speed_fraction: a segment of {p.robot} would take {longest:.6g} s, longer "
                f"than a point line can carry ({MAX_POINT_DURATION_S:g} s): raise it"
            )
    if problems:
        raise TaskError(task.source, problems)
    return paths[0], paths[1]


# A robot's path is cut into at most this many segments, counted before any is made: the
# coordination diagram of two paths has their product of cells (gateway/geometry/workspace
# .py bounds that), and a task with a tiny max_segment_deg must be refused, not computed.
MAX_PATH_SEGMENTS = 100_000


class TooManySegments(CellsyncError):
    """A path would be cut into more segments than MAX_PATH_SEGMENTS."""


def _path(robot: RobotConfig, task: WorkspaceTask, job: RobotJob) -> RobotPath:
    model = ScaraModel.from_config(robot.kinematics)
    wps = waypoints(task, job)
    cell_poses = np.array([w.pose for w in wps])
    q_wp = inverse(model, to_robot(robot.base, cell_poses), robot.lefty)
    legs = np.abs(np.diff(q_wp, axis=0)).max(axis=1)
    count = float(np.maximum(1, np.ceil(legs / task.settings.max_segment_deg - 1e-9)).sum())
    if count > MAX_PATH_SEGMENTS:
        raise TooManySegments(f"{count:.0f} segments, over {MAX_PATH_SEGMENTS:,}")
    # The start: a segment of no motion and no time.
    qs: list[Array] = [q_wp[0], q_wp[0].copy()]
    durations: list[float] = [0.0]
    dwell: list[bool] = [True]
    step: list[str] = ["start"]
    speeds = np.array(robot.kinematics.joint_speed) * task.settings.speed_fraction
    fastest = 0.0
    for w, q0, q1 in zip(wps[1:], q_wp[:-1], q_wp[1:], strict=True):
        dq = q1 - q0
        n = max(1, math.ceil(float(np.abs(dq).max()) / task.settings.max_segment_deg - 1e-9))
        if float(np.abs(dq).max()) > 0:
            for k in range(1, n + 1):
                qs.append(q0 + dq * (k / n))
                d = float(np.max(np.abs(dq / n) / speeds))
                durations.append(d)
                dwell.append(False)
                step.append(w.step)
                fastest = max(fastest, float(motion_bound(model, robot.body, dq / n)) / d)
        if w.dwell_s > 0:
            qs.append(q1.copy())
            durations.append(w.dwell_s)
            dwell.append(True)
            step.append(w.step)
    qs.append(qs[-1].copy())  # parked at the end: no motion, no time
    durations.append(0.0)
    dwell.append(True)
    step.append("end")
    return RobotPath(
        robot=robot.name,
        q=np.array(qs),
        duration=np.array(durations),
        dwell=np.array(dwell),
        step=tuple(step),
        start_s=job.start_s,
        speed_mmps=fastest,
    )
