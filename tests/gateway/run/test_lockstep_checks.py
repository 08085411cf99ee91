"""Each check of the lockstep engine on its own, on the simulated cell.

Every test breaks exactly one condition while every other defence would pass, and asserts
the specific outcome: which fault (its exact reason), which robot, which segment, and that
no go write left after it. The end-state invariants (robots at most one segment apart) are
test_lockstep.py's; here each test is what fails when that one check is gone.
"""

from __future__ import annotations

import asyncio
import math
import re
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from drivers.link import ControllerLink, LinkState
from gateway.config import GoKind
from gateway.run.carry.lockstep import (
    GO_PULSE_S,
    LINE_LAG_S,
    Lockstep,
    LockstepFault,
    SegmentRecord,
    parity,
)
from gateway.run.carry.run import CarryOptions
from gateway.run.iomap import IoMap
from gateway.run.vocabulary import DoneVia
from protocol import messages as m
from protocol.errors import CellsyncError
from protocol.messages import Trigger
from sim_controller.virtual import LATENCY_S
from tests.gateway.run.lockstep_rig import DEADLINE, RUN, SEGMENTS, STEP_MM, Rig
from tests.support import sim_config


def writes(rig: Rig) -> int:
    assert rig.sim.module is not None
    return rig.sim.module.writes


def go_levels(rig: Rig) -> list[bool]:
    assert rig.sim.module is not None
    first, n = rig.engine.map.go_first, rig.engine.map.go_count
    return rig.sim.module.outputs[first : first + n]


async def refused(rig: Rig, k: int, deadline: float = DEADLINE) -> LockstepFault:
    """step(k) fails; nothing was written to the go lines meanwhile."""
    before = writes(rig)
    with pytest.raises(LockstepFault) as info:
        await rig.engine.step(k, deadline)
    assert writes(rig) == before, "a go write left after the fault"
    assert rig.engine.fault is info.value
    return info.value


class Heard:
    """The next message from a link that ``pred`` accepts, listened for from the moment
    this is made (the engine, listening since it was made, has handled the message by the
    time ``wait`` returns)."""

    def __init__(self, link: ControllerLink, pred: Callable[[m.Message], bool]) -> None:
        self.got: asyncio.Future[m.Message] = asyncio.get_running_loop().create_future()
        self.pred = pred
        self._undo = link.add_listener(self._on)

    def _on(self, msg: m.Message) -> None:
        if not self.got.done() and self.pred(msg):
            self.got.set_result(msg)

    async def wait(self, timeout: float = 5.0) -> m.Message:
        try:
            return await asyncio.wait_for(self.got, timeout)
        finally:
            self._undo()


async def inject(rig: Rig, robot: str, line: str) -> m.Message:
    verb = line.split()[0]
    heard = Heard(rig.cell.links[robot], lambda x: verb == x.VERB)
    rig.ctl(robot).inject_raw(line.encode() + b"\n")
    return await heard.wait()


async def state(link: ControllerLink, pred: object, timeout: float = 5.0) -> None:
    changed = asyncio.Event()
    undo = link.add_state_listener(lambda s: changed.set())
    try:
        async with asyncio.timeout(timeout):
            while not pred(link.state):  # type: ignore[operator]
                changed.clear()
                await changed.wait()
    finally:
        undo()


def done_line(
    segment: int, run: int = RUN, pose: tuple[float, float, float, float] = (0.0, 300.0, 0.0, 0.0)
) -> str:
    x, y, z, yaw = pose
    return f"DONE {run} {segment} 1.0 2.0 {x:.3f} {y:.3f} {z:.3f} {yaw:.3f}"


# ---------------------------------------------------------------- release order


async def test_a_step_out_of_order_is_refused_before_any_write(rig: Rig) -> None:
    await rig.arm()
    fault = await refused(rig, 2)
    assert (fault.segment, fault.robot) == (2, None)
    assert fault.reason == "segment 2 out of order: 0 was the last released"
    assert rig.engine.released == 0


async def test_a_segment_released_twice_is_refused(rig: Rig) -> None:
    await rig.arm()
    await rig.engine.step(1, DEADLINE)
    fault = await refused(rig, 1)
    assert fault.reason == "segment 1 out of order: 1 was the last released"


async def test_a_step_after_one_that_was_abandoned_is_refused_naming_the_robot(rig: Rig) -> None:
    """The caller gave up on segment 1 (cancelled) while r2 was still in it: segment 2
    is not released to anyone, and the robot not done is named."""
    await rig.arm(durations={("r2", 1): 1.0})
    r1_done = Heard(rig.cell.links["r1"], lambda x: isinstance(x, m.Done))
    with pytest.raises(TimeoutError):
        await asyncio.wait_for(rig.engine.step(1, DEADLINE), 0.4)
    await r1_done.wait()  # r1 finished and reported; r2 is still moving
    fault = await refused(rig, 2)
    assert (fault.segment, fault.robot) == (2, "r2")
    assert fault.reason == "not done with segment 1"


async def test_after_a_fault_the_first_fault_is_kept_and_raised_again(rig: Rig) -> None:
    await rig.arm()
    first = await refused(rig, 3)
    await inject(rig, "r2", "FAULT 50 1.0 estop")  # a later problem does not replace it
    again = await refused(rig, 1)
    assert again is first and rig.engine.fault is first
    assert str(first) == (
        "segment 3: segment 3 out of order: 0 was the last released; "
        "no robot will be released again"
    )


# ---------------------------------------------------------------- reports before release


@pytest.mark.parametrize(
    ("robot", "line", "reason"),
    [
        ("r2", "FAULT 50 3.5 estop circuit open", "controller FAULT 50: estop circuit open"),
        (
            "r1",
            "CLOSING 60 controller shutting down",
            "controller closing the session: 60 controller shutting down",
        ),
    ],
    ids=["fault", "closing"],
)
async def test_a_report_already_in_stops_the_next_release(
    rig: Rig, robot: str, line: str, reason: str
) -> None:
    await rig.arm()
    await rig.engine.step(1, DEADLINE)
    await rig.engine.settle(1.0)
    await inject(rig, robot, line)
    fault = await refused(rig, 2)
    assert (fault.segment, fault.robot) == (2, robot)
    assert fault.reason == reason


