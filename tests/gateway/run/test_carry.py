"""Cooperative carries end to end on the simulated cell over Modbus TCP: full runs in both
modes, and the fault matrix, each fault at seeded segments, then a resume to the end."""

from __future__ import annotations

import asyncio
import json
import random
import signal
import sqlite3
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from gateway import config as config_mod
from gateway.config import load_cell
from gateway.config.packaged import DEMO_CARRY, example_text, with_settings
from gateway.geometry.carry import movefile
from gateway.geometry.carry.planner import plan
from gateway.run.carry.lockstep import Lockstep
from gateway.run.carry.run import Carry, CarryOptions
from gateway.run.cell import Cell
from gateway.run.errors import CarryFault, CarryRefused
from gateway.run.journal import Journal
from gateway.simcell.wiring import SimulatedCell
from protocol import messages as m
from protocol.messages import StateFlag
from tests.support import edited, killed_on_a_release, sim_config, spawn_cellsync

MOVE = example_text(DEMO_CARRY)
CFG, CELL_TEXT = load_cell(None)
SEGMENTS = plan(CFG, movefile.loads(MOVE)).segments


@dataclass
class Rig:
    sim: SimulatedCell
    cfg: config_mod.CellConfig
    journal: Journal
    state_dir: Path

    def carry(self, **options: object) -> Carry:
        return Carry(
            self.cfg,
            self.journal,
            cell_text=CELL_TEXT,
            options=CarryOptions(line_lag_s=0.1, **options),
        )  # type: ignore[arg-type]

    async def states(self) -> dict[str, m.State]:
        async with Cell(self.cfg) as cell:
            return {n: await link.get_state() for n, link in cell.links.items()}

    async def reset(self, *robots: str) -> None:
        async with Cell(self.cfg) as cell:
            for name in robots or tuple(cell.links):
                await cell.links[name].ok(m.Reset)

    def completed(self) -> dict[str, int]:
        """Each simulated controller's count of completed segments, read directly."""
        out = {}
        for ctl in self.sim.controllers.controllers:
            run = ctl.program.run
            out[ctl.name] = 0 if run is None else run.done_segment
        return out

    async def held(self) -> None:
        for ctl in self.sim.controllers.controllers:
            await ctl.wait_until(lambda c=ctl: not c.arm.moving(), timeout=5)


@pytest.fixture
async def rig(tmp_path: Path, request: pytest.FixtureRequest) -> AsyncIterator[Rig]:
    # (scan, controller): the controllers run the interpreted V+ programs, or (a test on
    # real time that is about the gateway alone) their Python model, far cheaper in CPU
    param = getattr(request, "param", 0.0)
    scan, controller = param if isinstance(param, tuple) else (param, "vplus")
    cfg = sim_config(scan_s=scan, io_timeout_s=0.5)
    async with SimulatedCell(cfg, ephemeral=True, controller=controller) as sim:
        journal = Journal(tmp_path / "journal.sqlite3")
        try:
            yield Rig(sim, sim.config(), journal, tmp_path)
        finally:
            journal.close()


def assert_once_each(journal: Journal, run_id: int) -> None:
    """Across the run and the runs it resumed: every (segment, robot) exactly once."""
    done = journal.executions(run_id)
    assert len(done) == len(set(done)), "a segment executed twice"
    for robot in ("r1", "r2"):
        assert sorted(s for s, r in done if r == robot) == list(range(1, SEGMENTS + 1))


# ------------------------------------------------------------------ full runs


@pytest.mark.parametrize("rig", [0.0, 0.016], indirect=True, ids=["scan-0", "cx-scan"])
async def test_a_lockstep_carry_runs_to_the_end_and_is_journalled(
    every_reading: str, rig: Rig
) -> None:
    events: list[dict[str, object]] = []
    carry = rig.carry()
    carry.emit = events.append
    result = await carry.run(MOVE)
    assert result.outcome == "done"
    assert result.segments == SEGMENTS
    row = rig.journal.run(result.run_id)
    assert (row.outcome, row.mode, row.segments) == ("done", "lockstep", SEGMENTS)
    assert rig.journal.last_completed(result.run_id) == {"r1": SEGMENTS, "r2": SEGMENTS}
    assert_once_each(rig.journal, result.run_id)
    metrics = result.metrics
    assert metrics["segments"] == SEGMENTS
    assert metrics["grasp_error_mm_max"] < 0.05
    assert metrics["total_s"] >= metrics["min_total_s"]
    assert events[0]["event"] == "start" and events[-1]["event"] == "done"
    assert sum(e["event"] == "segment" for e in events) == SEGMENTS


