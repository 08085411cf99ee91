"""The linked jog: move the carried object, and both robots with it, through the planner.

A linked jog is a carry of one move, planned from where the robots stand now: the grasps
are their live poses (and joint 4), the object (its name, grasp length and plan settings)
is the one they carry, from the run that brought it here or a move file. It then runs
as any carry does (checked, journalled, lockstep), so it stops both robots together at a
segment boundary on any fault and can be resumed like a run.

The move is in the cell frame: a translation by (dx, dy, dz) mm, a turn by ``angle``
degrees (counter-clockwise seen from above) about the object's middle, or both at once
(the middle travels straight while the object turns). Pure: text in, text out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any

import tomli_w

from gateway.geometry.carry import movefile
from gateway.geometry.carry.planner import CarryRequest, MoveKind, PivotKind

# A step jog is short: cut it finer than a carry so that a stop lands close by.
LINKED_SEGMENT_MM = 2.0
# Hold-to-run plans this many seconds of motion ahead, and less where that would leave
# the workspace: the run is stopped at a boundary when the key is let go.
HOLD_AHEAD_S = (5.0, 2.5, 1.25, 0.6, 0.3)
# A linked jog turns the object about its middle.
MIDDLE = {PivotKind.FRACTION.value: 0.5}


def object_of(move_text: str, source: str) -> CarryRequest:
    """The carried object as its move file describes it (ConfigError if that is bad)."""
    return movefile.loads(move_text, source)


def linked_move(
    obj: CarryRequest,
    poses: Mapping[str, Sequence[float]],
    q4: Mapping[str, float],
    by: Sequence[float],
    angle: float,
    speed_mmps: float,
    angular_degps: float | None = None,
) -> str:
    """The move file of one linked jog, ready for Carry.run (and the journal).
    ``angular_degps``: the tools' yaw rate cap (default: the object's own)."""
    if not any(by) and angle == 0.0:
        raise ValueError("a linked jog needs a translation or a turn")
    if not (math.isfinite(speed_mmps) and speed_mmps > 0):
        raise ValueError(f"speed must be positive, got {speed_mmps}")
    missing = [g.robot for g in obj.grasps if g.robot not in poses]
    if missing:
        raise ValueError(f"no live pose of {', '.join(missing)}")
    settings = asdict(obj.settings)
    settings["speed_mmps"] = speed_mmps
    if angular_degps is not None:
        settings["angular_degps"] = angular_degps
    settings["max_segment_mm"] = min(settings["max_segment_mm"], LINKED_SEGMENT_MM)
    move: dict[str, Any]
    d = [float(v) for v in by]
    if angle == 0.0:
        move = {"type": MoveKind.TRANSLATE.value, "by": d}
    elif not any(d):
        move = {"type": MoveKind.ROTATE.value, "angle": float(angle), "about": MIDDLE}
    else:
        move = {"type": MoveKind.COMPOSE.value, "by": d, "angle": float(angle), "about": MIDDLE}
    doc = {
        "object": {"name": obj.name, "grasp_length": obj.grasp_length},
        "grasp": [_grasp(g.robot, poses[g.robot], q4[g.robot]) for g in obj.grasps],
        "plan": settings,
        "move": [move],
    }
    return "# a linked jog (cellsync jog --linked)\n" + tomli_w.dumps(doc)


def _grasp(robot: str, pose: Sequence[float], q4: float) -> dict[str, Any]:
    return {"robot": robot, "pose": [round(float(v), 4) for v in pose], "q4": round(float(q4), 4)}
