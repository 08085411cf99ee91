"""The workspace task file (TOML): fixtures, each robot's job, how to plan.

    [task]
    name = "assembly"
    cycles = 3                         # each robot's job, repeated
    approach_mm = 60.0                 # vertical moves start this far above a pose
    max_segment_deg = 4.0              # the largest joint step of a segment (mm for J3)
    speed_fraction = 0.5               # of each joint's speed in the cell file
    clearance_mm = 30.0                # optional: at least what safety needs (cellsync plan)

    [[fixture]]
    name = "f1"
    pose = [x, y, z, yaw]              # cell frame: mm, degrees

    [[robot]]
    name = "r1"
    stack = [x, y, z, yaw]             # its stack's top pick pose, cell frame
    stack_pitch_mm = 10.0              # each next pick is this much lower
    fixtures = ["f1"]                  # placed on in turn
    dwell_s = 0.3                      # at each pick and place
    start_s = 0.0                      # when it starts after the run does

Every problem is reported at once, each naming its key; poses are checked by the planner
(gateway/geometry/workspace/task.py) against the cell.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from gateway.config.tomlreader import Reader, read, table_list
from gateway.geometry.workspace.task import Fixture, RobotJob, TaskSettings, WorkspaceTask

_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


def load(path: str | Path) -> WorkspaceTask:
    return read(path, lambda r, doc: _task(r, doc, str(path)))


def loads(text: str, source: str = "<string>") -> WorkspaceTask:
    return read(source, lambda r, doc: _task(r, doc, source), text)


def is_task(doc: dict[str, Any]) -> bool:
    """A task file has a [task] table; a move file never does."""
    return "task" in doc


def _task(r: Reader, doc: dict[str, Any], source: str) -> WorkspaceTask | None:
    top = r.table(doc, "", {"task", "fixture", "robot"})
    d = TaskSettings()
    t = r.table(
        r.get(top, "task", "task", {}),
        "task",
        {"name", "cycles", "approach_mm", "max_segment_deg", "speed_fraction", "clearance_mm"},
    )
    name = r.string(t, "name", "task.name", "task")
    settings = TaskSettings(
        cycles=r.integer(t, "cycles", "task.cycles", d.cycles, lo=1, hi=10_000),
        approach_mm=r.number(t, "approach_mm", "task.approach_mm", d.approach_mm, 0.0, 200.0),
        max_segment_deg=r.number(
            t, "max_segment_deg", "task.max_segment_deg", d.max_segment_deg, 0.01, 30.0
        ),
        speed_fraction=r.number(
            t, "speed_fraction", "task.speed_fraction", d.speed_fraction, positive=True, hi=1.0
        ),
        clearance_mm=(
            r.number(t, "clearance_mm", "task.clearance_mm", positive=True)
            if "clearance_mm" in t
            else None
        ),
    )
    fixtures: list[Fixture] = []
    for i, f in enumerate(table_list(r, top, "fixture", required=False)):
        key = f"fixture[{i}]"
        f = r.table(f, key, {"name", "pose"})
        fname = r.string(f, "name", f"{key}.name")
        if fname and not set(fname) <= _NAME_CHARS:
            r.fail(f"{key}.name", f"{fname!r}: letters, digits, '_', '-' and '.' only")
        if fname in {x.name for x in fixtures}:
            r.fail(f"{key}.name", f"a second fixture named {fname!r}")
        fixtures.append(Fixture(fname, _pose(r, f, "pose", f"{key}.pose")))
    jobs: list[RobotJob] = []
    raw_jobs = table_list(r, top, "robot")
    if len(raw_jobs) != 2:
        r.fail("robot", f"a workspace task has a job for each of two robots, got {len(raw_jobs)}")
    for i, j in enumerate(raw_jobs[:2]):
        key = f"robot[{i}]"
        j = r.table(j, key, {"name", "stack", "stack_pitch_mm", "fixtures", "dwell_s", "start_s"})
        names = r.get(j, "fixtures", f"{key}.fixtures")
        if not isinstance(names, list) or not names or not all(isinstance(x, str) for x in names):
            r.fail(f"{key}.fixtures", "must be a non-empty list of fixture names")
            names = []
        for x in names:
            if x not in {f.name for f in fixtures}:
                r.fail(f"{key}.fixtures", f"no [[fixture]] is named {x!r}")
        jobs.append(
            RobotJob(
                robot=r.string(j, "name", f"{key}.name"),
                stack=_pose(r, j, "stack", f"{key}.stack"),
                fixtures=tuple(names),
                stack_pitch_mm=r.number(
                    j, "stack_pitch_mm", f"{key}.stack_pitch_mm", 0.0, 0.0, 50.0
                ),
                dwell_s=r.number(j, "dwell_s", f"{key}.dwell_s", 0.3, 0.0, 60.0),
                start_s=r.number(j, "start_s", f"{key}.start_s", 0.0, 0.0, 3600.0),
            )
        )
    if len(jobs) != 2:
        return None
    return WorkspaceTask(
        name=name,
        settings=settings,
        jobs=(jobs[0], jobs[1]),
        fixtures=tuple(fixtures),
        source=source,
    )


def _pose(r: Reader, t: dict[str, Any], k: str, path: str) -> tuple[float, float, float, float]:
    v = r.vector(t, k, path, 4)
    if all(math.isfinite(x) for x in v) and not -360.0 <= v[3] <= 360.0:
        r.fail(f"{path}[3]", f"yaw {v[3]:g} is outside -360..360 degrees")
    return (v[0], v[1], v[2], v[3])