SLOW = with_settings(MOVE, speed_mmps=20.0)  # skew budget 2.5 ms


async def test_a_timed_carry_is_planned_for_the_cells_skew(rig: Rig) -> None:
    """The planner slows a carry whose expected strain at the cell's skew would pass the
    tolerance (gateway/geometry/carry/strain.py): in timed mode as in lockstep, the speed it
    chose keeps the measured strain within the tolerance."""
    fast = with_settings(MOVE, speed_mmps=600.0)
    the_plan = plan(rig.cfg, movefile.loads(fast))
    assert the_plan.speed_mmps < 600.0 and the_plan.expected_strain_mm <= 0.05
    result = await rig.carry(mode="timed", block=10).run(fast)
    assert result.outcome == "done"
    assert result.metrics["speed_mmps"] == round(the_plan.speed_mmps, 3)
    assert result.metrics["strain_mm_max"] <= 0.05


async def test_a_timed_carry_runs_blocks_without_gaps_inside_them(rig: Rig) -> None:
    assert plan(CFG, movefile.loads(SLOW)).timed_allowed(0.002)
    result = await rig.carry(mode="timed", block=10).run(SLOW)
    assert result.outcome == "done"
    assert rig.journal.last_completed(result.run_id) == {"r1": SEGMENTS, "r2": SEGMENTS}
    # Inside a block the next segment starts in the slice the last one ended in, or the
    # next: at most a 1 ms slice (TIMER's resolution), where lockstep's handshake costs
    # several (a property of blended blocks, not a benchmark)
    assert result.metrics["gap_ms_p99"] <= 1.0, result.metrics
    assert_once_each(rig.journal, result.run_id)


async def test_robots_away_from_the_start_are_refused_and_not_moved(rig: Rig) -> None:
    ctl = rig.sim.controllers["r2"]
    async with Cell(rig.cfg) as cell:  # (BYE stops motion: wait inside the session)
        await cell.links["r2"].ok(m.JogWorld, dx=3.0, dy=0.0, dz=0.0, dyaw=0.0, speed=50.0)
        await rig.held()
    before = ctl.arm.joints()
    with pytest.raises(CarryRefused, match=r"not at the plan's start .* r2 is 3\.000 mm"):
        await rig.carry().run(MOVE)
    assert ctl.arm.joints() == before
    assert rig.journal.runs() == []  # refused before anything was journalled


async def test_a_robot_below_full_monitor_speed_is_refused_and_nothing_moves(rig: Rig) -> None:
    """r2's pendant at 50 %: its STATE says SLOW, and the carry is refused before a point
    is sent (the controller would refuse ARM too: 38)."""
    ctl = rig.sim.controllers["r2"]
    ctl.set_monitor_speed(50.0)
    before = {c.name: c.arm.joints() for c in rig.sim.controllers.controllers}
    with pytest.raises(CarryRefused, match=r"^r2: the monitor \(pendant\) speed is below 100 %"):
        await rig.carry().run(MOVE)
    assert {c.name: c.arm.joints() for c in rig.sim.controllers.controllers} == before
    assert rig.journal.runs() == []


@pytest.mark.parametrize("rig", [(0.0, "python")], indirect=True, ids=["python-model"])
async def test_a_robot_whose_pendant_is_in_manual_mode_is_refused(rig: Rig) -> None:
    """STATE's MANUAL flag (the Python model sets it; how V+ reads the pendant's mode is
    not confirmed, so the V+ programs never do): refused before anything is sent."""
    rig.sim.controllers["r1"].program.manual = True
    with pytest.raises(CarryRefused, match=r"^r1: the pendant is in manual mode$"):
        await rig.carry().run(MOVE)
    assert rig.journal.runs() == []


