"""`run approach FILE`: where the file's task or plan starts, and the approach from where
each robot stands (GETSTATE) to there (gateway/geometry/workspace/approach.py), run as a workspace
run. Used by the command line's standalone run and by the daemon's `run_approach`."""

from __future__ import annotations

import asyncio

import numpy as np
from numpy.typing import NDArray

from gateway.config import CellConfig
from gateway.config.tomlreader import parse_toml
from gateway.geometry.carry import movefile, planner
from gateway.geometry.workspace import taskfile
from gateway.geometry.workspace.approach import ApproachPlan, plan_approach
from gateway.geometry.workspace.task import plan_paths
from gateway.run.cell import Cell


def start_joints(cfg: CellConfig, text: str, source: str) -> dict[str, NDArray[np.float64]]:
    """Each robot's joints at the start of the task (task file) or plan (move file): the
    file validated and planned completely (a ConfigError names every problem)."""
    if taskfile.is_task(parse_toml(text, source)):
        paths = plan_paths(cfg, taskfile.loads(text, source))
        return {p.robot: p.q[0] for p in paths}
    the_plan = planner.plan(cfg, movefile.loads(text, source))
    return {rp.robot: rp.joints[0] for rp in the_plan.robots}


async def approach_plan(
    cfg: CellConfig, cell: Cell, start: dict[str, NDArray[np.float64]], source: str
) -> ApproachPlan:
    """The approach from where each robot stands now to ``start`` (TaskError if none)."""
    here = {}
    for name, link in cell.links.items():
        st = await link.get_state()
        here[name] = np.array(st.joints, dtype=float)
    # its conflict map is numpy work: off the event loop, which keeps serving the links
    return await asyncio.to_thread(plan_approach, cfg, here, start, source)
