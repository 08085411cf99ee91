"""A workspace run stopped, or faulted, and resumed from where each robot stands
(gateway/run/workspace/resume.py, gateway/run/workspace/run.py `resumed_run`): the pure location and
the rest of the paths, then the whole of it on the interpreted V+ cell, with the arms
sampled every ms. Between the runs, each robot's every segment is journalled once."""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gateway.geometry.kinematics import ScaraModel, forward
from gateway.geometry.workspace import taskfile
from gateway.geometry.workspace.capsules import capsule_axes
from gateway.geometry.workspace.clearance import gaps_at
from gateway.geometry.workspace.plan import WorkspacePlan, plan_workspace
from gateway.run.cell import Cell
from gateway.run.journal import Journal
from gateway.run.vocabulary import DoneVia, Outcome
from gateway.run.workspace.resume import NOWHERE, ResumeRefused, locate, plan_rest, rest_of
from gateway.run.workspace.run import WorkspaceRefused, WorkspaceRun, resumed_run
from gateway.simcell.wiring import SimulatedCell
from protocol import messages as m
from tests.gateway.workspace.arms import CELL_TEXT, TASK_TEXT, ArmSampler, at_start, gaps
from tests.support import sim_config

TOL = 0.5


@pytest.fixture(scope="module")
def plan() -> WorkspacePlan:
    return plan_workspace(sim_config(io_timeout_s=0.5), taskfile.loads(TASK_TEXT))


def _model(robot: str) -> ScaraModel:
    return ScaraModel.from_config(sim_config().robot(robot).kinematics)


def _pose(model: ScaraModel, q: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in forward(model, q[None, :])[0])


# ------------------------------------------------------------------ pure


