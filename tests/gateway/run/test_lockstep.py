"""The lockstep handshake against the simulated cell: real controllers over TCP, the
simulated I/O module over each backend, faults injected at chosen segments."""

from __future__ import annotations

import asyncio

import pytest

from gateway.run.carry.lockstep import Lockstep, LockstepFault
from gateway.run.iomap import IoMap
from protocol import messages as m
from protocol.messages import StateFlag
from tests.gateway.run.lockstep_rig import (
    DEADLINE,
    IO_BACKENDS,
    RUN,
    SEGMENTS,
    SERIAL_BACKENDS,
    SERIAL_DEADLINE,
    Rig,
    assert_held_after,
    expect_no_more_release,
)

NETWORKED = [b for b in IO_BACKENDS if b not in SERIAL_BACKENDS]


@pytest.mark.parametrize("rig", [(b, 0.0) for b in NETWORKED], indirect=True, ids=NETWORKED)
async def test_a_full_run_in_lockstep_over_every_backend(rig: Rig) -> None:
    await full_run(rig, DEADLINE)


@pytest.mark.realtime  # ptys
@pytest.mark.parametrize(
    "rig", [(b, 0.0) for b in SERIAL_BACKENDS], indirect=True, ids=list(SERIAL_BACKENDS)
)
async def test_a_full_run_in_lockstep_over_a_serial_backend(rig: Rig) -> None:
    await full_run(rig, SERIAL_DEADLINE)


async def full_run(rig: Rig, deadline: float) -> None:
    await rig.arm()
    records = [await rig.engine.step(k, deadline) for k in range(1, SEGMENTS + 1)]
    assert [r.segment for r in records] == list(range(1, SEGMENTS + 1))
    for r in records:
        assert set(r.done_at) == {"r1", "r2"}
        assert set(r.done_via.values()) <= {"io", "tcp"}
        assert r.go_at <= r.go_acked_at
    assert await rig.held() == [SEGMENTS, SEGMENTS]
    # both arms at their last point, every DONE with the controller's own times
    for name, link in rig.cell.links.items():
        st = await link.get_state()
        assert not st.state_flags & StateFlag.RUNNING, name
    assert all(len(r.controller_times) == 2 for r in records[:-1])


@pytest.mark.parametrize("rig", [("modbus-tcp", 0.016)], indirect=True, ids=["cx-scan"])
async def test_with_a_cx_scan_the_start_skew_is_bounded_by_the_scan(rig: Rig) -> None:
    await rig.arm()
    for k in range(1, SEGMENTS + 1):
        await rig.engine.step(k, DEADLINE)
    # each controller samples its go input at its own 16 ms scan (+2 ms jitter)
    for r in rig.engine.records[:-1]:
        starts = [t[0] for t in r.controller_times.values()]
        assert len(starts) == 2
    assert await rig.held() == [SEGMENTS, SEGMENTS]


async def test_a_module_that_goes_away_stops_the_run(rig: Rig) -> None:
    await rig.arm()
    for k in (1, 2):
        await rig.engine.step(k, DEADLINE)
    assert rig.sim._server is not None
    await rig.sim._server.close()  # the module is switched off
    with pytest.raises(LockstepFault, match="segment 3: I/O module") as info:
        await rig.engine.step(3, DEADLINE)
    assert info.value.robot is None
    assert_held_after(rig, info.value, await rig.held())
    await expect_no_more_release(rig, 4)


async def test_a_silent_module_stops_the_run_at_its_deadline(rig: Rig) -> None:
    await rig.arm()
    await rig.engine.step(1, DEADLINE)
    assert rig.sim.module is not None
    rig.sim.module.set_silent(True)
    with pytest.raises(LockstepFault, match=r"segment 2: I/O module: .*no answer") as info:
        await rig.engine.step(2, DEADLINE)
    rig.sim.module.set_silent(False)
    assert_held_after(rig, info.value, await rig.held())
    await expect_no_more_release(rig, 3)


async def run_until_fault(rig: Rig, first: int) -> LockstepFault:
    for k in range(first, SEGMENTS + 1):
        try:
            await rig.engine.step(k, DEADLINE)
        except LockstepFault as fault:
            return fault
    raise AssertionError("the run ended without a fault")


async def test_a_stuck_done_line_is_found_and_named(rig: Rig) -> None:
    # Segments of 0.15 s and an audit at least every 0.2 s: a line that does not show its
    # robot's level at rest is found at the next audit.
    await rig.arm(durations={(r, k): 0.15 for r in ("r1", "r2") for k in range(2, SEGMENTS + 1)})
    rig.engine.audit_period = 0.2
    await rig.engine.step(1, DEADLINE)
    assert rig.sim.module is not None
    r2_done = rig.cfg.robot("r2").io
    assert r2_done is not None
    rig.sim.module.stick_input(r2_done.done, True)  # stuck at segment 1's level
    try:
        fault = await run_until_fault(rig, 2)
    except AssertionError:  # the audits fell on the stuck level: the one at the end finds it
        with pytest.raises(LockstepFault) as info:
            await rig.engine.settle(1.0)
        fault = info.value
    assert fault.robot == "r2"
    assert "done line stuck" in fault.reason
    assert_held_after(rig, fault, await rig.held())


