"""`stop` reaches every robot at once: a controller that is connected but does not answer
delays no other robot's STOP (gateway.run.stopreset.stop_all)."""

from __future__ import annotations

import asyncio

from gateway.run.cell import Cell
from gateway.run.stopreset import stop_all
from gateway.simcell.wiring import SimulatedCell
from protocol import messages as m
from tests.support import sim_config


async def test_a_silent_controller_delays_no_other_robots_stop() -> None:
    async with (
        SimulatedCell(sim_config(scan_s=0.0), ephemeral=True) as sim,
        Cell(sim.config()) as cell,
    ):
        r1, r2 = sim.controllers["r1"], sim.controllers["r2"]
        await cell.links["r2"].ok(m.JogWorld, dx=0.0, dy=60.0, dz=0.0, dyaw=0.0, speed=10.0)
        await r2.wait_until(r2.arm.moving, timeout=5)  # a 6 s move
        r1.set_silent(True)  # r1, the first in order, connected and answering nothing
        stopping = asyncio.create_task(stop_all(cell.links))
        await r2.wait_until(lambda: not r2.arm.moving(), timeout=5)
        # r2 braked while r1's STOP was still waiting for its answer: one after the other,
        # r2's STOP would have gone only once r1's had timed out
        assert not cell.links["r1"].unanswered and not stopping.done()
        assert await stopping == {"r2"}
        r1.set_silent(False)