async def test_a_lost_link_stops_the_next_release(rig: Rig) -> None:
    await rig.arm()
    await rig.engine.step(1, DEADLINE)
    await rig.engine.settle(1.0)
    link = rig.cell.links["r2"]
    rig.ctl("r2").drop_connection()
    await state(link, lambda s: s is not LinkState.READY)
    fault = await refused(rig, 2)
    assert (fault.segment, fault.robot) == (2, "r2")
    assert fault.reason.startswith("link ")
    state_name, why = fault.reason.removeprefix("link ").split(": ", 1)
    assert state_name in {s.value for s in LinkState} - {"ready"}
    assert why == link.last_error  # the link's own account of the loss


async def test_the_first_link_problem_is_the_one_reported(rig: Rig) -> None:
    """A FAULT report, then the link drops: the fault names the report, the cause."""
    await rig.arm()
    await rig.engine.step(1, DEADLINE)
    await rig.engine.settle(1.0)
    await inject(rig, "r2", "FAULT 51 2.0 power off")
    rig.ctl("r2").drop_connection()
    await state(rig.cell.links["r2"], lambda s: s is not LinkState.READY)
    fault = await refused(rig, 2)
    assert fault.reason == "controller FAULT 51: power off"


async def test_a_silent_controller_with_its_line_ahead_is_a_silent_link(rig: Rig) -> None:
    """r2's network task hangs after ARM: its done line confirms segment 1 (the step
    completes on it) and no TCP DONE follows. The release of segment 2 waits (a slow link
    is a pause) until the link's own read timeout ends the session: the fault names the
    silence, never the wiring."""
    await rig.arm()
    rig.ctl("r2").set_silent(True)
    try:
        rec = await rig.engine.step(1, DEADLINE)
        assert rec.done_via["r2"] is DoneVia.LINE
        fault = await refused(rig, 2)
    finally:
        rig.ctl("r2").set_silent(False)
    assert (fault.segment, fault.robot) == (2, "r2")
    assert fault.reason.startswith("link backoff: no valid line from the controller for 1 s"), (
        fault.reason
    )


async def test_a_line_ahead_of_a_controller_that_answers_is_miswired(rig: Rig) -> None:
    """r2's controller answers everything but never sends its DONEs (as if the line came
    from another controller): the line confirms segment 1, the engine asks r2 with a PING
    once the line has shown it for the line lag, and the PONG comes back first."""
    await rig.arm()
    ctl = rig.ctl("r2")
    ctl.tap_outgoing(lambda data: b"" if data.startswith(b"DONE ") else data)
    try:
        rec = await rig.engine.step(1, DEADLINE)
        assert rec.done_via["r2"] is DoneVia.LINE
        fault = await refused(rig, 2)
    finally:
        ctl.tap_outgoing(None)
    assert (fault.segment, fault.robot) == (2, "r2")
    assert fault.reason.startswith(
        "done line ahead of the controller: the line showed segment 1 done "
    )
    assert fault.reason.endswith(
        "ms before a PING that the controller answered without reporting it (it last "
        "reported segment 0): the done input is not this controller's output"
    )
    shown_ms = int(fault.reason.split("segment 1 done ")[1].split(" ms")[0])
    assert shown_ms >= 1000 * rig.engine.line_lag - 1


async def fault_while_the_release_waits(rig: Rig, line: str) -> LockstepFault:
    """r2's network task hangs after ARM: its line confirms segment 1, and the release of
    segment 2 waits for its report of 1; ``line`` arrives from r2 meanwhile. The fault
    it causes, with nothing written to the go lines."""
    rig.ctl("r2").set_silent(True)
    try:
        await rig.engine.step(1, DEADLINE)
        before = writes(rig)
        step = asyncio.ensure_future(rig.engine.step(2, DEADLINE))
        await asyncio.sleep(0)  # one turn of the loop: the step runs up to its wait
        await inject(rig, "r2", line)
        with pytest.raises(LockstepFault) as info:
            await step
    finally:
        rig.ctl("r2").set_silent(False)
    assert writes(rig) == before
    return info.value


async def test_a_report_that_arrives_while_the_release_waits_is_checked_first(rig: Rig) -> None:
    """The DONE that ends the wait is off the plan: the fault comes before the go write,
    and names segment 1."""
    await rig.fetch_starts()
    rig.new_engine(line_lag_s=2.0, planned=rig.planned(), pose_tolerance_mm=0.5)
    await rig.arm()
    x, y, z, yaw = rig.starts["r2"]
    fault = await fault_while_the_release_waits(
        rig, done_line(1, pose=(x + STEP_MM + 3.0, y, z, yaw))
    )
    assert (fault.segment, fault.robot) == (1, "r2")
    assert str(fault).startswith("segment 1: r2: ")
    assert fault.reason.startswith("reported pose at the end of segment 1 is 3.000 mm")


async def test_a_fault_report_while_the_release_waits_stops_it(rig: Rig) -> None:
    rig.new_engine(line_lag_s=2.0)
    await rig.arm()
    fault = await fault_while_the_release_waits(rig, "FAULT 50 2.5 estop")
    assert (
        str(fault) == "segment 2: r2: controller FAULT 50: estop; no robot will be released again"
    )


async def test_before_release_sees_the_go_lines_unchanged(rig: Rig) -> None:
    await rig.arm()
    seen: list[tuple[int, int, list[bool]]] = []
    rig.engine.before_release = lambda k: seen.append((k, writes(rig), go_levels(rig)))
    w = writes(rig)
    await rig.engine.step(1, DEADLINE)
    await rig.engine.step(2, DEADLINE)
    mp = rig.engine.map
    # each release is two writes: the pulse raised, then cleared
    assert seen == [(1, w, mp.go_levels(0)), (2, w + 2, mp.go_levels(1))]
    assert go_levels(rig) == mp.go_levels(2)


# ---------------------------------------------------------------- while a segment runs