async def test_an_invalid_plan_is_refused_before_anything_moves(rig: Rig) -> None:
    bad = edited(MOVE, lambda doc: doc["move"][0].update(by=[0.0, 400.0, 10.0]))
    with pytest.raises(CarryRefused, match="the plan is not valid: move 1"):
        await rig.carry().run(bad)
    assert rig.journal.runs() == []


# ------------------------------------------------------------------ the fault matrix

Inject = Callable[[Rig], Awaitable[None]]
Clear = Callable[[Rig], Awaitable[None]]


async def _link_drop(rig: Rig) -> None:
    rig.sim.controllers["r2"].drop_connection()


async def _controller_silent(rig: Rig) -> None:
    rig.sim.controllers["r2"].set_silent(True)


async def _clear_silent(rig: Rig) -> None:
    rig.sim.controllers["r2"].set_silent(False)
    await rig.sim.controllers["r2"].wait_until(lambda: not rig.sim.controllers["r2"].connected, 5)


async def _io_drop(rig: Rig) -> None:
    await rig.sim.stop_io()


async def _io_silent(rig: Rig) -> None:
    assert rig.sim.module is not None
    rig.sim.module.set_silent(True)


def _r2_done_input(rig: Rig) -> int:
    assert rig.sim.module is not None
    line = rig.cfg.robot("r2").io
    assert line is not None
    return line.done


async def _stuck_done(rig: Rig) -> None:
    assert rig.sim.module is not None
    n = _r2_done_input(rig)
    rig.sim.module.stick_input(n, rig.sim.module.inputs[n])


async def _late_done(rig: Rig) -> None:
    rig.sim.controllers["r2"].stall_next_segment(2.5)


async def _estop(rig: Rig) -> None:
    rig.sim.controllers["r2"].set_estop(True)


async def _nothing(rig: Rig) -> None:
    return None


async def _clear_io_silent(rig: Rig) -> None:
    assert rig.sim.module is not None
    rig.sim.module.set_silent(False)


async def _clear_stuck(rig: Rig) -> None:
    assert rig.sim.module is not None
    rig.sim.module.stick_input(_r2_done_input(rig), None)


async def _clear_estop(rig: Rig) -> None:
    rig.sim.controllers["r2"].set_estop(False)


FAULTS: dict[str, tuple[Inject, Clear]] = {
    "link-drop": (_link_drop, _nothing),
    "controller-silent": (_controller_silent, _clear_silent),
    "io-drop": (_io_drop, lambda rig: rig.sim.restart_io()),
    "io-silent": (_io_silent, _clear_io_silent),
    "stuck-done": (_stuck_done, _clear_stuck),
    "late-done": (_late_done, _nothing),
    "estop": (_estop, _clear_estop),
}
SEEDED = sorted(random.Random(20261214).sample(range(3, SEGMENTS - 3), 2))
# Each fault at one of the two seeded segments, in turn: both segments are covered, and
# the matrix costs half the suite time it would at both.
FAULT_AT = [(fault, SEEDED[i % 2]) for i, fault in enumerate(FAULTS)]