def test_a_robot_is_located_at_a_point_inside_a_segment_or_nowhere(plan: WorkspacePlan) -> None:
    p = plan.paths[0]
    model = _model(p.robot)
    moving = [k for k in range(p.segments) if not p.dwell[k] and p.duration[k] > 0]
    k = moving[len(moving) // 2]
    assert locate(model, p.q, p.q[k + 1], _pose(model, p.q[k + 1]), k + 1, TOL) == (k + 1, 0.0)
    # counted one behind (its DONE was lost): found at the next point
    assert locate(model, p.q, p.q[k + 1], _pose(model, p.q[k + 1]), k, TOL) == (k + 1, 0.0)
    inside = p.q[k] + 0.3 * (p.q[k + 1] - p.q[k])
    at, f = locate(model, p.q, inside, _pose(model, inside), k, TOL)
    assert at == k and f == pytest.approx(0.3)
    off = inside + np.array([3.0, 0.0, 0.0, 0.0])  # moved by hand since: on no segment
    assert locate(model, p.q, off, _pose(model, off), k, TOL) == NOWHERE


def test_at_a_dwell_the_robot_is_placed_before_it_so_the_dwell_runs_again(
    plan: WorkspacePlan,
) -> None:
    p = plan.paths[0]
    model = _model(p.robot)
    k = next(k for k in range(1, p.segments) if p.dwell[k] and p.duration[k] > 0)
    # q[k] == q[k + 1]: standing there, counted at k, it has not dwelt yet
    assert locate(model, p.q, p.q[k], _pose(model, p.q[k]), k, TOL) == (k, 0.0)


def test_the_rest_of_a_path_starts_where_the_robot_stands(plan: WorkspacePlan) -> None:
    p = plan.paths[1]
    k = p.segments // 2
    here = p.q[k] + 0.25 * (p.q[k + 1] - p.q[k])
    # standing inside segment k + 1: a rest there (segment k, done), then the rest of k + 1
    rest, offset, standing = rest_of(p, k, 0.25, here)
    assert offset == k - 1 and standing and rest.segments == p.segments - k + 1
    assert np.allclose(rest.q[:2], here) and rest.duration[0] == 0.0
    assert np.allclose(rest.q[2:], p.q[k + 1 :])
    assert rest.duration[1] == pytest.approx(0.75 * p.duration[k])
    assert np.allclose(rest.duration[2:], p.duration[k + 1 :])
    rest, offset, standing = rest_of(p, k, 0.0, p.q[k])  # at point k
    assert offset == k - 1 and np.allclose(rest.q[1:], p.q[k:])
    assert np.allclose(rest.duration[1:], p.duration[k:])
    done, offset, standing = rest_of(p, p.segments, 0.0, p.q[-1])  # finished: a rest only
    assert offset == p.segments - 1 and done.segments == 1 and done.duration[0] == 0.0
    same, offset, standing = rest_of(p, 0, 0.0, p.q[0])  # never started: the path itself
    assert same is p and offset == 0 and not standing


def test_a_resume_from_where_the_robots_block_each_other_is_refused(plan: WorkspacePlan) -> None:
    cfg = sim_config(io_timeout_s=0.5)
    a, b = plan.paths
    joints = {a.robot: a.q[0], b.robot: b.q[0]}
    # Where both stand nearest each other (their capsules' gap, computed here on its own):
    # with a clearance floor above that gap, standing there is already too close.
    axes = [
        capsule_axes(
            _model(p.robot),
            cfg.robot(p.robot).body,
            cfg.robot(p.robot).base,
            np.repeat(p.q[1:-1], n, axis=0) if x == 0 else np.tile(p.q[1:-1], (n, 1)),
        )
        for x, p, n in ((0, a, b.segments - 1), (1, b, a.segments - 1))
    ]
    gap = gaps_at(axes[0], axes[1], cfg.robot(a.robot).body, cfg.robot(b.robot).body)
    i, j = divmod(int(np.argmin(gap)), b.segments - 1)
    at = {a.robot: (i + 1, 0.0), b.robot: (j + 1, 0.0)}
    with pytest.raises(ResumeRefused, match="closer than their clearance"):
        plan_rest(cfg, plan.paths, at, joints, float(gap.min()) + 1.0, 7)
    # Without the floor they are not too close, but there (each above its fixture, as the
    # robots could be left by hand) each blocks the other's next step: no order lets both
    # finish, and the refusal says where each stands.
    with pytest.raises(ResumeRefused, match=r"no order lets both robots finish \(r1 at its"):
        plan_rest(cfg, plan.paths, at, joints, 0.0, 7)
    with pytest.raises(ResumeRefused, match=f"{b.robot} stands on no point"):
        plan_rest(cfg, plan.paths, {a.robot: (0, 0.0), b.robot: NOWHERE}, joints, 0.0, 7)
    ok = plan_rest(cfg, plan.paths, {a.robot: (3, 0.0), b.robot: (0, 0.0)}, joints, 0.0, 7)
    assert ok.offsets == (2, 0) and ok.standing == (True, False) and ok.viable[0, 0]


# ------------------------------------------------------------------ on the simulated cell


def _segments(journal: Journal, run_id: int, robot: str) -> list[int]:
    return sorted(r["segment"] for r in journal.robot_segments(run_id) if r["robot"] == robot)


def _tcp_segments(journal: Journal, run_id: int, robot: str) -> list[int]:
    return sorted(
        r["segment"]
        for r in journal.robot_segments(run_id)
        if r["robot"] == robot and r["via"] == DoneVia.TCP
    )


async def _first_run(sim: SimulatedCell, plan: WorkspacePlan, journal: Journal, act: str) -> Any:
    """The task until r1 has done 12 segments; then `act`: stop the run, or e-stop r2."""
    run: WorkspaceRun

    def seen(ev: dict[str, object]) -> None:
        if ev.get("event") == "segment" and ev["robot"] == "r1" and ev["segment"] == 12:
            if act == "stop":
                run.stop("stopped by the test")
            else:
                sim.controllers["r2"].set_estop(True)

    run = WorkspaceRun(sim.config(), CELL_TEXT, TASK_TEXT, plan, journal, emit=seen, stall_s=2.0)
    return await run.run()


@pytest.fixture
async def cell(plan: WorkspacePlan, tmp_path: Path) -> AsyncIterator[tuple[SimulatedCell, Journal]]:
    """The simulated cell with both arms at the task's start, and a journal."""
    async with SimulatedCell(at_start(sim_config(io_timeout_s=0.5), plan), ephemeral=True) as sim:
        journal = Journal(tmp_path / "j.sqlite3")
        try:
            yield sim, journal
        finally:
            journal.close()


async def test_a_stopped_workspace_run_resumes_from_where_each_robot_stands(
    plan: WorkspacePlan, cell: tuple[SimulatedCell, Journal]
) -> None:
    sim, journal = cell
    cfg = sim.config()
    async with ArmSampler(sim) as arms:
        first = await _first_run(sim, plan, journal, "stop")
        assert first.outcome is Outcome.STOPPED, first.fault
        # each robot ran out its grant and stands at a segment's end: the last limit
        last = {}
        for robot, what, seg in journal.grants(first.run_id):
            last[robot] = seg if what == "limit" else last.get(robot, 0)
        assert first.metrics["segments_done"] == [last["r1"], last["r2"]]
        assert journal.run(first.run_id).outcome is Outcome.STOPPED
        async with Cell(cfg) as links:
            again = await resumed_run(cfg, CELL_TEXT, journal, first.run_id, links)
            second = await again.run(links)
    assert second.outcome is Outcome.DONE, second.fault
    row = journal.run(second.run_id)
    assert row.resumed_from == first.run_id and row.kind == "workspace"
    for x, p in enumerate(plan.paths):
        before = _tcp_segments(journal, first.run_id, p.robot)
        after = _tcp_segments(journal, second.run_id, p.robot)
        assert before == list(range(1, first.metrics["segments_done"][x] + 1))
        assert before + after == list(range(1, p.segments + 1))  # every segment, once
    with pytest.raises(WorkspaceRefused, match="is done: nothing to resume"):
        async with Cell(cfg) as links:
            await resumed_run(cfg, CELL_TEXT, journal, second.run_id, links)
    assert gaps(cfg, arms.samples).min() > 0.0


async def test_a_workspace_run_faulted_by_an_estop_resumes_after_reset(
    plan: WorkspacePlan, cell: tuple[SimulatedCell, Journal]
) -> None:
    """The e-stop stops r2 where it is and the gateway aborts r1 (mid-segment, often): once
    the e-stop is closed and the fault reset, the resume finds each on its path and the
    task ends done; what each robot did is journalled once across both runs."""
    sim, journal = cell
    cfg = sim.config()
    async with ArmSampler(sim) as arms:
        first = await _first_run(sim, plan, journal, "estop")
        assert first.outcome is Outcome.FAULT and "50" in (first.fault or "")
        for c in sim.controllers.controllers:
            await c.wait_until(lambda c=c: not c.arm.moving(), timeout=5)
        async with Cell(cfg) as links:
            with pytest.raises(WorkspaceRefused, match="r2: the e-stop is open"):
                await (await resumed_run(cfg, CELL_TEXT, journal, first.run_id, links)).run(links)
            sim.controllers["r2"].set_estop(False)
            await links.links["r2"].ok(m.Reset)
            again = await resumed_run(cfg, CELL_TEXT, journal, first.run_id, links)
            second = await again.run(links)
    assert second.outcome is Outcome.DONE, second.fault
    for p in plan.paths:
        both = _segments(journal, first.run_id, p.robot) + _segments(
            journal, second.run_id, p.robot
        )
        assert sorted(set(both)) == list(range(1, p.segments + 1))
    assert gaps(cfg, arms.samples).min() > 0.0


async def test_a_resume_is_refused_when_a_robot_was_moved_since(
    plan: WorkspacePlan, cell: tuple[SimulatedCell, Journal]
) -> None:
    sim, journal = cell
    cfg = sim.config()
    first = await _first_run(sim, plan, journal, "stop")
    assert first.outcome is Outcome.STOPPED
    async with Cell(cfg) as links:
        await links.links["r2"].ok(m.JogJoint, axis=1, delta=4.0, speed=20.0)
        ctl = sim.controllers["r2"]
        await ctl.wait_until(lambda: not ctl.arm.moving(), timeout=5)
        with pytest.raises(WorkspaceRefused, match="r2 stands on no point or segment"):
            await resumed_run(cfg, CELL_TEXT, journal, first.run_id, links)
    assert len(journal.runs()) == 1  # nothing was journalled, nothing moved


async def test_a_carry_run_is_not_resumed_as_a_workspace_run(tmp_path: Path) -> None:
    from gateway.run.vocabulary import CarryMode

    journal = Journal(tmp_path / "j.sqlite3")
    rid = journal.start_run(
        mode=CarryMode.LOCKSTEP,
        move_file="",
        cell_file=CELL_TEXT,
        segments=3,
        first_segment=1,
        controller_run=0,
        min_total_s=1.0,
        hints={},
    )
    cfg = sim_config()
    with pytest.raises(WorkspaceRefused, match="is a carry run"):
        await resumed_run(cfg, CELL_TEXT, journal, rid, Cell(cfg))
    journal.close()


async def test_a_run_stopped_while_it_starts_grants_nothing_and_moves_nothing(
    plan: WorkspacePlan, cell: tuple[SimulatedCell, Journal]
) -> None:
    sim, journal = cell
    before = {c.name: c.arm.joints() for c in sim.controllers.controllers}
    run = WorkspaceRun(sim.config(), CELL_TEXT, TASK_TEXT, plan, journal)
    run.stop("stopped before it started")
    result = await run.run()
    assert result.outcome is Outcome.STOPPED and result.fault == "stopped before it started"
    assert journal.grants(result.run_id) == [] and journal.robot_segments(result.run_id) == []
    assert {c.name: c.arm.joints() for c in sim.controllers.controllers} == before