async def test_a_failed_go_write_names_the_write(rig: Rig) -> None:
    await rig.arm()
    await rig.engine.step(1, DEADLINE)
    assert rig.sim._server is not None
    await rig.sim._server.close()
    with pytest.raises(LockstepFault) as info:
        await rig.engine.step(2, DEADLINE)
    assert (info.value.segment, info.value.robot) == (2, None)
    assert info.value.reason.startswith("I/O module: go write failed: ")
    assert rig.engine.released == 2  # released from the moment the write left


async def test_a_read_cut_short_by_the_deadline_is_a_missed_deadline(rig: Rig) -> None:
    """Each module answer takes 0.4 s (the write too): the first read after the write
    is cut at the 0.6 s deadline. That is the deadline's fault, not the module's."""
    rig.new_engine(io_timeout_s=1.0)
    await rig.arm(durations={("r1", 1): 3.0, ("r2", 1): 3.0})
    assert rig.sim.module is not None
    rig.sim.module.delay = 0.4
    try:
        with pytest.raises(LockstepFault) as info:
            await rig.engine.step(1, 0.6)
    finally:
        rig.sim.module.delay = 0.0
    assert (info.value.segment, info.value.robot) == (1, "r1")
    assert info.value.reason == "no done within 600 ms"


async def test_a_missed_deadline_names_the_first_robot_not_done(rig: Rig) -> None:
    await rig.arm(durations={("r1", 1): 2.0})
    with pytest.raises(LockstepFault) as info:
        await rig.engine.step(1, 0.3)
    assert (info.value.segment, info.value.robot) == (1, "r1")
    assert info.value.reason == "no done within 300 ms"


async def test_a_done_line_alone_completes_a_segment(rig: Rig) -> None:
    await rig.arm()
    rig.ctl("r1").set_silent(True)
    try:
        rec = await rig.engine.step(1, DEADLINE)
    finally:
        rig.ctl("r1").set_silent(False)
    assert rec.done_via["r1"] is DoneVia.LINE
    assert rec.reads >= 1
    assert rec.done_at["r1"] >= rec.go_acked_at >= rec.go_at


async def test_a_stuck_line_is_found_by_the_audit_at_rest(rig: Rig) -> None:
    """Audits at every release here (period 0): r1's line stuck at segment 1's level
    passes while its count is within one segment of TCP's; then it is audited at rest,
    at alternating levels, and the audit at an even segment (the other level) finds r1
    still, reported done, its line showing the segment before."""
    n = 8
    await rig.arm(segments=n)
    rig.engine.audit_period = 0.0
    await rig.engine.step(1, DEADLINE)
    assert rig.sim.module is not None
    line = rig.cfg.robot("r1").io
    assert line is not None
    rig.sim.module.stick_input(line.done, True)  # stays at segment 1's level
    fault = None
    for k in range(2, n + 1):
        try:
            await rig.engine.step(k, DEADLINE)
        except LockstepFault as exc:
            fault = exc
            break
    assert fault is not None and fault.robot == "r1"
    m = re.fullmatch(
        r"done line stuck: the controller reported segment (\d+) done \d+ ms ago and stands "
        r"still, and its done line still shows segment (\d+)'s parity after 100 ms",
        fault.reason,
    )
    assert m is not None, fault.reason
    reported, shown = int(m[1]), int(m[2])
    assert reported % 2 == 0 and shown == reported - 1  # the other level than the stuck one
    assert fault.segment == reported + 1 <= 7  # within two audits at rest


async def test_the_audit_runs_at_least_every_period(rig: Rig) -> None:
    """Segments of 0.1 s, audits every 0.3 s: of the releases after the first, about one in
    three is audited, never two periods apart."""
    n = SEGMENTS
    await rig.arm(durations={(r, k): 0.1 for r in ("r1", "r2") for k in range(1, n + 1)})
    rig.engine.audit_period = 0.3
    recs = [await rig.engine.step(k, DEADLINE) for k in range(1, n + 1)]
    audited = [r.go_at for r in recs if r.audited]
    assert audited and rig.engine.audits == len(audited)
    gaps = np.diff([recs[0].go_at, *audited])
    assert (gaps < 2 * 0.3 + 0.2).all(), gaps
    await rig.engine.settle(1.0)
    assert rig.engine.audits == len(audited) + 1  # and once at the end


async def test_segments_shorter_than_the_scan_never_look_stuck(rig: Rig) -> None:
    """r1's line shows no change at all for eight segments (every change missed, as
    segments inside one scan are), longer than the line lag: no fault, and the audit at
    rest brings its count back to TCP's."""
    n = 10
    rig.new_engine(line_lag_s=0.1)
    await rig.arm(
        durations={(r, k): 0.05 for r in ("r1", "r2") for k in range(1, n + 1)}, segments=n
    )
    assert rig.sim.module is not None
    line = rig.cfg.robot("r1").io
    assert line is not None
    await rig.engine.step(1, DEADLINE)
    rig.sim.module.miss_changes(line.done, 8)  # segments 2 to 9: the line never changes
    t0 = asyncio.get_running_loop().time()
    for k in range(2, 10):
        await rig.engine.step(k, DEADLINE)
    assert (
        asyncio.get_running_loop().time() - t0 > rig.engine.line_lag
    )  # unchanged longer than the lag
    st = rig.engine._robots["r1"]
    assert (st.tcp_done, st.line_seen) == (9, 1)
    await rig.engine.audit(10, 9)  # at rest: the level is definite (parity of 9)
    assert st.line_seen == 9
    await rig.engine.step(10, DEADLINE)
    await rig.engine.settle(1.0)
    assert rig.engine.fault is None