@pytest.mark.parametrize(("fault", "segment"), FAULT_AT)
async def test_a_fault_holds_both_robots_and_a_resume_finishes_the_carry(
    rig: Rig, fault: str, segment: int
) -> None:
    inject, clear = FAULTS[fault]
    carry = rig.carry()

    async def hook(unit: int, engine: Lockstep) -> None:
        if unit == segment:
            await inject(rig)

    carry.before_unit = hook
    with pytest.raises(CarryFault) as info:
        await carry.run(MOVE)
    jid, at = info.value.run_id, info.value.segment
    assert at is not None and at >= segment  # found where injected, or where it showed
    await rig.held()
    row = rig.journal.run(jid)
    assert row.outcome == "fault" and row.fault
    before = rig.completed()  # from the simulator: a silent controller cannot be asked
    await clear(rig)
    await rig.held()
    states = await rig.states()
    done = {n: st.segment for n, st in states.items()}
    # clearing the fault moved nothing: no run is armed or running anywhere
    assert done == before == rig.completed()
    for st in states.values():
        assert not st.state_flags & (StateFlag.ARMED | StateFlag.RUNNING | StateFlag.MOVING)
    # the robots end at most one segment apart, neither beyond the faulted segment
    assert max(done.values()) - min(done.values()) <= 1, done
    assert max(done.values()) <= at
    # the journal knows the last segment each robot completed
    assert rig.journal.last_completed(jid) == done
    # the operator clears the fault; where one robot stopped inside a segment, they bring
    # it to the end of the segment the other finished (the only consistent position)
    faulted = [n for n, st in states.items() if st.state_flags & StateFlag.FAULT]
    if faulted:
        await rig.reset(*faulted)
    if len(set(done.values())) != 1:
        # the robot behind stopped inside its segment: where it stands short of the plan
        # point, the resume refuses until the operator brings it there (where its stop
        # left it at the point, within the start tolerance, the resume takes it from there)
        refused: str | None = None
        try:
            result = await rig.carry().resume(jid)
        except CarryRefused as exc:
            refused = str(exc)
        if refused is not None:
            assert "not at one plan point" in refused
            await _bring_to(rig, min(done, key=lambda n: done[n]), max(done.values()))
            result = await rig.carry().resume(jid)
    else:
        result = await rig.carry().resume(jid)
    assert result.outcome == "done"
    assert_once_each(rig.journal, result.run_id)


async def _bring_to(rig: Rig, robot: str, j: int) -> None:
    """The operator jogs ``robot`` to plan point j (resume finds it there by its pose)."""
    the_plan = plan(rig.cfg, replace(movefile.loads(MOVE)))
    target = next(r for r in the_plan.robots if r.robot == robot).points[j]
    async with Cell(rig.cfg) as cell:
        here = np.array((await cell.links[robot].get_state()).pose)
        d = target - here
        await cell.links[robot].ok(
            m.JogWorld, dx=float(d[0]), dy=float(d[1]), dz=float(d[2]), dyaw=float(d[3]), speed=20.0
        )
        await rig.held()


async def test_resume_refuses_while_a_fault_is_latched(rig: Rig) -> None:
    carry = rig.carry()

    async def hook(unit: int, engine: Lockstep) -> None:
        if unit == 4:
            rig.sim.controllers["r1"].set_estop(True)

    carry.before_unit = hook
    with pytest.raises(CarryFault) as info:
        await carry.run(MOVE)
    with pytest.raises(CarryRefused, match="r1: the e-stop is open"):
        await rig.carry().resume(info.value.run_id)
    rig.sim.controllers["r1"].set_estop(False)
    with pytest.raises(CarryRefused, match="r1: latched fault 50: clear it"):
        await rig.carry().resume(info.value.run_id)


# ------------------------------------------------------------------ the gateway killed


