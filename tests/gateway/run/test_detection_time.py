"""How fast the faults whose detection time is the safety property are found: a missed
deadline, a stuck done line, a silent link. Each is measured on the simulated cell on the
virtual clock (tests/conftest.py) against the bound the code states, with no margin: the
clock is the cell's, so a bound that holds here holds on every run, and one that the code
misses fails every time (the stuck line's bound was stated without the segment boundary
each audit waits for, and failed so once measured here).

The bounds:
- a missed deadline: the step polls the module continuously (poll_interval 0) and reads
  are cut at the deadline, so the fault follows the deadline within one module read;
- a stuck line (gateway/run/carry/lockstep.py): the lines are audited at rest before a release
  at the first segment boundary AUDIT_PERIOD after the last audit, alternately at each
  level; a line that does not show its robot's level within the line lag of an audit is
  stuck: found within two periods, each with the unit it ends in, and the lag;
- a silent link (drivers/link.py): checked every read_timeout / HEARTBEATS_PER_TIMEOUT;
  silent when nothing has arrived for read_timeout. With heartbeats answered until the
  silence began, it is found between read_timeout - interval and read_timeout + interval
  after it began.
"""

from __future__ import annotations

import asyncio

import pytest

from drivers.link import HEARTBEATS_PER_TIMEOUT
from gateway.run.carry.lockstep import LockstepFault
from protocol import messages as m
from sim_controller.virtual import LATENCY_S
from tests.gateway.run.lockstep_rig import DEADLINE, Rig

# Float rounding of instants around the virtual clock's 10,000 s: a nanosecond.
EPS_S = 1e-9
# One module read (request and answer) on the simulated cell: the memory network's round
# trip (sim_controller/virtual.py).
READ_S = 2 * LATENCY_S


def now() -> float:
    return asyncio.get_running_loop().time()


async def test_a_missed_deadline_is_found_within_one_read_of_it(rig: Rig) -> None:
    await rig.arm(durations={("r1", 1): 3.0, ("r2", 1): 3.0})
    deadline = 0.3
    t0 = now()
    with pytest.raises(LockstepFault, match="no done within 300 ms"):
        await rig.engine.step(1, deadline)
    elapsed = now() - t0
    go_at = rig.engine._by_segment[1].go_at
    assert go_at == t0  # released at once: nothing to wait for before segment 1
    assert deadline - EPS_S <= elapsed <= deadline + READ_S + EPS_S, elapsed


async def test_a_stuck_done_line_is_found_within_an_audit_period_and_the_lag(rig: Rig) -> None:
    lag, period, segment, n = rig.engine.line_lag, 0.3, 0.15, 12
    await rig.arm(
        durations={(r, k): segment for r in ("r1", "r2") for k in range(2, n + 1)}, segments=n
    )
    rig.engine.audit_period = period
    heard: dict[int, float] = {}
    rig.cell.links["r1"].add_listener(
        lambda msg: heard.setdefault(msg.segment, now()) if isinstance(msg, m.Done) else None
    )
    await rig.engine.step(1, DEADLINE)
    assert rig.sim.module is not None
    line = rig.cfg.robot("r1").io
    assert line is not None
    stuck = now()
    rig.sim.module.stick_input(line.done, True)  # stays at segment 1's level from now on

    async def the_rest() -> None:
        for k in range(2, n + 1):
            await rig.engine.step(k, DEADLINE)

    with pytest.raises(LockstepFault, match="done line stuck") as info:
        await the_rest()
    found = now()
    assert info.value.robot == "r1"
    reported = int(info.value.reason.split("reported segment ")[1].split()[0])
    assert lag <= found - heard[reported]  # the audit gives the line its lag
    # audits alternate their level: the stuck level fails the first or the second one,
    # each at the first boundary a period after the last audit
    unit = max(r.handshake_s for r in rig.engine.records)  # a segment and its handshake
    assert found - stuck <= 2 * (period + unit) + lag, (found - stuck, unit)
    assert (reported, info.value.segment) == (6, 7)


async def test_a_silent_link_is_found_within_its_read_timeout(rig: Rig) -> None:
    link = rig.cell.links["r2"]
    timeout = link.config.read_timeout
    interval = timeout / HEARTBEATS_PER_TIMEOUT
    await rig.arm(durations={("r1", 1): 4.0, ("r2", 1): 4.0})
    step = rig.engine.step(1, 10.0)
    rig.ctl("r2").set_silent(True)  # no reply, no DONE, no heartbeat answer from now on
    began = now()
    try:
        with pytest.raises(LockstepFault, match=r"r2: link ") as info:
            await step
    finally:
        rig.ctl("r2").set_silent(False)
    found = now() - began
    assert info.value.segment == 1
    assert timeout - interval <= found <= timeout + interval, found