# ---------------------------------------------------------------- DONE reports


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        (
            done_line(2, run=RUN + 1),
            f"DONE run {RUN + 1} segment 2 out of order (expected run {RUN} segment 2, released 1)",
        ),
        (
            done_line(2),
            f"DONE run {RUN} segment 2 out of order (expected run {RUN} segment 2, released 1)",
        ),
        (
            done_line(3),
            f"DONE run {RUN} segment 3 out of order (expected run {RUN} segment 2, released 1)",
        ),
        (
            done_line(1),
            f"DONE run {RUN} segment 1 out of order (expected run {RUN} segment 2, released 1)",
        ),
    ],
    ids=["another-run", "not-yet-released", "skips-ahead", "repeated"],
)
async def test_a_done_report_that_does_not_fit_stops_the_next_release(
    rig: Rig, line: str, reason: str
) -> None:
    await rig.arm()
    await rig.engine.step(1, DEADLINE)
    await rig.engine.settle(1.0)
    await inject(rig, "r1", line)
    fault = await refused(rig, 2)
    assert (fault.segment, fault.robot) == (2, "r1")
    assert fault.reason == reason


@pytest.mark.parametrize(
    ("mm", "deg", "bad"),
    [
        (0.4, 0.0, False),
        (0.0, 0.4, False),
        (0.5, 0.0, False),
        (0.0, 0.5, False),
        (0.7, 0.0, True),
        (0.0, 0.7, True),
    ],
)
async def test_a_report_off_the_plan_by_more_than_the_tolerance_stops_the_run(
    rig: Rig, mm: float, deg: float, bad: bool
) -> None:
    await rig.fetch_starts()
    planned = rig.planned()
    planned["r2"][2] += (0.0, mm, 0.0, deg)
    rig.new_engine(pose_tolerance_mm=0.5, planned=planned)
    await rig.arm()
    await rig.engine.step(1, DEADLINE)
    if not bad:
        for k in range(2, SEGMENTS + 1):
            await rig.engine.step(k, DEADLINE)
        await rig.engine.settle(1.0)
        assert rig.engine.fault is None
        return

    async def two_more() -> None:  # the DONE of 2 may come in after its line confirmed it
        await rig.engine.step(2, DEADLINE)
        await rig.engine.step(3, DEADLINE)

    with pytest.raises(LockstepFault) as info:
        await two_more()
    assert (info.value.segment, info.value.robot) == (2, "r2")
    assert str(info.value).startswith("segment 2: r2: ")  # the segment an int
    assert info.value.reason == (
        f"reported pose at the end of segment 2 is {mm:.3f} mm and {deg:.3f} deg from the "
        "planned point (tolerance 0.5)"
    )


async def test_settle_waits_for_the_last_report_and_names_the_robot_without_it(rig: Rig) -> None:
    await rig.arm()
    rig.ctl("r2").set_silent(True)
    try:
        await rig.engine.step(1, DEADLINE)  # r2's line confirms it
        with pytest.raises(LockstepFault) as info:
            await rig.engine.settle(0.3)
    finally:
        rig.ctl("r2").set_silent(False)
    assert (info.value.segment, info.value.robot) == (1, "r2")
    assert info.value.reason == "no DONE report of segment 1 within 300 ms"


async def test_settle_returns_once_every_report_is_in(rig: Rig) -> None:
    await rig.arm()
    rec = await rig.engine.step(1, DEADLINE)
    await rig.engine.settle(2.0)
    assert set(rec.controller_times) == {"r1", "r2"}
    for started, ended in rec.controller_times.values():
        assert ended > started


# ---------------------------------------------------------------- set-up


@pytest.mark.parametrize(("first", "level"), [(1, False), (2, True), (3, False), (4, True)])
async def test_prepare_sets_the_go_lines_to_the_parity_before_the_first_segment(
    rig: Rig, first: int, level: bool
) -> None:
    await rig.engine.prepare(first)
    levels = go_levels(rig)
    for a, b in rig.engine.map.go_offset.values():  # A off, B the parity before first
        assert (levels[a], levels[b]) == (False, level)
    assert rig.engine.released == first - 1


async def test_prepare_and_confirm_ready_report_a_module_error(rig: Rig) -> None:
    assert rig.sim._server is not None
    await rig.sim._server.close()
    with pytest.raises(LockstepFault) as info:
        await rig.engine.prepare(1)
    assert (info.value.segment, info.value.robot) == (1, None)
    assert info.value.reason.startswith("I/O module: ")
    rig.new_engine()
    with pytest.raises(LockstepFault) as info:
        await rig.engine.confirm_ready()
    assert str(info.value).startswith("segment 1: I/O module: ")


async def test_a_second_run_starts_from_nothing_done(rig: Rig) -> None:
    await rig.arm()
    for k in range(1, SEGMENTS + 1):
        await rig.engine.step(k, DEADLINE)
    await rig.engine.settle(1.0)
    await rig.held()
    for link in rig.cell.links.values():
        await link.ok(m.Stop)
    await rig.arm()  # the same engine, a new run of the same id: prepare resets it
    rec = await rig.engine.step(1, DEADLINE)
    assert rec.segment == 1
    assert all(len(seen) <= 1 for seen in rig.engine.dones.values())


# ---------------------------------------------------------------- TIMED blocks


async def test_timed_blocks_count_as_units_and_the_last_may_be_short(rig: Rig) -> None:
    rig.new_engine(block=4)
    rig.engine.last_segment = SEGMENTS  # units: 1-4, then 5-6
    await rig.arm(trigger=Trigger.TIMED, block=4)
    await rig.engine.step(1, DEADLINE)
    await rig.engine.step(2, DEADLINE)
    await rig.engine.settle(2.0)
    assert [r.segment for r in rig.engine.records] == [1, 2]
    for name in ("r1", "r2"):
        assert sorted(rig.engine.dones[name]) == list(range(1, SEGMENTS + 1))
    assert all(set(r.controller_times) == {"r1", "r2"} for r in rig.engine.records)
    assert await rig.held() == [SEGMENTS, SEGMENTS]


# ---------------------------------------------------------------- small parts


def test_parity_is_on_for_odd_segments() -> None:
    assert [parity(k) for k in range(5)] == [False, True, False, True, False]


def test_a_record_times_its_handshake_to_the_last_done() -> None:
    rec = SegmentRecord(segment=3, go_at=10.0)
    assert math.isnan(rec.handshake_s)
    rec.done_at.update(r1=10.5, r2=10.25)
    assert rec.handshake_s == 0.5


