"""The run journal on its own: what each write records, how it reads back, its settings."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from gateway.run.journal import Journal, JournalError, JournalFailed, RobotDone, digest
from gateway.run.vocabulary import CarryMode, DoneVia, Outcome

POSE = (400.0, 10.0, 150.0, 5.0)


def start(journal: Journal, **kw: object) -> int:
    args: dict[str, object] = dict(
        mode=CarryMode.LOCKSTEP,
        move_file="move",
        cell_file="cell",
        segments=3,
        first_segment=1,
        controller_run=0,
        min_total_s=1.5,
        hints={"r1": 10.0, "r2": -5.0},
        started_by="alice",
    )
    return journal.start_run(**{**args, **kw})  # type: ignore[arg-type]


@pytest.fixture
def journal(tmp_path: Path) -> Journal:
    j = Journal(tmp_path / "state" / "journal.sqlite3")
    yield j  # type: ignore[misc]
    j.close()


def test_a_run_reads_back_as_written_with_its_words_typed(journal: Journal) -> None:
    rid = start(journal)
    row = journal.run(rid)
    assert (row.mode, row.outcome, row.started_by) == (CarryMode.LOCKSTEP, Outcome.RUNNING, "alice")
    assert isinstance(row.mode, CarryMode) and isinstance(row.outcome, Outcome)
    assert (row.move_file, row.cell_file) == ("move", "cell")
    assert (row.plan_hash, row.config_hash) == (digest("move"), digest("cell"))
    assert (row.segments, row.first_segment, row.min_total_s) == (3, 1, 1.5)
    assert row.hints == {"r1": 10.0, "r2": -5.0}
    assert row.ended_at is None and row.metrics is None and row.fault is None
    journal.end_run(rid, Outcome.FAULT, "segment 2: r2: link backoff", {"segments": 1})
    ended = journal.run(rid)
    assert ended.outcome is Outcome.FAULT and ended.fault == "segment 2: r2: link backoff"
    assert ended.metrics == {"segments": 1} and ended.ended_at is not None
    assert "move_file" not in ended.as_json() and "move_file" in ended.as_json(full=True)


def test_runs_are_listed_newest_first_and_an_unknown_id_is_an_error(journal: Journal) -> None:
    ids = [start(journal) for _ in range(4)]
    assert ids == sorted(ids) and len(set(ids)) == 4
    assert [r.id for r in journal.runs()] == ids[::-1]
    assert [r.id for r in journal.runs(limit=2)] == ids[:1:-1]
    with pytest.raises(JournalError, match=f"no run {ids[-1] + 1}"):
        journal.run(ids[-1] + 1)


def test_segments_record_release_then_each_robots_completion(journal: Journal) -> None:
    rid = start(journal)
    journal.released(rid, 1)
    assert journal.segments(rid) == [
        {
            "segment": 1,
            "released_at": pytest.approx(journal.segments(rid)[0]["released_at"]),
            "completed_at": None,
            "skew_ms": None,
            "strain_mm": None,
            "pause_ms": None,
        }
    ]
    journal.completed(
        rid,
        1,
        0.8,
        [
            RobotDone("r1", 1.0, DoneVia.LINE, 10.0, 10.5, POSE),
            RobotDone("r2", 1.1, DoneVia.TCP, 11.0, 11.5, POSE),
        ],
    )
    seg = journal.segments(rid)[0]
    assert seg["completed_at"] is not None and seg["skew_ms"] == 0.8
    journal.released(rid, 2)
    journal.robot_done(rid, 2, "r1", (12.0, 12.5), POSE)  # only r1 finished 2 (a fault)
    assert journal.last_completed(rid) == {"r1": 2, "r2": 1}
    assert journal.executions(rid) == [(1, "r1"), (1, "r2"), (2, "r1")]
    with sqlite3.connect(journal.path) as db:
        via = dict(db.execute("SELECT robot, via FROM robot_segments WHERE segment = 1"))
    assert via == {"r1": "io", "r2": "tcp"}


def test_a_segment_is_released_once_and_a_completion_never_overwritten(journal: Journal) -> None:
    rid = start(journal)
    journal.released(rid, 1)
    with pytest.raises(JournalFailed, match="UNIQUE constraint"):  # released twice
        journal.released(rid, 1)
    journal.robot_done(rid, 1, "r1", (1.0, 2.0), POSE)
    journal.robot_done(rid, 1, "r1", None, None, via=DoneVia.FOUND)  # ignored: already there
    with sqlite3.connect(journal.path) as db:
        assert db.execute("SELECT via, ctl_started FROM robot_segments").fetchall() == [
            ("tcp", 1.0)
        ]


def test_a_resumed_run_chains_to_the_run_it_resumed(journal: Journal) -> None:
    first = start(journal)
    journal.robot_done(first, 1, "r1", (1.0, 2.0), POSE)
    second = start(journal, first_segment=2, resumed_from=first)
    journal.robot_done(second, 2, "r1", (3.0, 4.0), POSE)
    assert [r.id for r in journal.chain(second)] == [second, first]
    assert journal.executions(second) == [(1, "r1"), (2, "r1")]


def test_the_journal_runs_in_wal_mode_with_foreign_keys(journal: Journal) -> None:
    assert journal._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert journal._db.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    with pytest.raises(JournalFailed, match="FOREIGN KEY constraint"):  # a segment of no run
        journal.released(999, 1)


def test_what_was_written_survives_closing_and_reopening(tmp_path: Path) -> None:
    j = Journal.in_dir(tmp_path)
    rid = start(j)
    j.released(rid, 1)
    j.close()
    again = Journal.in_dir(tmp_path)
    try:
        assert again.run(rid).outcome is Outcome.RUNNING
        assert [s["segment"] for s in again.segments(rid)] == [1]
    finally:
        again.close()


def _started(j: Journal, source: str | None) -> int:
    return j.start_run(
        mode=CarryMode.LOCKSTEP,
        move_file="m",
        cell_file="c",
        segments=40,
        first_segment=1,
        controller_run=0,
        min_total_s=1.0,
        hints={},
        source=source,
    )


def test_runs_lists_each_run_with_its_date_and_file_and_says_when_there_is_none(
    tmp_path: Path,
) -> None:
    import datetime
    import json

    from tests.support import cellsync

    empty = cellsync("runs", "--state-dir", str(tmp_path))
    assert empty.returncode == 0
    assert empty.stdout.strip() == f"no runs in the journal {tmp_path / 'journal.sqlite3'}"
    with Journal.in_dir(tmp_path) as j:
        first = _started(j, "/cells/a/bar-carry.toml")
        j.end_run(first, Outcome.DONE, None, {"skew_ms_p99": 1.25})
        second = _started(j, None)  # a run whose file's name nobody gave
        row = j.run(first)
    listed = cellsync("runs", "--state-dir", str(tmp_path), extra_env={"COLUMNS": "100"})
    assert listed.returncode == 0, listed.stderr
    day = datetime.datetime.fromtimestamp(row.started_at).strftime("%Y-%m-%d %H:%M")
    lines = listed.stdout.splitlines()
    mine = next(line for line in lines if f" {first} " in line)
    assert day in mine and "bar-carry.toml" in mine and "done" in mine and "carry lockstep" in mine
    assert any(f" {second} " in line and " - " in line for line in lines)
    shown = cellsync("runs", "show", str(first), "--state-dir", str(tmp_path)).stdout
    assert f"started_at: {day}" in shown and "source: /cells/a/bar-carry.toml" in shown
    assert "skew_ms_p99=1.25" in shown and "resumed_from: -" in shown
    as_json = json.loads(cellsync("runs", "--json", "--state-dir", str(tmp_path)).stdout)
    got = {r["id"]: r for r in as_json}
    assert got[first]["source"] == "/cells/a/bar-carry.toml" and got[second]["source"] is None
    assert got[first]["started"].endswith("+00:00") and got[first]["ended"] is not None


def test_the_latest_run_of_a_kind_skips_the_other_kind(tmp_path: Path) -> None:
    # a linked jog's object is the latest carry's, even after a workspace run
    from gateway.run.vocabulary import RunKind

    with Journal.in_dir(tmp_path) as j:
        assert j.latest(RunKind.CARRY) is None
        carry = _started(j, "/cells/bar.toml")
        workspace = j.start_run(
            mode=CarryMode.WORKSPACE,
            move_file="[task]",
            cell_file="c",
            segments=9,
            first_segment=1,
            controller_run=0,
            min_total_s=1.0,
            hints={},
            kind=RunKind.WORKSPACE,
        )
        latest = j.latest(RunKind.CARRY)
        assert latest is not None and latest.id == carry and latest.move_file == "m"
        newest = j.latest(RunKind.WORKSPACE)
        assert newest is not None and newest.id == workspace