@pytest.mark.realtime  # the gateway is a subprocess, SIGKILLed
@pytest.mark.parametrize("kill_at", SEEDED)
async def test_the_gateway_killed_mid_run_leaves_a_consistent_journal_and_resumes(
    rig: Rig, kill_at: int
) -> None:
    cell_file = rig.state_dir / "cell.toml"
    cell_file.write_text(config_mod.sim_text_with_ports(rig.cfg))
    move = rig.state_dir / "carry.toml"
    move.write_text(MOVE)
    proc = await spawn_cellsync(
        "run",
        "carry",
        str(move),
        "--config",
        str(cell_file),
        "--state-dir",
        str(rig.state_dir / "state"),
        "--json",
        stdout=asyncio.subprocess.PIPE,
    )
    assert proc.stdout is not None
    async with asyncio.timeout(30):
        while True:
            event = json.loads(await proc.stdout.readline())
            if event.get("event") == "segment" and event["done"] >= kill_at:
                proc.send_signal(signal.SIGKILL)
                break
    assert await proc.wait() == -signal.SIGKILL
    # the controllers' read timeouts stop them (and latch a fault): they hold
    for ctl in rig.sim.controllers.controllers:
        await ctl.wait_until(lambda c=ctl: not c.connected and not c.arm.moving(), timeout=5)
    db = rig.state_dir / "state" / "journal.sqlite3"
    with sqlite3.connect(db) as con:
        assert con.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        completed = con.execute(
            "SELECT COUNT(*) FROM segments WHERE completed_at IS NOT NULL"
        ).fetchone()[0]
        released = con.execute("SELECT COUNT(*) FROM segments").fetchone()[0]
        rows = con.execute("SELECT COUNT(*) FROM robot_segments").fetchone()[0]
    # The progress line counts a segment once the done lines confirm it; the journal, once
    # every robot's DONE (its times and pose) is in too, which may come a cycle later.
    counts = f"killed at {kill_at}: completed {completed}, released {released}, rows {rows}"
    assert kill_at - 1 <= completed <= released <= completed + 2, counts
    assert rows >= 2 * completed, counts
    journal = Journal(db)
    try:
        row = journal.runs()[0]
        assert row.outcome == "running"  # it never ended: killed
        await rig.reset()
        states = await rig.states()
        at = {name: st.segment for name, st in states.items()}
        assert len(set(at.values())) == 1, at  # at a common boundary
        carry = Carry(
            rig.cfg, journal, cell_text=cell_file.read_text(), options=CarryOptions(line_lag_s=0.1)
        )
        try:
            result = await carry.resume(row.id)
        except CarryRefused as exc:  # killed as it released: one segment apart, refused
            refusal = str(exc)
        else:
            refusal = None
        if refusal is not None:
            assert killed_on_a_release(row.id, min(at.values()), refusal), refusal
            return
        assert result.outcome == "done", result
        done = journal.executions(result.run_id)
        assert len(done) == len(set(done)), done
        for robot in ("r1", "r2"):
            assert sorted(s for s, r in done if r == robot) == list(range(1, SEGMENTS + 1))
    finally:
        journal.close()


async def test_both_sessions_lost_inside_a_segment_resume_from_inside_it(rig: Rig) -> None:
    """As when the gateway dies mid-segment: both controllers brake at once, the same
    fraction into the same segment. Resume finishes that segment, then the carry."""
    carry = rig.carry()
    ctls = rig.sim.controllers.controllers

    async def hook(unit: int, engine: Lockstep) -> None:
        if unit == SEEDED[0]:
            for ctl in ctls:
                ctl.stall_next_segment(0.6)  # equally slow: they stay in step

            starts = {c.name: np.array(c.arm.pose()[:3]) for c in ctls}

            def far(c: object) -> bool:  # 1.5 mm into the segment: clearly inside it
                return bool(np.linalg.norm(np.array(c.arm.pose()[:3]) - starts[c.name]) > 1.5)  # type: ignore[attr-defined]

            async def drop_while_moving() -> None:
                for ctl in ctls:
                    await ctl.wait_until(lambda c=ctl: far(c), timeout=3)
                for ctl in ctls:
                    ctl.drop_connection()

            asyncio.get_running_loop().create_task(drop_while_moving())

    carry.before_unit = hook
    with pytest.raises(CarryFault) as info:
        await carry.run(MOVE)
    await rig.held()
    states = await rig.states()
    assert {st.segment for st in states.values()} == {SEEDED[0] - 1}  # inside segment SEEDED[0]
    the_plan = plan(rig.cfg, movefile.loads(MOVE))
    for rp in the_plan.robots:  # at no plan point: inside the segment
        here = np.array(states[rp.robot].pose[:3])
        assert np.linalg.norm(here - rp.points[SEEDED[0] - 1][:3]) > 1.0
        assert np.linalg.norm(here - rp.points[SEEDED[0]][:3]) > 0.5
    await rig.reset()
    result = await rig.carry().resume(info.value.run_id)
    assert result.outcome == "done"
    assert_once_each(rig.journal, result.run_id)
    for rp, ctl in zip(the_plan.robots, ctls, strict=True):
        assert np.allclose(ctl.arm.pose()[:3], rp.points[-1][:3], atol=1e-3)