def test_a_fault_without_a_robot_names_only_the_segment() -> None:
    assert str(LockstepFault(4, "I/O module: gone")) == (
        "segment 4: I/O module: gone; no robot will be released again"
    )
    named = LockstepFault(4, "stuck", "r2")
    assert (named.segment, named.robot, named.reason) == (4, "r2", "stuck")
    assert str(named) == "segment 4: r2: stuck; no robot will be released again"


# ---------------------------------------------------------------- pacing


async def test_a_tcp_done_ends_the_pause_between_polls(rig: Rig) -> None:
    """With a long pause between done polls, the robots' TCP DONEs end the pause: the
    segment completes long before one pause has passed, after a few reads."""
    rig.new_engine(poll_interval_s=2.0)
    await rig.arm()
    t0 = asyncio.get_running_loop().time()
    rec = await rig.engine.step(1, 5.0)
    assert asyncio.get_running_loop().time() - t0 < 0.1  # a 4 mm segment, not a 2 s pause
    assert 1 <= rec.reads <= 3  # the go pulse's clear ends a pause too
    assert set(rec.done_via.values()) <= {DoneVia.TCP, DoneVia.LINE}


async def test_confirm_ready_paces_its_polls(rig: Rig) -> None:
    """A done line that never shows the released parity, polled with a 50 ms pause: the
    check gives up after the line lag, having read a few times, not hundreds."""
    rig.new_engine(poll_interval_s=0.05, line_lag_s=0.3)
    await rig.engine.prepare(1)
    assert rig.sim.module is not None
    line = rig.cfg.robot("r2").io
    assert line is not None
    rig.sim.module.stick_input(line.done, True)
    before = rig.sim.module.requests
    with pytest.raises(LockstepFault) as info:
        await rig.engine.confirm_ready()
    reads = rig.sim.module.requests - before
    assert info.value.robot == "r2"
    assert 3 <= reads <= 0.3 / 0.05 + 2, reads


async def after_the_go_write(rig: Rig, k: int) -> None:
    """Return once the module has taken segment k's go write (its request has arrived),
    before the engine's next read can: that read is the next request."""
    assert rig.sim.module is not None
    await rig.sim.module.wait_requests(rig.sim.module.requests + 1, timeout=5)
    assert go_levels(rig) == rig.engine.map.go_levels(k, raised=True)


async def test_a_module_that_falls_silent_after_the_go_write_is_a_module_fault(rig: Rig) -> None:
    """The read after the write times out (0.2 s) long before the segment's deadline: the
    module's fault, with the write already out (both robots move)."""
    await rig.arm(durations={("r1", 1): 2.0, ("r2", 1): 2.0})
    assert rig.sim.module is not None
    step = asyncio.ensure_future(rig.engine.step(1, 10.0))
    await after_the_go_write(rig, 1)
    rig.sim.module.set_silent(True)
    try:
        with pytest.raises(LockstepFault) as info:
            await step
    finally:
        rig.sim.module.set_silent(False)
    assert (info.value.segment, info.value.robot) == (1, None)
    assert info.value.reason.startswith("I/O module: ")
    assert "go write failed" not in info.value.reason


async def test_a_module_that_goes_away_after_the_go_write_is_a_module_fault(rig: Rig) -> None:
    await rig.arm(durations={("r1", 1): 2.0, ("r2", 1): 2.0})
    assert rig.sim._server is not None
    step = asyncio.ensure_future(rig.engine.step(1, 10.0))
    assert rig.sim.module is not None
    # the write, then the engine's first read, which it sends only once the write was
    # answered: the module goes away with the go write done
    await rig.sim.module.wait_requests(rig.sim.module.requests + 2, timeout=5)
    await rig.sim._server.close()
    with pytest.raises(LockstepFault) as info:
        await step
    assert (info.value.segment, info.value.robot) == (1, None)
    assert info.value.reason.startswith("I/O module: ")
    assert "go write failed" not in info.value.reason


async def test_without_links_the_lines_alone_carry_the_run(rig: Rig) -> None:
    rig.new_engine(links={})
    await rig.arm()
    for k in range(1, SEGMENTS + 1):
        rec = await rig.engine.step(k, DEADLINE)
        assert set(rec.done_via.values()) == {DoneVia.LINE}
        assert rec.controller_times == {}
    await rig.engine.settle(0.1)  # nothing to wait for
    assert await rig.held() == [SEGMENTS, SEGMENTS]


async def test_a_closed_engine_hears_nothing(rig: Rig) -> None:
    await rig.arm()
    await rig.engine.step(1, DEADLINE)
    await rig.engine.settle(1.0)
    rig.engine.close()
    rig.engine.close()  # twice is harmless
    await inject(rig, "r1", "FAULT 50 1.0 estop")
    await inject(rig, "r2", done_line(7))
    assert rig.engine.fault is None
    assert rig.engine._link_problem is None


async def test_a_tcp_done_alone_completes_a_segment(rig: Rig) -> None:
    """r1's done line stuck at the level it shows before the run: its TCP DONE completes
    segment 1 long before the line lag could call the line stuck."""
    rig.new_engine(line_lag_s=1.0)
    await rig.arm()
    assert rig.sim.module is not None
    line = rig.cfg.robot("r1").io
    assert line is not None
    rig.sim.module.stick_input(line.done, False)
    t0 = asyncio.get_running_loop().time()
    rec = await rig.engine.step(1, DEADLINE)
    assert asyncio.get_running_loop().time() - t0 < 0.1  # a 4 mm segment: no audit hold
    assert rec.done_via["r1"] is DoneVia.TCP


async def test_settle_waits_out_a_late_report(rig: Rig) -> None:
    """r2's reports leave 0.2 s late: its line completes the segment, settle waits for the
    report (well inside its 0.8 s), and checks it."""
    await rig.arm()
    rig.ctl("r2").set_reply_delay(0.2)
    try:
        rec = await rig.engine.step(1, DEADLINE)
        assert rec.done_via["r2"] is DoneVia.LINE
        await rig.engine.settle(0.8)
    finally:
        rig.ctl("r2").set_reply_delay(0.0)
    assert set(rec.controller_times) == {"r1", "r2"}