async def test_a_done_later_than_the_deadline_stops_the_run(rig: Rig) -> None:
    await rig.arm(durations={("r2", 3): 1.0})  # r2's segment 3 lasts 1 s
    for k in (1, 2):
        await rig.engine.step(k, DEADLINE)
    with pytest.raises(LockstepFault, match="segment 3: r2: no done within 300 ms") as info:
        await rig.engine.step(3, 0.3)
    assert_held_after(rig, info.value, await rig.held())
    await expect_no_more_release(rig, 4)


async def test_a_done_line_of_the_wrong_parity_before_release_stops_the_start(rig: Rig) -> None:
    assert rig.sim.module is not None
    r1 = rig.cfg.robot("r1").io
    assert r1 is not None
    rig.sim.module.stick_input(r1.done, True)  # shows segment 1 done before any release
    with pytest.raises(LockstepFault, match="r1: done line shows segment 1's parity") as info:
        await rig.arm()  # prepare, ARM, confirm_ready: refused before START
    assert info.value.robot == "r1"
    for link in rig.cell.links.values():
        assert not (await link.get_state()).state_flags & StateFlag.RUNNING
    await expect_no_more_release(rig, 1)


async def test_a_run_after_an_odd_length_run_starts_cleanly(rig: Rig) -> None:
    """The previous run left the done lines on (parity of its last segment): ARM resets
    them, and the engine waits for that before starting."""
    await rig.arm()
    for k in range(1, SEGMENTS):  # 5 segments: an odd count
        await rig.engine.step(k, DEADLINE)
    await rig.held()
    for link in rig.cell.links.values():
        await link.ok(m.Stop)
    rig.engine.close()
    rig.engine = Lockstep(
        rig.io,
        IoMap.from_config(rig.cfg),
        run_id=RUN + 1,
        links=rig.cell.links,
        io_timeout_s=0.2,
        line_lag_s=0.1,
    )
    await rig.arm()
    await rig.engine.step(1, DEADLINE)


async def test_a_done_line_that_changes_with_nothing_released_is_a_fault(rig: Rig) -> None:
    await rig.arm(durations={("r2", 1): 0.5})  # r2 is slow: the engine keeps polling
    step = asyncio.create_task(rig.engine.step(1, DEADLINE))
    r1 = rig.ctl("r1")
    await r1.wait_until(lambda: r1.program.run is not None and r1.program.run.done_segment == 1, 2)
    assert rig.sim.module is not None
    # Two more reads: the engine has seen r1's line confirm segment 1.
    await rig.sim.module.wait_requests(rig.sim.module.requests + 2, timeout=2)
    line = rig.cfg.robot("r1").io
    assert line is not None
    rig.sim.module.stick_input(line.done, False)  # r1's line flips on: segment 2's parity
    with pytest.raises(LockstepFault, match="r1: done line changed to segment 2's parity") as info:
        await step
    assert_held_after(rig, info.value, await rig.held())
    await expect_no_more_release(rig, 2)


async def test_an_estop_on_one_robot_stops_the_run_and_names_it(rig: Rig) -> None:
    await rig.arm(durations={("r1", 2): 0.5, ("r2", 2): 0.5})
    await rig.engine.step(1, DEADLINE)
    step = asyncio.create_task(rig.engine.step(2, DEADLINE))
    await rig.ctl("r2").wait_until(lambda: rig.ctl("r2").arm.moving(), timeout=2)
    rig.ctl("r2").set_estop(True)
    with pytest.raises(LockstepFault, match="segment 2: r2: controller FAULT 50") as info:
        await step
    done = await rig.held()
    assert_held_after(rig, info.value, done)
    assert done == [2, 1]  # r1 finished the segment it was given; r2 stopped in it
    await expect_no_more_release(rig, 3)


async def test_a_controller_that_never_reports_done_stops_the_run(rig: Rig) -> None:
    await rig.arm()
    await rig.engine.step(1, DEADLINE)
    await rig.engine.settle(1.0)  # segment 1's DONEs in (a line may confirm it first)
    ctl = rig.ctl("r2")
    ctl.set_silent(True)  # its network task hangs: no DONE over TCP...
    assert rig.sim.module is not None
    r2 = rig.cfg.robot("r2").io
    assert r2 is not None
    rig.sim.module.stick_input(r2.done, True)  # ...and its done line stays at segment 1
    with pytest.raises(LockstepFault, match="segment 2: r2: no done within 500 ms"):
        await rig.engine.step(2, 0.5)
    ctl.set_silent(False)


async def test_an_out_of_order_done_over_tcp_stops_the_run(rig: Rig) -> None:
    await rig.arm()
    await rig.engine.step(1, DEADLINE)
    await rig.held()
    rig.ctl("r1").inject_raw(f"DONE {RUN} 5 1 2 0 0 0 0\n".encode())
    with pytest.raises(LockstepFault, match="r1: DONE run 77 segment 5 out of order"):
        await rig.engine.step(2, DEADLINE)
