"""The lockstep rig: the simulated cell (real controllers over TCP, the simulated I/O
module over a chosen backend), a Cell of links to it, and a Lockstep engine on both."""

from __future__ import annotations

import os
from collections.abc import AsyncIterator
from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from drivers.download import PathPoint
from drivers.io.base import IoBackend
from gateway.config import CellConfig, IoConfig
from gateway.run.carry.lockstep import Lockstep, LockstepFault
from gateway.run.cell import Cell
from gateway.run.iomap import IoMap, make_io
from gateway.simcell.wiring import SimulatedCell
from protocol import messages as m
from protocol.messages import ArmConfig, StateFlag, Trigger
from sim_controller import SimController
from tests.support import download_and_arm, sim_config

# What runs in the rig's simulated controllers: the V+ programs (the default, as
# everywhere), or the Python model, which boots faster: the mutation runner selects it for
# the lockstep engine's mutants, whose verdicts do not depend on what answers (both
# implementations pass the same conformance suite, tests/sim/test_conformance.py).
RIG_CONTROLLER = os.environ.get("CELLSYNC_RIG_CONTROLLER", "vplus")

RUN = 77
SEGMENTS = 6
STEP_MM = 4.0
DEADLINE = 2.0

IO_BACKENDS = {
    "memory": IoConfig("memory", {"module": "lockstep"}),
    "modbus-tcp": IoConfig("modbus-tcp", {"host": "127.0.0.1", "port": 1}),
    "modbus-rtu": IoConfig("modbus-rtu", {"device": "/dev/null"}),
    "serial-gpio": IoConfig("serial-gpio", {"device": "/dev/null"}),
}
# Behind ptys: their tests run on real time (tests/conftest.py), with deadlines a loaded
# machine keeps; every other backend runs on the virtual clock with the figures below.
SERIAL_BACKENDS = ("modbus-rtu", "serial-gpio")
SERIAL_IO_TIMEOUT = 5.0
SERIAL_LINE_LAG = 2.0
SERIAL_DEADLINE = 20.0


@dataclass
class Rig:
    sim: SimulatedCell
    cell: Cell
    io: IoBackend
    engine: Lockstep
    cfg: CellConfig
    starts: dict[str, tuple[float, float, float, float]] = field(default_factory=dict)

    def ctl(self, name: str) -> SimController:
        return self.sim.controllers[name]

    async def arm(
        self,
        durations: dict[tuple[str, int], float] | None = None,
        trigger: Trigger = Trigger.IO,
        block: int = 1,
        segments: int = SEGMENTS,
    ) -> None:
        """Download a path of SEGMENTS small steps to each robot, ARM on IO, START."""
        await self.engine.prepare(1)
        for name, link in self.cell.links.items():
            st = await link.get_state()
            x, y, z, yaw = self.starts[name] = st.pose
            path = [PathPoint(x, y, z, yaw)] + [
                PathPoint(
                    x + STEP_MM * k,
                    y,
                    z,
                    yaw,
                    speed=200.0,
                    duration=(durations or {}).get((name, k), 0.0),
                )
                for k in range(1, segments + 1)
            ]
            cfg = ArmConfig.LEFTY if st.state_flags & StateFlag.LEFTY else ArmConfig.RIGHTY
            await download_and_arm(link, self.engine.run_id, path, trigger, cfg, block=block)
        await self.engine.confirm_ready()
        for link in self.cell.links.values():
            await link.ok(m.Start, run=self.engine.run_id)

    async def fetch_starts(self) -> None:
        """Each robot's pose now: where arm() will start its path (for planned())."""
        for name, link in self.cell.links.items():
            self.starts[name] = (await link.get_state()).pose

    def planned(self) -> dict[str, np.ndarray]:
        """Each robot's planned pose after each segment of the path arm() downloads."""
        out = {}
        for name, (x, y, z, yaw) in self.starts.items():
            out[name] = np.array([[x + STEP_MM * k, y, z, yaw] for k in range(SEGMENTS + 1)])
        return out

    def new_engine(self, **kw: object) -> Lockstep:
        """A fresh engine on the same cell (the rig's settings, with ``kw`` on top)."""
        self.engine.close()
        args: dict[str, object] = {
            "io_timeout_s": 0.2,
            "line_lag_s": 0.1,
            "links": self.cell.links,
            **kw,
        }
        self.engine = Lockstep(self.io, IoMap.from_config(self.cfg), run_id=RUN, **args)  # type: ignore[arg-type]
        return self.engine

    async def held(self) -> list[int]:
        """Wait until both arms stand still; the last segment each completed."""
        for name in self.cell.links:
            ctl = self.ctl(name)
            await ctl.wait_until(lambda c=ctl: not c.arm.moving(), timeout=5)
        done = []
        for link in self.cell.links.values():
            done.append((await link.get_state()).segment)
        return done


@pytest.fixture
async def rig(request: pytest.FixtureRequest) -> AsyncIterator[Rig]:
    backend, scan = getattr(request, "param", ("modbus-tcp", 0.0))
    serial = backend in SERIAL_BACKENDS
    io_timeout, line_lag = (SERIAL_IO_TIMEOUT, SERIAL_LINE_LAG) if serial else (0.2, 0.1)
    cfg = sim_config(
        scan_s=scan, jitter_s=scan / 8, io=replace(IO_BACKENDS[backend], timeout_s=io_timeout)
    )
    if backend == "serial-gpio":  # one pin is one line: go on 0-3, done on 4-5
        robots = tuple(replace(r, io=replace(r.io, done=r.io.done + 4)) for r in cfg.robots if r.io)
        cfg = replace(cfg, robots=robots)
    async with SimulatedCell(cfg, ephemeral=True, controller=RIG_CONTROLLER) as sim:
        live = sim.config()
        assert live.io is not None
        async with Cell(live) as cell:
            io = make_io(live)
            await io.open()
            engine = Lockstep(
                io,
                IoMap.from_config(live),
                run_id=RUN,
                links=cell.links,
                io_timeout_s=io_timeout,
                line_lag_s=line_lag,
            )
            try:
                yield Rig(sim, cell, io, engine, live)
            finally:
                engine.close()
                await io.close()


def assert_held_after(rig: Rig, fault: LockstepFault, done: list[int]) -> None:
    """The invariants after any fault: released no more, robots within one segment."""
    assert rig.engine.fault is fault
    assert max(done) - min(done) <= 1, done
    assert max(done) <= fault.segment, (done, fault.segment)


async def expect_no_more_release(rig: Rig, k: int) -> None:
    module = rig.sim.module
    writes = module.writes if module is not None else 0
    with pytest.raises(LockstepFault):
        await rig.engine.step(k, DEADLINE)
    assert (module.writes if module is not None else 0) == writes