async def test_settle_reports_a_link_problem_at_the_last_segment(rig: Rig) -> None:
    await rig.arm()
    await rig.engine.step(1, DEADLINE)
    await rig.engine.settle(1.0)
    await inject(rig, "r1", "FAULT 50 1.0 estop")
    with pytest.raises(LockstepFault) as info:
        await rig.engine.settle(1.0)
    assert str(info.value).startswith("segment 1: r1: controller FAULT 50: estop")


async def test_a_line_that_trails_its_reports_but_moves_is_not_stuck(rig: Rig) -> None:
    """r1's done input shows each change 0.2 s late (an input filter) with a line lag of
    0.3 s, its segments last about 0.16 s: its TCP DONEs run two ahead of the line, and
    its first change shows more than the lag after the first read, but it follows each
    report within the lag, and a moving line is not stuck."""
    rig.new_engine(line_lag_s=0.3)
    assert rig.sim.module is not None
    line = rig.cfg.robot("r1").io
    assert line is not None
    rig.sim.module.lag_input(line.done, 0.2)
    await rig.arm(durations={(r, k): 0.15 for r in ("r1", "r2") for k in range(1, SEGMENTS + 1)})
    ahead = 0
    for k in range(1, SEGMENTS + 1):
        await rig.engine.step(k, DEADLINE)
        st = rig.engine._robots["r1"]
        ahead = max(ahead, st.tcp_done - st.line_seen)
    await rig.engine.settle(1.0)
    assert rig.engine.fault is None
    assert ahead >= 2  # the case the two-ahead rule is about, met and passed


async def test_a_line_whose_count_fell_behind_but_moves_is_not_stuck(rig: Rig) -> None:
    """Four times, two of r1's line changes never show (two segments inside one scan):
    its count ends eight behind TCP's, the first report it owes some 0.45 s old, past the
    line lag (0.3 s): not stuck (a count behind is a line that lags or aliases)."""
    n = 14
    rig.new_engine(line_lag_s=0.3)
    await rig.arm(
        durations={(r, k): 0.05 for r in ("r1", "r2") for k in range(1, n + 1)}, segments=n
    )
    assert rig.sim.module is not None
    line = rig.cfg.robot("r1").io
    assert line is not None
    oldest_owed = 0.0
    for k in range(1, n + 1):
        await rig.engine.step(k, DEADLINE)
        if k in (1, 4, 7, 10):
            rig.sim.module.miss_changes(line.done, 2)  # segments k+1 and k+2 unseen
        st = rig.engine._robots["r1"]
        if st.tcp_done > st.line_seen:
            owed = st.tcp_times[st.line_seen + 1]
            oldest_owed = max(oldest_owed, rig.engine.clock() - owed)
    st = rig.engine._robots["r1"]
    assert (st.tcp_done, st.line_seen) == (n, n - 8)
    assert oldest_owed > 0.3  # the owed report did age past the lag, and nothing faulted
    await rig.engine.settle(1.0)
    assert rig.engine.fault is None
    assert st.line_seen == n  # the audit at the end, at rest: the count caught up


async def refused_during(rig: Rig, k: int) -> LockstepFault:
    with pytest.raises(LockstepFault) as info:
        await rig.engine.step(k, DEADLINE)
    return info.value


async def test_tcp_dones_that_beat_the_go_writes_answer_complete_the_segment(rig: Rig) -> None:
    """The module applies the go write at once but its answer takes 0.3 s: both robots
    finish and report before the engine hears the write was done; their TCP DONEs, taken
    when they came, complete the segment."""
    rig.new_engine(io_timeout_s=1.0)
    await rig.arm()
    assert rig.sim.module is not None
    rig.sim.module.ack_delay = 0.3
    try:
        rec = await rig.engine.step(1, DEADLINE)
    finally:
        rig.sim.module.ack_delay = 0.0
    assert rec.done_via == {"r1": DoneVia.TCP, "r2": DoneVia.TCP}
    assert all(t < rec.go_acked_at for t in rec.done_at.values())
    assert rec.go_acked_at - rec.go_at >= 0.3
    assert rec.reads == 0


def test_a_plan_to_check_against_needs_its_tolerance(rig: Rig) -> None:
    with pytest.raises(
        ValueError, match=r"^a plan to check the reports against needs its pose tolerance$"
    ):
        rig.new_engine(planned=rig.planned())


async def test_a_wrong_done_line_at_the_start_is_named_exactly(rig: Rig) -> None:
    await rig.engine.prepare(1)
    assert rig.sim.module is not None
    line = rig.cfg.robot("r2").io
    assert line is not None
    rig.sim.module.stick_input(line.done, True)
    with pytest.raises(LockstepFault) as info:
        await rig.engine.confirm_ready()
    assert str(info.value) == (
        "segment 1: r2: done line shows segment 1's parity before it was released (stuck "
        "line, or a controller ahead of the gateway); no robot will be released again"
    )


async def test_prepare_gives_up_on_a_silent_module_at_its_timeout(rig: Rig) -> None:
    assert rig.sim.module is not None
    rig.sim.module.set_silent(True)
    try:
        t0 = asyncio.get_running_loop().time()
        async with asyncio.timeout(3.0):
            with pytest.raises(LockstepFault, match=r"^segment 1: I/O module: "):
                await rig.engine.prepare(1)
        elapsed = asyncio.get_running_loop().time() - t0
        assert elapsed == pytest.approx(rig.engine.io_timeout, abs=1e-9)  # the module's deadline
    finally:
        rig.sim.module.set_silent(False)