async def test_a_controller_reporting_poses_off_the_plan_faults_the_run_there(rig: Rig) -> None:
    rig.sim.controllers["r2"].misreport_pose(50.0)  # 1,000 times the linkage tolerance
    with pytest.raises(
        CarryFault, match=r"r2: reported pose at the end of segment 1 is 50\.000 mm"
    ) as exc:
        await rig.carry().run(MOVE)
    assert exc.value.segment == 1 and exc.value.outcome == "fault"
    row = rig.journal.run(exc.value.run_id)
    assert row.outcome == "fault" and "tolerance 0.5" in (row.fault or "")
    assert [s["segment"] for s in rig.journal.segments(row.id)] == [1]  # nothing released after
    await rig.held()


async def test_the_pose_tolerance_is_the_cell_files(rig: Rig) -> None:
    rig.sim.controllers["r2"].misreport_pose(0.3)  # under the default 0.5 mm
    result = await rig.carry().run(MOVE)
    assert result.outcome == "done" and result.segments == SEGMENTS
    # the demo carry is closed: the robots stand at its start again
    strict = Carry(replace(rig.cfg, pose_tolerance_mm=0.2), rig.journal, cell_text=CELL_TEXT)
    with pytest.raises(CarryFault, match=r"0\.300 mm .*\(tolerance 0\.2\)"):
        await strict.run(MOVE)


@pytest.mark.realtime  # a loop held by work on it shows only on real time
@pytest.mark.parametrize("rig", [(0.0, "python")], indirect=True, ids=["python-model"])
async def test_preparing_a_long_carry_never_holds_the_event_loop(rig: Rig) -> None:
    """Planning, checking and building tens of thousands of point lines happen off the
    loop: it is never held for a controller's read timeout (1 s), so no session drops. (On
    the virtual clock work on the loop takes no time: this runs on real time, and asserts
    the consequence, not a duration; `cellsync bench daemon` reports the loop's lag.)"""
    # ~17,000 segments: some 3 s of planning and checking, which on the loop would hold it
    # three read timeouts
    long = with_settings(MOVE, max_segment_mm=0.016, max_segment_deg=0.002)
    started = asyncio.Event()
    carry = rig.carry()
    # the first segment, or the run's end if it never got that far (a dropped session)
    carry.emit = lambda event: started.set() if event["event"] != "start" else None
    running = asyncio.create_task(carry.run(long))
    await asyncio.wait_for(started.wait(), 120)
    carry.stop()
    with pytest.raises(CarryFault) as exc:
        await running
    assert exc.value.outcome == "stopped"  # not a lost session
    assert all(c.sessions_served == 1 for c in rig.sim.controllers.controllers)


async def test_a_carry_longer_than_the_controllers_buffer_streams_to_its_last_point(
    tmp_path: Path,
) -> None:
    """Each controller holds 8 points: the carry's download streams as segments complete
    (top-ups), and its last top-up ends exactly at the last point, which the controllers
    receive, confirm and run: the run is done with every segment, once each."""
    base = sim_config(io_timeout_s=0.5)
    small = tuple(replace(r, sim=replace(r.sim, capacity=8)) for r in base.robots)
    assert SEGMENTS > 3 * 8
    async with SimulatedCell(replace(base, robots=small), ephemeral=True) as sim:
        journal = Journal(tmp_path / "journal.sqlite3")
        try:
            carry = Carry(
                sim.config(), journal, cell_text=CELL_TEXT, options=CarryOptions(line_lag_s=0.1)
            )
            result = await carry.run(MOVE)
            assert (result.outcome, result.segments) == ("done", SEGMENTS)
            assert_once_each(journal, result.run_id)
            for ctl in sim.controllers.controllers:
                run = ctl.program.run
                assert run is not None and run.done_segment == SEGMENTS, ctl.name
        finally:
            journal.close()
