"""`cellsync plot run ID`: a journalled carry's skew, gaps, strain and pauses per segment,
drawn from the journal (issue 12, item 5)."""

from __future__ import annotations

import json
from pathlib import Path

from gateway.config import load_cell
from gateway.config.packaged import DEMO_CARRY, example_text
from gateway.run.carry.plot import plot_run, series
from gateway.run.carry.run import Carry
from gateway.run.journal import Journal
from gateway.simcell.wiring import SimulatedCell
from tests.support import cellsync, sim_config

_, CELL_TEXT = load_cell(None)
MOVE = example_text(DEMO_CARRY).split("[[move]]")[0] + (
    '[[move]]\ntype = "rotate"\nangle = 5.0\nabout = { fraction = 0.5 }\n'
)


async def test_a_run_is_plotted_from_the_journal(tmp_path: Path) -> None:
    async with SimulatedCell(sim_config(io_timeout_s=0.5), ephemeral=True) as sim:
        journal = Journal.in_dir(tmp_path)
        try:
            result = await Carry(sim.config(), journal, cell_text=CELL_TEXT).run(MOVE)
            data = series(journal, result.run_id)
        finally:
            journal.close()
    n = result.metrics["segments"]
    assert data["segment"] == list(range(1, n + 1))
    assert len(data["strain_mm"]) == n and None not in data["strain_mm"]
    assert round(max(data["strain_mm"]), 4) == result.metrics["strain_mm_max"]
    assert set(data["gap_ms"]) == {"r1", "r2"}
    assert all(len(g) == n - 1 for g in data["gap_ms"].values())
    # the pauses drawn are those the summary counts: none on this run, none drawn
    assert result.metrics["pauses"] == 0 and set(data["pause_ms"]) == {0.0}
    assert data["segments"] == n and data["fault_segment"] is None
    for suffix in (".svg", ".png"):
        out = tmp_path / f"run{suffix}"
        proc = cellsync(
            "plot",
            "run",
            str(result.run_id),
            "-o",
            str(out),
            "--state-dir",
            str(tmp_path),
            "--json",
        )
        assert proc.returncode == 0, proc.stderr
        assert json.loads(proc.stdout) == {"ok": True, "run": result.run_id, "plot": str(out)}
        assert out.stat().st_size > 1000
    assert b"strain (mm)" in (tmp_path / "run.svg").read_bytes()
    shown = json.loads(
        cellsync("runs", "show", str(result.run_id), "--state-dir", str(tmp_path), "--json").stdout
    )
    for key in ("strain_mm_p50", "strain_mm_p99", "strain_mm_max", "pauses", "pause_ms_max"):
        assert shown["metrics"][key] == result.metrics[key]


def test_plot_run_names_what_is_wrong(tmp_path: Path) -> None:
    Journal.in_dir(tmp_path).close()
    proc = cellsync("plot", "run", "7", "-o", str(tmp_path / "x.svg"), "--state-dir", str(tmp_path))
    assert proc.returncode != 0 and "7" in proc.stderr
    proc = cellsync("plot", "run", "-o", str(tmp_path / "x.svg"), "--state-dir", str(tmp_path))
    assert proc.returncode != 0 and "plot run needs a run id" in proc.stderr


def test_plot_run_refuses_a_workspace_run_and_says_what_does_draw_it(tmp_path: Path) -> None:
    from gateway.run.vocabulary import CarryMode

    journal = Journal.in_dir(tmp_path)
    rid = journal.start_run(
        mode=CarryMode.WORKSPACE,
        move_file="",
        cell_file="",
        segments=3,
        first_segment=1,
        controller_run=0,
        min_total_s=1.0,
        hints={},
        kind="workspace",
    )
    journal.close()
    proc = cellsync(
        "plot", "run", str(rid), "-o", str(tmp_path / "x.svg"), "--state-dir", str(tmp_path)
    )
    assert proc.returncode == 2 and "is a workspace run" in proc.stderr, proc.stderr
    assert "plot workspace TASK" in proc.stderr and not (tmp_path / "x.svg").exists()


def test_a_faulted_runs_series_marks_where_it_stopped_and_drops_phantom_pauses(
    tmp_path: Path,
) -> None:
    from gateway.run.journal import RobotDone
    from gateway.run.vocabulary import CarryMode, Outcome

    with Journal.in_dir(tmp_path) as j:
        rid = j.start_run(
            mode=CarryMode.LOCKSTEP,
            move_file="m",
            cell_file="c",
            segments=40,
            first_segment=1,
            controller_run=1,
            min_total_s=4.0,
            hints={},
        )
        for s in range(1, 11):  # segment 10 released, never completed: the fault
            j.released(rid, s)
            if s < 10:
                rows = [
                    RobotDone(r, 1.0, None, 0.1 * s, 0.1 * s + 0.09, (0, 0, 0, 0))
                    for r in ("r1", "r2")
                ]
                j.completed(rid, s, 0.5, rows, 0.01, 0.004 if s % 2 else 25.0)
        j.end_run(rid, Outcome.FAULT, "segment 10: r2: no done within 567 ms", {"pauses": 4})
        data = series(j, rid)
        plot_run(j, rid, tmp_path / "run.svg", 0.05)
    assert data["fault_segment"] == 10 and data["segments"] == 40
    # 4 µs waits are journalled but no pause (the summary counts 4, all of 25 ms)
    assert data["pause_ms"][:9] == [0.0, 25.0, 0.0, 25.0, 0.0, 25.0, 0.0, 25.0, 0.0]
    assert b"fault at segment 10" in (tmp_path / "run.svg").read_bytes()


async def test_a_runs_plot_marks_where_each_move_ends(tmp_path: Path) -> None:
    """The demo's carry (three moves): the series names the segments after which moves 1
    and 2 end, as the plan counts them; a run journalled without its cell file has none
    (its plan cannot be made again); the empty pause panel says so."""
    import dataclasses

    from gateway import config
    from gateway.geometry.carry import movefile, planner
    from gateway.run.carry.plot import _move_ends

    move = example_text(DEMO_CARRY)
    async with SimulatedCell(sim_config(io_timeout_s=0.5), ephemeral=True) as sim:
        with Journal.in_dir(tmp_path) as journal:
            result = await Carry(sim.config(), journal, cell_text=CELL_TEXT).run(move)
            data = series(journal, result.run_id)
            row = journal.run(result.run_id)
            plot_run(journal, result.run_id, tmp_path / "run.svg", None)
    counts = planner.plan(config.loads(CELL_TEXT), movefile.loads(move)).segments_per_move
    assert len(counts) == 3
    assert data["move_ends"] == [counts[0], counts[0] + counts[1]]
    assert _move_ends(dataclasses.replace(row, cell_file="")) == []  # no cell file: none
    assert b"no pauses" in (tmp_path / "run.svg").read_bytes()