async def test_a_read_that_hangs_is_cut_at_the_segments_deadline(rig: Rig) -> None:
    """The module falls silent after the go write; its timeout (1 s) is longer than the
    segment's deadline (0.6 s): the read is cut at the deadline, and the fault is the
    deadline's, on time."""
    rig.new_engine(io_timeout_s=1.0)
    await rig.arm(durations={("r1", 1): 3.0, ("r2", 1): 3.0})
    assert rig.sim.module is not None
    t0 = asyncio.get_running_loop().time()
    step = asyncio.ensure_future(rig.engine.step(1, 0.6))
    await after_the_go_write(rig, 1)
    rig.sim.module.set_silent(True)
    try:
        async with asyncio.timeout(3.0):
            with pytest.raises(LockstepFault) as info:
                await step
    finally:
        rig.sim.module.set_silent(False)
    assert info.value.reason == "no done within 600 ms"
    # at the segment's deadline, not the read's (1 s)
    assert asyncio.get_running_loop().time() - t0 == pytest.approx(0.6, abs=1e-9)


async def test_each_read_of_the_done_lines_is_counted(rig: Rig) -> None:
    await rig.arm(durations={("r1", 1): 0.2})
    assert rig.sim.module is not None
    before = rig.sim.module.requests
    rec = await rig.engine.step(1, DEADLINE)
    # all but the go write and its clear
    assert rec.reads == rig.sim.module.requests - before - 2
    assert rec.reads > 2


async def test_with_lines_alone_the_pause_between_polls_paces_the_step(rig: Rig) -> None:
    """No TCP DONE to end a pause (both network tasks hang): the lines, polled every
    0.3 s, complete the segment on the first poll that sees both, with no pause after."""
    rig.new_engine(poll_interval_s=0.3)
    await rig.arm()
    for name in ("r1", "r2"):
        rig.ctl(name).set_silent(True)
    try:
        t0 = asyncio.get_running_loop().time()
        async with asyncio.timeout(3.0):
            rec = await rig.engine.step(1, DEADLINE)
        took = asyncio.get_running_loop().time() - t0
    finally:
        for name in ("r1", "r2"):
            rig.ctl(name).set_silent(False)
    assert rec.done_via == {"r1": DoneVia.LINE, "r2": DoneVia.LINE}
    assert 2 <= rec.reads <= 3
    # the pauses, the last read (0.5 ms) and the controllers' reaction (a 1 ms slice)
    assert took <= 0.3 * (rec.reads - 1) + 0.002, took


async def test_a_line_two_behind_over_segments_longer_than_two_scans_is_stuck(rig: Rig) -> None:
    """The scan known (16 ms): r1's line stuck at segment 1's level is audited at rest
    before segment 4 at the level it is stuck at, and passes the level; but it has not
    followed segments 2 and 3, each 100 ms, far more than two scans: a line cannot skip
    those, so it is stuck (at whichever level)."""
    rig.new_engine(scan_s=0.016)
    await rig.arm(durations={(r, k): 0.1 for r in ("r1", "r2") for k in range(1, SEGMENTS + 1)})
    rig.engine.audit_period = 0.0
    await rig.engine.step(1, DEADLINE)
    assert rig.sim.module is not None
    line = rig.cfg.robot("r1").io
    assert line is not None
    rig.sim.module.stick_input(line.done, True)
    for k in (2, 3):
        await rig.engine.step(k, DEADLINE)
    fault = await refused(rig, 4)
    assert (fault.segment, fault.robot) == (4, "r1")
    assert re.fullmatch(
        r"done line stuck: it has not followed segments 2 to 3, each at least \d+ ms long, "
        r"more than two scans of 16 ms \(a line cannot skip those\)",
        fault.reason,
    ), fault.reason


async def test_without_the_scan_a_line_two_behind_is_resynchronised(rig: Rig) -> None:
    """The same stuck line, the scan unknown: the audit at the stuck level passes and the
    count catches up (the next audit, at the other level, finds it)."""
    await rig.arm(durations={(r, k): 0.1 for r in ("r1", "r2") for k in range(1, SEGMENTS + 1)})
    rig.engine.audit_period = 0.0
    await rig.engine.step(1, DEADLINE)
    assert rig.sim.module is not None
    line = rig.cfg.robot("r1").io
    assert line is not None
    rig.sim.module.stick_input(line.done, True)
    for k in (2, 3, 4):
        await rig.engine.step(k, DEADLINE)
    assert rig.engine._robots["r1"].line_seen == 3  # resynchronised by the audit before 4


# ---------------------------------------------------------------- checks no test reached
# (found by mutation: each of these changed one line of the engine and no test noticed)


def test_an_io_map_alone_refuses_a_cell_where_only_some_robots_are_wired() -> None:
    """Not only the cell-file loader: the engine's own map refuses partial wiring."""
    cfg = sim_config()
    partial = replace(cfg, robots=(cfg.robots[0], replace(cfg.robots[1], io=None)))
    with pytest.raises(CellsyncError, match=r"every robot needs io = \{ go, done \}"):
        IoMap.from_config(partial)
    with pytest.raises(CellsyncError, match="every robot needs io"):
        IoMap.from_config(replace(cfg, robots=tuple(replace(r, io=None) for r in cfg.robots)))


async def test_the_engines_default_line_lag_is_a_quarter_second_and_the_carry_uses_it(
    rig: Rig,
) -> None:
    """An engine built without a line lag gives a stuck line exactly LINE_LAG_S (250 ms)
    to show its level at an audit; the carry's default is that same figure."""
    assert CarryOptions().line_lag_s == LINE_LAG_S == 0.25
    default = Lockstep(
        rig.io, IoMap.from_config(rig.cfg), run_id=RUN, links=rig.cell.links, io_timeout_s=0.2
    )
    rig.engine.close()
    rig.engine = default
    await rig.arm()
    await default.step(1, DEADLINE)
    await default.settle(1.0)
    assert rig.sim.module is not None
    line = rig.cfg.robot("r1").io
    assert line is not None
    rig.sim.module.stick_input(line.done, False)  # segment 0's level, not segment 1's
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    with pytest.raises(LockstepFault, match="after 250 ms") as info:
        await default.audit(2, 1)
    assert 0.25 <= loop.time() - t0 <= 0.25 + 2 * LATENCY_S + 1e-9  # the lag, then one read
    assert info.value.robot == "r1"


