"""The arms as an independent record: both simulated arms sampled every millisecond, and
the gap between their capsules at every sample; the task the workspace tests run."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import numpy as np

from gateway import config
from gateway.config import CellConfig, load_cell
from gateway.geometry.kinematics import ScaraModel
from gateway.geometry.workspace.capsules import capsule_axes
from gateway.geometry.workspace.clearance import gaps_at
from gateway.geometry.workspace.plan import WorkspacePlan
from gateway.simcell.wiring import SimulatedCell

EXAMPLE = Path(config.__file__).parent / "examples" / "workspace.toml"
# One cycle, in 8 degree segments: half the segments of the example, the same sharing.
TASK_TEXT = (
    EXAMPLE.read_text()
    .replace("cycles = 2", "cycles = 1")
    .replace("max_segment_deg = 4.0", "max_segment_deg = 8.0")
)
_, CELL_TEXT = load_cell(None)


class ArmSampler:
    """Both simulated arms' joints every millisecond (the sampling period itself), from
    `async with` to its end: the independent record of what the arms did."""

    def __init__(self, sim: SimulatedCell) -> None:
        self.ctls = {c.name: c for c in sim.controllers.controllers}
        self.samples: list[tuple[float, dict[str, tuple[float, ...]]]] = []
        self._running = False
        self._task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while self._running:
            self.samples.append((loop.time(), {n: c.arm.joints() for n, c in self.ctls.items()}))
            await asyncio.sleep(0.001)

    async def __aenter__(self) -> ArmSampler:
        self._running = True
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._running = False
        assert self._task is not None
        await self._task


def at_start(cfg: CellConfig, plan: WorkspacePlan) -> CellConfig:
    """The cell with each simulated arm standing at its path's start."""
    homes = {p.robot: tuple(float(v) for v in p.q[0]) for p in plan.paths}
    robots = tuple(
        dataclasses.replace(r, sim=dataclasses.replace(r.sim, home=homes[r.name]))
        for r in cfg.robots
    )
    return dataclasses.replace(cfg, robots=robots)


def gaps(cfg: CellConfig, samples: list[tuple[float, dict[str, tuple[float, ...]]]]) -> np.ndarray:
    axes = []
    for name in ("r1", "r2"):
        r = cfg.robot(name)
        q = np.array([s[1][name] for s in samples])
        axes.append(capsule_axes(ScaraModel.from_config(r.kinematics), r.body, r.base, q))
    return gaps_at(axes[0], axes[1], cfg.robot("r1").body, cfg.robot("r2").body)
