"""A workspace task planned and validated: both robots' paths, their stopping margins, the
conflict map and the coordination diagram. Pure numpy, no I/O; `cellsync plan TASK`
prints its summary, `cellsync plot workspace TASK` draws it, `cellsync run workspace`
runs it under the supervisor (gateway/run/workspace/supervisor.py).

Validated completely before anything moves: every pose reachable (gateway/geometry/
task.py), both robots standing at their starts keep their clearance, and some schedule
lets both finish moving forward (the start cell is viable), else the error names the
steps that block each other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gateway.config import CellConfig
from gateway.geometry.kinematics import ScaraModel
from gateway.geometry.workspace.clearance import (
    Clearance,
    Mover,
    Sweep,
    clearance_summary,
    conflict_map,
    stop_margins,
    sweep,
)
from gateway.geometry.workspace.coordination import viable
from gateway.geometry.workspace.task import RobotPath, TaskError, WorkspaceTask, plan_paths

# A link delay the cell's network keeps 99 % of the time, one way (s). Only the
# position-based figure printed beside cellsync's uses it (clearance.py).
LINK_P99_S = 0.002


@dataclass(frozen=True)
class WorkspacePlan:
    task: WorkspaceTask
    paths: tuple[RobotPath, RobotPath]
    sweeps: tuple[Sweep, Sweep]
    conflict: NDArray[np.bool_]
    viable: NDArray[np.bool_]
    clearance: tuple[Clearance, Clearance]
    position_based: tuple[Clearance, Clearance]

    def summary(self) -> dict[str, Any]:
        a, b = self.paths
        return {
            "task": self.task.name,
            "robots": [a.robot, b.robot],
            "segments": [a.segments, b.segments],
            "alone_s": [round(float(a.duration.sum()), 3), round(float(b.duration.sum()), 3)],
            "conflicting_pairs": int(self.conflict.sum()),
            "conflicting_fraction": round(float(self.conflict.mean()), 4),
            "clearance": [c.summary() for c in self.clearance],
            "clearance_floor_mm": self.task.settings.clearance_mm,
            "position_based_margin_mm": [round(c.margin_mm, 3) for c in self.position_based],
        }


def movers(cell: CellConfig, paths: tuple[RobotPath, RobotPath]) -> tuple[Mover, Mover]:
    out = []
    for p in paths:
        r = cell.robot(p.robot)
        out.append(
            Mover(ScaraModel.from_config(r.kinematics), r.body, r.base, r.kinematics.joint_accel)
        )
    return out[0], out[1]


# The coordination diagram's cells (one per pair of segments), checked before any is
# computed: its maps are several bytes a cell, and planning takes about 5 s per million
# cells on a cell PC's core. Four million (two paths of 2,000 segments) plan in under a
# minute in some 100 MB; the reported 74,218 x 74,218 would have asked for 41 GiB.
MAX_DIAGRAM_CELLS = 4_000_000


def plan_workspace(cell: CellConfig, task: WorkspaceTask) -> WorkspacePlan:
    paths = plan_paths(cell, task)
    check_diagram_size(task.source, paths)
    mv = movers(cell, paths)
    clear, late = [], []
    for m, p in zip(mv, paths, strict=True):
        dq = np.diff(p.q, axis=0)
        clear.append(clearance_summary(p.robot, m, dq, p.duration, m.body.reaction_s))
        scan = _scan_s(cell, p.robot)
        late.append(
            clearance_summary(p.robot, m, dq, p.duration, m.body.reaction_s + scan + LINK_P99_S)
        )
    sweeps, conflict, ok = coordinate(cell, paths, task.settings.clearance_mm or 0.0)
    plan = WorkspacePlan(
        task, paths, sweeps, conflict, ok, (clear[0], clear[1]), (late[0], late[1])
    )
    _check_schedule(plan)
    return plan


def check_diagram_size(source: str, paths: tuple[RobotPath, RobotPath]) -> None:
    """Refuse, naming the key, two paths whose diagram would be too large to plan."""
    a, b = (p.segments for p in paths)
    if a * b > MAX_DIAGRAM_CELLS:
        raise TaskError(
            source,
            [
                f"task.max_segment_deg: the paths' coordination diagram would have {a:,} x {b:,} "
                f"= {a * b:,} cells, over {MAX_DIAGRAM_CELLS:,} (raise it)"
            ],
        )


def coordinate(
    cell: CellConfig, paths: tuple[RobotPath, RobotPath], floor: float = 0.0
) -> tuple[tuple[Sweep, Sweep], NDArray[np.bool_], NDArray[np.bool_]]:
    """Two paths' swept volumes (each segment with its stopping margin), their conflict map
    (``floor``: a clearance no pair may come under, whatever the margins) and its viable
    cells: what the supervisor needs to run them (a task's, an approach's, a resume's)."""
    mv = movers(cell, paths)
    sw = tuple(
        sweep(m, p.q, stop_margins(m, np.diff(p.q, axis=0), p.duration, m.body.reaction_s))
        for m, p in zip(mv, paths, strict=True)
    )
    conflict = conflict_map(sw[0], sw[1], floor=floor)
    return (sw[0], sw[1]), conflict, viable(conflict)


def _scan_s(cell: CellConfig, robot: str) -> float:
    io = cell.robot(robot).io
    return io.scan_period_s if io is not None else 0.016


def _check_schedule(plan: WorkspacePlan) -> None:
    a, b = plan.paths
    c = plan.conflict
    problems = []
    if c[0, 0]:
        problems.append(
            f"{a.robot} and {b.robot} standing at their starts are closer than "
            "their clearance: start them apart (run approach)"
        )
    elif not plan.viable[0, 0]:
        problems.append(
            "no schedule lets both robots finish: "
            + "; ".join(_blockers(plan))
            + ". Move a stack or fixture, or let one robot park elsewhere"
        )
    if c[-1, -1]:
        problems.append(
            f"{a.robot} and {b.robot} parked at their ends are closer than their clearance"
        )
    if problems:
        raise TaskError(plan.task.source, problems)


def _blockers(plan: WorkspacePlan) -> list[str]:
    """Steps of one robot that conflict with the other robot parked at its start or end."""
    a, b = plan.paths
    c = plan.conflict
    out = []
    for who, other, row, when in (
        (b, a, c[0], "start"),
        (b, a, c[-1], "end"),
        (a, b, c[:, 0], "start"),
        (a, b, c[:, -1], "end"),
    ):
        steps = sorted({who.step[j] for j in np.flatnonzero(row)})
        if steps:
            out.append(f"{who.robot}'s {steps[0]!r} meets {other.robot} parked at its {when}")
    return out[:2] or ["the two paths block each other"]