async def test_a_done_of_another_run_for_the_segment_in_motion_stops_the_run(rig: Rig) -> None:
    """Segment 2 is released and moving when a DONE for segment 2 of another run comes: the
    right segment, the wrong run, refused for its run alone."""
    await rig.arm(durations={("r1", 2): 2.0, ("r2", 2): 2.0})
    await rig.engine.step(1, DEADLINE)
    step = asyncio.ensure_future(rig.engine.step(2, 10.0))
    await after_the_go_write(rig, 2)
    await inject(rig, "r1", done_line(2, run=RUN + 1))
    with pytest.raises(LockstepFault) as info:
        await step
    assert (info.value.segment, info.value.robot) == (2, "r1")
    assert info.value.reason == (
        f"DONE run {RUN + 1} segment 2 out of order (expected run {RUN} segment 2, released 2)"
    )


async def test_a_done_that_skips_a_segment_inside_a_released_block_stops_the_run(
    rig: Rig,
) -> None:
    """A TIMED block of 4 (segments 1-4) is released; a DONE for segment 3 arrives before
    those of 1 and 2: inside what was released, but not the next segment."""
    rig.new_engine(block=4)
    await rig.arm(
        durations={(r, k): 1.0 for r in ("r1", "r2") for k in range(1, 5)},
        trigger=Trigger.TIMED,
        block=4,
    )
    step = asyncio.ensure_future(rig.engine.step(1, 20.0))
    await after_the_go_write(rig, 1)
    await inject(rig, "r2", done_line(3))
    with pytest.raises(LockstepFault) as info:
        await step
    assert (info.value.segment, info.value.robot) == (1, "r2")
    assert info.value.reason == (
        f"DONE run {RUN} segment 3 out of order (expected run {RUN} segment 1, released 1)"
    )


async def test_the_first_fault_is_kept_whatever_is_called_after_it(rig: Rig) -> None:
    """After a missed deadline, settle, prepare and confirm_ready each fail for a cause of
    their own (the module is silent by then): each raises the first fault, unchanged."""
    await rig.arm(durations={("r1", 1): 3.0, ("r2", 1): 3.0})
    with pytest.raises(LockstepFault) as info:
        await rig.engine.step(1, 0.3)
    first = info.value
    assert first.reason == "no done within 300 ms"
    assert rig.sim.module is not None
    rig.sim.module.set_silent(True)
    try:
        calls = {
            "settle": lambda: rig.engine.settle(0.5),
            "prepare": lambda: rig.engine.prepare(1),
            "confirm_ready": rig.engine.confirm_ready,
        }
        for name, call in calls.items():
            with pytest.raises(LockstepFault) as later:
                await call()
            assert later.value is first, name
    finally:
        rig.sim.module.set_silent(False)
    assert rig.engine.fault is first and str(first).startswith("segment 1: r")


# ---------------------------------------------------------------- the go pulse


def _go_writes(rig: Rig, since: int) -> list[tuple[float, list[tuple[bool, bool]]]]:
    """The module's writes after the first ``since`` of its log: time, and each robot's
    (A, B)."""
    assert rig.sim.module is not None
    mp = rig.engine.map
    out = []
    for t, levels in list(rig.sim.module.write_log)[since:]:
        go = levels[mp.go_first : mp.go_first + mp.go_count]
        out.append((t, [(go[a], go[b]) for a, b in mp.go_offset.values()]))
    return out


async def test_every_release_raises_line_a_and_clears_it_a_pulse_later(rig: Rig) -> None:
    """Each release: A on and B at the unit's parity in one write, then A off (B kept)
    GO_PULSE_S after the module answered, before the step returns."""
    await rig.arm(durations={("r1", 1): 0.05, ("r2", 1): 0.05})
    assert rig.sim.module is not None
    since = len(rig.sim.module.write_log)
    for k in (1, 2):
        await rig.engine.step(k, DEADLINE)
    writes_ = _go_writes(rig, since)
    assert [lv for _, lv in writes_] == [
        [(True, True)] * 2,
        [(False, True)] * 2,
        [(True, False)] * 2,
        [(False, False)] * 2,
    ]
    for (raised, _), (cleared, _) in (writes_[0:2], writes_[2:4]):
        # applied at the module: at least the pulse; at most the pulse, the release's
        # answer, and a done read in flight when the pulse ended (two round trips)
        assert GO_PULSE_S <= cleared - raised <= GO_PULSE_S + 4 * LATENCY_S + 1e-9


async def test_the_next_release_waits_for_the_pulses_low_time(rig: Rig) -> None:
    """Segments done within the pulse (a pulse longer than they last): the clear comes
    at the pulse's end, and the next release not before A has been off as long (a fast
    input sees the low level)."""
    pulse = 0.15  # three 4 mm segments at 200 mm/s each last some 30 ms
    rig.new_engine(go_pulse_s=pulse)
    await rig.arm()
    assert rig.sim.module is not None
    since = len(rig.sim.module.write_log)
    for k in (1, 2, 3):
        rec = await rig.engine.step(k, DEADLINE)
        assert max(rec.done_at.values()) - rec.go_acked_at < pulse  # done within the pulse
    times = [t for t, _ in _go_writes(rig, since)]
    assert len(times) == 6
    for raised, cleared in zip(times[0::2], times[1::2], strict=True):
        assert cleared - raised >= pulse
    for cleared, raised in zip(times[1::2], times[2::2], strict=False):
        assert raised - cleared >= pulse


def test_a_cell_of_regular_go_inputs_has_no_pulse_to_clear(rig: Rig) -> None:
    """Nobody's go input is fast: B alone releases, one write per release, A stays off."""
    regular = replace(
        rig.cfg,
        robots=tuple(
            replace(r, io=replace(r.io, go_kind=GoKind.REGULAR))
            for r in rig.cfg.robots
            if r.io is not None
        ),
    )
    mp = IoMap.from_config(regular)
    assert not mp.pulsed and IoMap.from_config(rig.cfg).pulsed
    levels = mp.go_levels(3, raised=mp.pulsed)
    assert [(levels[a], levels[b]) for a, b in mp.go_offset.values()] == [(False, True)] * 2
