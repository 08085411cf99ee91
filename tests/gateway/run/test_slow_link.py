"""A slow link is a pause, not a fault (issue 12, item 3): a delaying TCP proxy between
the gateway and one simulated controller (the V+ programs, a CX's 16 ms scan), with the
delay switched on during the carry. With 50, 300 and 800 ms of delay at a read timeout of
1 s the carry finishes, its pauses counted; with a stall it stops, both robots held, and
the fault names the silent link."""

from __future__ import annotations

from collections.abc import AsyncIterator
from dataclasses import dataclass, replace
from pathlib import Path

import pytest

from gateway.config import CellConfig, load_cell
from gateway.config.packaged import DEMO_CARRY, example_text
from gateway.run.carry.lockstep import Lockstep
from gateway.run.carry.run import Carry, CarryOptions
from gateway.run.errors import CarryFault
from gateway.run.journal import Journal
from gateway.simcell.wiring import SimulatedCell
from sim_controller.netdelay import DelayProxy
from tests.support import sim_config

# The demo's bar, turned by 6 degrees about its middle and back: 12 short segments, so
# that a pause at every release stays a few seconds even at 800 ms.
MOVE = (
    example_text(DEMO_CARRY).split("[[move]]")[0]
    + """
[[move]]
type = "rotate"
angle = 6.0
about = { fraction = 0.5 }

[[move]]
type = "rotate"
angle = -6.0
about = { fraction = 0.5 }
"""
)
_, CELL_TEXT = load_cell(None)
SLOW = "r2"
DELAY_FROM = 3  # the delay starts before this segment is released


@dataclass
class SlowRig:
    sim: SimulatedCell
    proxy: DelayProxy
    cfg: CellConfig
    journal: Journal

    def carry(self, delay: float | None = None, stall: bool = False) -> Carry:
        carry = Carry(self.cfg, self.journal, cell_text=CELL_TEXT, options=CarryOptions())

        def before(unit: int, engine: Lockstep) -> None:
            if unit == DELAY_FROM:
                if delay is not None:
                    self.proxy.delay = delay
                if stall:
                    self.proxy.stall()

        carry.before_unit = before
        return carry


@pytest.fixture
async def slow(tmp_path: Path) -> AsyncIterator[SlowRig]:
    async with SimulatedCell(sim_config(io_timeout_s=0.5), ephemeral=True) as sim:
        live = sim.config()
        target = live.robot(SLOW)
        async with DelayProxy(target.host, target.port) as proxy:
            robots = tuple(
                replace(r, port=proxy.port) if r.name == SLOW else r for r in live.robots
            )
            cfg = replace(live, robots=robots)
            assert cfg.link.read_timeout_s == 1.0
            journal = Journal(tmp_path / "journal.sqlite3")
            try:
                yield SlowRig(sim, proxy, cfg, journal)
            finally:
                journal.close()


@pytest.mark.parametrize("delay_ms", [50, 300, 800])
async def test_a_slow_link_pauses_the_carry_and_it_finishes(slow: SlowRig, delay_ms: int) -> None:
    result = await slow.carry(delay=delay_ms / 1000.0).run(MOVE)
    assert result.outcome == "done"
    m = result.metrics
    # every release from DELAY_FROM on waited for the slow robot's report
    assert m["pauses"] >= m["segments"] - DELAY_FROM
    assert m["pause_ms_max"] >= 0.6 * delay_ms
    rows = slow.journal.segments(result.run_id)
    assert all(r["completed_at"] is not None for r in rows)
    paused = [r["segment"] for r in rows if (r["pause_ms"] or 0) > 10]
    assert paused and min(paused) >= DELAY_FROM
    assert m["strain_mm_max"] is not None


async def test_no_delay_no_pause(slow: SlowRig) -> None:
    result = await slow.carry().run(MOVE)
    assert (result.outcome, result.metrics["pauses"]) == ("done", 0)


async def test_a_stalled_link_stops_the_carry_naming_the_silent_link(slow: SlowRig) -> None:
    with pytest.raises(CarryFault) as caught:
        await slow.carry(stall=True).run(MOVE)
    text = str(caught.value)
    assert f"{SLOW}: link" in text, text
    assert "no valid line from the controller for 1 s" in text, text
    assert "miswired" not in text and "not this controller" not in text
    # both robots held at a boundary, at most one segment apart; nothing moves any more
    ctls = slow.sim.controllers.controllers
    for ctl in ctls:
        await ctl.wait_until(lambda c=ctl: not c.arm.moving(), timeout=5)
    done = {c.name: c.program.run.done_segment if c.program.run else 0 for c in ctls}
    assert abs(done["r1"] - done["r2"]) <= 1, done
    assert min(done.values()) >= DELAY_FROM - 1
    slow.proxy.stall(False)
