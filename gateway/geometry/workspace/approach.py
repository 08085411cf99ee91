"""`cellsync run approach FILE`: each robot from where it stands to the start of a plan
(move file) or a task (task file), through the shared workspace's interlock. Pure numpy.

Each robot's approach is a joint-linear path from its joints now to its start joints, cut
like a task's (gateway/geometry/workspace/task.py) and run as a workspace run: the conflict map of
the two approaches, the supervisor's grants, the same checks. An approach has no path
travelled yet, so no retreat can help it: if no forward schedule lets both arrive (their
ways cross where one of them stands), it is refused, naming which robot to jog clear.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gateway.config import CellConfig
from gateway.geometry.workspace.clearance import Sweep
from gateway.geometry.workspace.plan import coordinate
from gateway.geometry.workspace.task import RobotPath, TaskError

Array = NDArray[np.float64]

APPROACH_SEGMENT_DEG = 4.0  # the largest joint step of an approach's segment (mm for J3)
APPROACH_SPEED_FRACTION = 0.2  # of each joint's speed: an approach goes slowly
ARRIVED_DEG = 0.01  # a robot this close (every joint) to its start needs no approach


@dataclass(frozen=True)
class ApproachPlan:
    paths: tuple[RobotPath, RobotPath]
    sweeps: tuple[Sweep, Sweep]
    conflict: NDArray[np.bool_]
    viable: NDArray[np.bool_]

    def summary(self) -> dict[str, object]:
        return {
            "robots": [p.robot for p in self.paths],
            "segments": [p.segments for p in self.paths],
            "alone_s": [round(float(p.duration.sum()), 3) for p in self.paths],
            "conflicting_pairs": int(self.conflict.sum()),
        }


def plan_approach(
    cell: CellConfig, here: dict[str, Array], start: dict[str, Array], source: str = "<approach>"
) -> ApproachPlan:
    """Both robots from their joints `here` to their joints `start` (robot name -> (4,))."""
    names = [r.name for r in cell.robots][:2]
    paths = tuple(
        _path(cell, n, np.asarray(here[n], float), np.asarray(start[n], float)) for n in names
    )
    pa, pb = paths[0], paths[1]
    sw, conflict, ok = coordinate(cell, (pa, pb))
    if conflict[0, 0]:
        raise TaskError(
            source,
            [
                f"{pa.robot} and {pb.robot} stand closer than their clearance "
                "now: jog one of them clear first"
            ],
        )
    if not ok[0, 0]:
        blocked = [p.robot for p, row in ((pb, conflict[0]), (pa, conflict[:, 0])) if row.any()]
        who = blocked[0] if blocked else pa.robot
        other = pb.robot if who == pa.robot else pa.robot
        why = (
            f"no order lets both robots reach their starts: {who}'s way crosses where "
            f"{other} stands; jog {other} clear first"
        )
        raise TaskError(source, [why])
    return ApproachPlan((pa, pb), sw, conflict, ok)


def _path(cell: CellConfig, robot: str, q0: Array, q1: Array) -> RobotPath:
    r = cell.robot(robot)
    speeds = np.array(r.kinematics.joint_speed) * APPROACH_SPEED_FRACTION
    dq = q1 - q0
    big = float(np.abs(dq).max())
    n = 0 if big < ARRIVED_DEG else max(1, math.ceil(big / APPROACH_SEGMENT_DEG - 1e-9))
    qs = [q0, q0.copy()]  # standing at the start: no motion, no time
    durations = [0.0]
    for k in range(1, n + 1):
        qs.append(q0 + dq * (k / n))
        durations.append(float(np.max(np.abs(dq / n) / speeds)))
    qs.append(qs[-1].copy())  # arrived: no motion, no time
    durations.append(0.0)
    steps = ("here", *(["approach"] * n), "start")
    return RobotPath(
        robot=robot,
        q=np.array(qs),
        duration=np.array(durations),
        dwell=np.array([True, *([False] * n), True]),
        step=steps,
    )
