"""The move file (TOML): an object, its grasps, how to plan, and the moves.

    [object]
    name = "beam"
    grasp_length = 250.0               # mm between grasp 1 and grasp 2

    [[grasp]]
    robot = "r1"
    pose = [x, y, z, yaw]              # taught tool pose, in r1's own frame
    q4 = 0.0                           # optional: r1's joint 4 there

    [plan]                             # all optional (see PlanSettings)
    max_segment_mm = 5.0
    max_segment_deg = 1.0
    linkage_tolerance_mm = 0.05
    speed_mmps = 100.0
    angular_degps = 45.0

    [[move]]
    type = "translate"                 # translate | rotate | compose
    by = [dx, dy, dz]                  # mm, cell frame
    [[move]]
    type = "rotate"
    angle = 30.0                       # degrees, counter-clockwise seen from above
    about = { fraction = 0.5 }         # or { grasp = "r1" }, { object = [u, v] }, { cell = [x, y] }

Every problem is reported at once, each naming its key.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

from gateway.config.tomlreader import Reader, read, table_list
from gateway.geometry.carry.planner import (
    About,
    CarryRequest,
    Grasp,
    Move,
    MoveKind,
    PivotKind,
    PlanSettings,
)


def load(path: str | Path) -> CarryRequest:
    return read(path, _request)


def loads(text: str, source: str = "<string>") -> CarryRequest:
    return read(source, _request, text)


def _request(r: Reader, doc: dict[str, Any]) -> CarryRequest:
    top = r.table(doc, "", {"object", "grasp", "plan", "move"})
    obj = r.table(r.get(top, "object", "object", {}), "object", {"name", "grasp_length"})
    name = r.string(obj, "name", "object.name", "object")
    length = r.number(obj, "grasp_length", "object.grasp_length")
    grasps = []
    for i, g in enumerate(table_list(r, top, "grasp")):
        key = f"grasp[{i}]"
        g = r.table(g, key, {"robot", "pose", "q4"})
        q4 = r.number(g, "q4", f"{key}.q4", None) if "q4" in g else None
        pose = r.vector(g, "pose", f"{key}.pose", 4)
        grasps.append(
            Grasp(r.string(g, "robot", f"{key}.robot"), (pose[0], pose[1], pose[2], pose[3]), q4)
        )
    d = PlanSettings()
    pl = r.table(r.get(top, "plan", "plan", {}), "plan", set(vars(d)))
    values: dict[str, Any] = {}
    for k, v in vars(d).items():
        if isinstance(v, int):
            values[k] = r.integer(pl, k, f"plan.{k}", v, lo=1, hi=1000)
        else:
            values[k] = r.number(pl, k, f"plan.{k}", v, positive=True)
    settings = PlanSettings(**values)
    moves = [_move(r, m, f"move[{i}]") for i, m in enumerate(table_list(r, top, "move"))]
    if "move" in top and not moves:
        r.fail("move", "the move list is empty")
    return CarryRequest(
        name=name, grasp_length=length, grasps=tuple(grasps), moves=tuple(moves), settings=settings
    )


def _move(r: Reader, t: Any, key: str) -> Move:
    t = r.table(t, key, {"type", "by", "angle", "about"})
    kind = r.choice(t, "type", f"{key}.type", tuple(MoveKind))
    by = r.vector(t, "by", f"{key}.by", 3, (0.0, 0.0, 0.0))
    angle = r.number(t, "angle", f"{key}.angle", 0.0)
    about = None
    if "about" in t:
        a = r.table(t["about"], f"{key}.about", set(PivotKind))
        given = [PivotKind(k) for k in PivotKind if k in a]
        if len(given) != 1:
            named = [str(g) for g in given] or "none"
            r.fail(f"{key}.about", f"needs exactly one of {', '.join(PivotKind)}; got {named}")
        elif given[0] is PivotKind.FRACTION:
            fraction = r.number(a, "fraction", f"{key}.about.fraction")
            about = About(PivotKind.FRACTION, fraction=fraction)
        elif given[0] is PivotKind.GRASP:
            about = About(PivotKind.GRASP, robot=r.string(a, "grasp", f"{key}.about.grasp"))
        else:
            v = r.vector(a, given[0], f"{key}.about.{given[0]}", 2)
            about = About(given[0], point=(v[0], v[1]))
    elif kind in (MoveKind.ROTATE, MoveKind.COMPOSE):
        r.fail(f"{key}.about", f"a {kind} needs a rotation point")
    if kind == MoveKind.TRANSLATE and "angle" in t:
        r.fail(f"{key}.angle", "a translation has no angle (use compose)")
    if kind == MoveKind.ROTATE and "by" in t:
        r.fail(f"{key}.by", "a rotation has no translation (use compose)")
    if math.isfinite(angle) and all(math.isfinite(v) for v in by) and not any(by) and angle == 0:
        r.fail(key, "the move does nothing (no translation, no rotation)")
    c = (by[0], by[1], by[2])
    known = kind in tuple(MoveKind)  # else the reader has recorded the problem
    return Move(
        kind=MoveKind(kind) if known else MoveKind.TRANSLATE, by=c, angle=angle, about=about
    )


def with_hints(req: CarryRequest, hints: dict[str, float]) -> CarryRequest:
    """The request with each grasp's joint 4 as a journalled run recorded it (its hints),
    so that planning it again gives that run's plan (`run resume`, `plot run`)."""
    grasps = tuple(replace(g, q4=hints.get(g.robot, g.q4)) for g in req.grasps)
    return replace(req, grasps=grasps)
