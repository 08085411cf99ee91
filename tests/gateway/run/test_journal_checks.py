"""Each thing the journal records, read back column by column from the file itself (a
second SQLite connection, as an operator's tool would read it), and each of its settings
and orderings on its own."""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from gateway.run import journal as journal_module
from gateway.run.journal import (
    SCHEMA,
    Journal,
    JournalError,
    JournalFailed,
    RobotDone,
    default_state_dir,
    digest,
)
from gateway.run.vocabulary import CarryMode, DoneVia, Outcome
from tests.gateway.run.test_journal import POSE, start


@pytest.fixture
def journal(tmp_path: Path) -> Iterator[Journal]:
    j = Journal(tmp_path / "state" / "journal.sqlite3")
    yield j
    j.close()


def rows(journal: Journal, sql: str, *args: object) -> list[dict[str, object]]:
    with sqlite3.connect(journal.path) as db:
        db.row_factory = sqlite3.Row
        return [dict(r) for r in db.execute(sql, args)]


def test_digest_is_the_first_16_hex_digits_of_the_utf8_sha256() -> None:
    text = "grasp_length = 150.0 # ä"
    assert digest(text) == hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]
    assert len(digest("")) == 16


def test_every_column_of_a_started_run_is_in_the_file(journal: Journal) -> None:
    before = time.time()
    rid = start(
        journal,
        mode=CarryMode.TIMED,
        move_file="mv ü",
        cell_file="cell",
        segments=9,
        first_segment=4,
        controller_run=12,
        min_total_s=2.25,
        hints={"r1": 1.5},
        started_by="bob",
    )
    (row,) = rows(journal, "SELECT * FROM runs")
    assert row == {
        "id": rid,
        "kind": "carry",
        "mode": "timed",
        "plan_hash": digest("mv ü"),
        "config_hash": digest("cell"),
        "move_file": "mv ü",
        "cell_file": "cell",
        "started_by": "bob",
        "started_at": row["started_at"],
        "ended_at": None,
        "outcome": "running",
        "fault": None,
        "segments": 9,
        "first_segment": 4,
        "resumed_from": None,
        "controller_run": 12,
        "min_total_s": 2.25,
        "hints": json.dumps({"r1": 1.5}),
        "metrics": None,
        "source": None,  # no file name given
    }
    assert before <= row["started_at"] <= time.time()  # type: ignore[operator]


def test_a_run_started_by_nobody_in_particular_is_the_user(journal: Journal) -> None:
    rid = start(journal, started_by=None)
    assert journal.run(rid).started_by == journal_module._who()
    assert journal_module._who() != ""


def test_the_controller_run_is_updated_on_its_run_only(journal: Journal) -> None:
    a, b = start(journal), start(journal)
    journal.set_controller_run(b, 41)
    assert (journal.run(a).controller_run, journal.run(b).controller_run) == (0, 41)


def test_a_completion_records_every_robot_column(journal: Journal) -> None:
    rid = start(journal)
    journal.released(rid, 1)
    t = time.time()
    journal.completed(
        rid,
        1,
        1.25,
        [
            RobotDone("r1", 3.5, DoneVia.LINE, 10.0, 10.5, POSE),
            RobotDone("r2", 3.75, DoneVia.TCP, None, None, None),
        ],
        0.0125,
        300.5,
    )
    (seg,) = rows(journal, "SELECT * FROM segments")
    assert seg["skew_ms"] == 1.25 and seg["run_id"] == rid and seg["segment"] == 1
    assert (seg["strain_mm"], seg["pause_ms"]) == (0.0125, 300.5)
    assert t <= seg["completed_at"] <= time.time()  # type: ignore[operator]
    assert seg["released_at"] <= seg["completed_at"]  # type: ignore[operator]
    got = rows(journal, "SELECT * FROM robot_segments ORDER BY robot")
    assert got == [
        {
            "run_id": rid,
            "segment": 1,
            "robot": "r1",
            "done_at": 3.5,
            "via": "io",
            "ctl_started": 10.0,
            "ctl_ended": 10.5,
            "x": POSE[0],
            "y": POSE[1],
            "z": POSE[2],
            "yaw": POSE[3],
        },
        {
            "run_id": rid,
            "segment": 1,
            "robot": "r2",
            "done_at": 3.75,
            "via": "tcp",
            "ctl_started": None,
            "ctl_ended": None,
            "x": None,
            "y": None,
            "z": None,
            "yaw": None,
        },
    ]


def test_a_completion_touches_only_its_own_segment(journal: Journal) -> None:
    rid, other = start(journal), start(journal)
    for r in (rid, other):
        journal.released(r, 1)
        journal.released(r, 2)
    journal.completed(rid, 2, 0.5, [])
    done = {
        (s["run_id"], s["segment"]): s["completed_at"]
        for s in rows(journal, "SELECT * FROM segments")
    }
    assert [k for k, v in done.items() if v is not None] == [(rid, 2)]


def test_a_lone_robot_done_records_its_columns(journal: Journal) -> None:
    rid = start(journal)
    journal.robot_done(rid, 3, "r2", (5.0, 6.0), POSE, via=DoneVia.FOUND)
    journal.robot_done(rid, 4, "r2", None, None)
    got = rows(journal, "SELECT * FROM robot_segments ORDER BY segment")
    assert got == [
        {
            "run_id": rid,
            "segment": 3,
            "robot": "r2",
            "done_at": None,
            "via": "found at resume",
            "ctl_started": 5.0,
            "ctl_ended": 6.0,
            "x": POSE[0],
            "y": POSE[1],
            "z": POSE[2],
            "yaw": POSE[3],
        },
        {
            "run_id": rid,
            "segment": 4,
            "robot": "r2",
            "done_at": None,
            "via": "tcp",
            "ctl_started": None,
            "ctl_ended": None,
            "x": None,
            "y": None,
            "z": None,
            "yaw": None,
        },
    ]


def test_the_end_of_a_run_records_its_columns_on_its_run_only(journal: Journal) -> None:
    a, b = start(journal), start(journal)
    t = time.time()
    journal.end_run(b, Outcome.DONE, None, {"segments": 3, "skew_ms_p99": 1.5})
    journal.end_run(a, Outcome.ABORTED, "stopped", {})
    ra, rb = journal.run(a), journal.run(b)
    assert rb.outcome is Outcome.DONE and rb.fault is None
    assert rb.metrics == {"segments": 3, "skew_ms_p99": 1.5}
    assert rb.ended_at is not None and t <= rb.ended_at <= time.time()
    assert ra.outcome is Outcome.ABORTED and ra.fault == "stopped" and ra.metrics is None
    (raw,) = rows(journal, "SELECT metrics FROM runs WHERE id = ?", a)
    assert raw["metrics"] is None


def test_unfinished_runs_are_the_running_ones_oldest_first(journal: Journal) -> None:
    ids = [start(journal) for _ in range(4)]
    journal.end_run(ids[1], Outcome.DONE, None, None)
    assert [r.id for r in journal.unfinished()] == [ids[0], ids[2], ids[3]]
    assert all(r.outcome is Outcome.RUNNING for r in journal.unfinished())


def test_runs_are_newest_first_up_to_the_limit(journal: Journal) -> None:
    ids = [start(journal) for _ in range(60)]
    assert [r.id for r in journal.runs()] == ids[::-1][:50]
    assert [r.id for r in journal.runs(limit=3)] == ids[::-1][:3]


def test_an_unknown_run_names_the_id_and_the_file(journal: Journal) -> None:
    with pytest.raises(JournalError) as info:
        journal.run(12)
    assert str(info.value) == f"no run 12 in {journal.path}"
    assert not isinstance(info.value, JournalFailed)


def test_segments_read_back_in_order_of_their_number(journal: Journal) -> None:
    rid, other = start(journal), start(journal)
    for k in (3, 1, 2):
        journal.released(rid, k)
    journal.released(other, 7)
    got = journal.segments(rid)
    assert [s["segment"] for s in got] == [1, 2, 3]
    assert set(got[0]) == {
        "segment",
        "released_at",
        "completed_at",
        "skew_ms",
        "strain_mm",
        "pause_ms",
    }


def test_the_last_completed_segment_is_each_robots_highest(journal: Journal) -> None:
    rid, other = start(journal), start(journal)
    for k, robot in ((3, "r1"), (1, "r1"), (2, "r2")):
        journal.robot_done(rid, k, robot, None, None)
    journal.robot_done(other, 9, "r1", None, None)
    assert journal.last_completed(rid) == {"r1": 3, "r2": 2}
    assert journal.last_completed(start(journal)) == {}


def test_executions_of_a_chain_are_in_segment_order_and_only_the_chain(journal: Journal) -> None:
    first = start(journal)
    journal.robot_done(first, 2, "r1", None, None)
    journal.robot_done(first, 1, "r2", None, None)
    unrelated = start(journal)
    # its pose's x is its own run id: a query that compared run_id with a column by
    # mistake (x) would take this row in
    journal.robot_done(unrelated, 1, "r9", None, (float(unrelated), 0.0, 0.0, 0.0))
    second = start(journal, first_segment=3, resumed_from=first)
    journal.robot_done(second, 3, "r1", None, None)
    third = start(journal, first_segment=4, resumed_from=second)
    assert [r.id for r in journal.chain(third)] == [third, second, first]
    assert journal.executions(third) == [(1, "r2"), (2, "r1"), (3, "r1")]
    assert journal.executions(first) == [(1, "r2"), (2, "r1")]


def test_executions_are_ordered_by_segment_then_robot_whichever_run_holds_them(
    journal: Journal,
) -> None:
    """A newer run of the chain holding a lower segment (a resume from inside it), and
    each segment's robots recorded in reverse: the order is the segment's, then the
    robot's, never the order of the rows."""
    first = start(journal)
    journal.robot_done(first, 2, "r2", None, None)
    journal.robot_done(first, 2, "r1", None, None)
    second = start(journal, first_segment=1, resumed_from=first)
    journal.robot_done(second, 1, "r2", None, None)
    journal.robot_done(second, 1, "r1", None, None)
    assert journal.executions(second) == [(1, "r1"), (1, "r2"), (2, "r1"), (2, "r2")]


def test_a_resumed_run_must_resume_a_run_that_exists(journal: Journal) -> None:
    with pytest.raises(JournalFailed, match="FOREIGN KEY constraint"):
        start(journal, resumed_from=999)


def test_as_json_leaves_out_both_files_unless_asked(journal: Journal) -> None:
    row = journal.run(start(journal))
    short, full = row.as_json(), row.as_json(full=True)
    assert set(full) - set(short) == {"move_file", "cell_file"}
    assert full["move_file"] == "move" and full["cell_file"] == "cell"


def test_the_journal_is_durable_on_a_crash_of_the_process(journal: Journal) -> None:
    assert journal._db.execute("PRAGMA synchronous").fetchone()[0] == 1  # NORMAL
    with sqlite3.connect(journal.path) as db:  # WAL is a property of the file
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert journal._db.isolation_level is None  # each write its own transaction


def test_a_journal_that_cannot_be_opened_names_the_file_and_the_step(tmp_path: Path) -> None:
    bad = tmp_path / "journal.sqlite3"
    bad.write_bytes(b"this is not a database, it is a text file" * 20)
    with pytest.raises(JournalFailed) as info:
        Journal(bad)
    assert str(info.value).startswith(f"the journal {bad} failed (open): ")


def test_a_write_that_fails_names_what_it_was_doing(journal: Journal) -> None:
    rid = start(journal)
    journal.released(rid, 1)
    with pytest.raises(JournalFailed) as info:
        journal.released(rid, 1)
    assert str(info.value).startswith(f"the journal {journal.path} failed (released): ")


def test_the_state_directory_comes_from_the_environment_in_order(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("CELLSYNC_STATE_DIR", "/srv/a:/srv/b")
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/cellsync:/var/lib/other")
    assert default_state_dir() == Path("/srv/a")
    monkeypatch.setenv("CELLSYNC_STATE_DIR", "")
    assert default_state_dir() == Path("/var/lib/cellsync")
    monkeypatch.delenv("CELLSYNC_STATE_DIR")
    monkeypatch.delenv("STATE_DIRECTORY")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert default_state_dir() == tmp_path / ".local" / "state" / "cellsync"
    monkeypatch.setenv("CELLSYNC_STATE_DIR", str(tmp_path / "s"))
    j = Journal.in_dir()
    try:
        assert j.path == tmp_path / "s" / "journal.sqlite3"
    finally:
        j.close()
    j = Journal.in_dir(tmp_path / "given")
    try:
        assert j.path == tmp_path / "given" / "journal.sqlite3" and j.path.exists()
    finally:
        j.close()


def test_the_user_falls_back_to_the_uid(monkeypatch: pytest.MonkeyPatch) -> None:
    def nobody() -> str:
        raise KeyError("no such user")

    monkeypatch.setattr(journal_module.getpass, "getuser", nobody)
    assert journal_module._who() == f"uid {os.getuid()}"


DROP = {
    "runs": ("robot_segments", "segments", "runs"),
    "segments": ("robot_segments", "segments"),
    "robot_segments": ("robot_segments",),
}


@pytest.mark.parametrize(
    ("what", "tables", "call"),
    [
        ("start run", "runs", lambda j, r: start(j)),
        ("set controller run", "runs", lambda j, r: j.set_controller_run(r, 3)),
        ("end run", "runs", lambda j, r: j.end_run(r, Outcome.DONE, None, None)),
        ("unfinished", "runs", lambda j, r: j.unfinished()),
        ("runs", "runs", lambda j, r: j.runs()),
        ("run", "runs", lambda j, r: j.run(r)),
        ("released", "segments", lambda j, r: j.released(r, 1)),
        ("completed", "segments", lambda j, r: j.completed(r, 1, None, [])),
        ("segments", "segments", lambda j, r: j.segments(r)),
        ("robot done", "robot_segments", lambda j, r: j.robot_done(r, 1, "r1", None, None)),
        ("last completed", "robot_segments", lambda j, r: j.last_completed(r)),
        ("executions", "robot_segments", lambda j, r: j.executions(r)),
    ],
)
def test_each_failing_step_names_itself(
    journal: Journal, what: str, tables: str, call: object
) -> None:
    """The table a step needs is gone (dropped by another connection): the failure names
    the journal, the step, and SQLite's reason."""
    rid = start(journal)
    with sqlite3.connect(journal.path) as db:
        for table in DROP[tables]:
            db.execute(f"DROP TABLE {table}")
    with pytest.raises(JournalFailed) as info:
        call(journal, rid)  # type: ignore[operator]
    assert str(info.value).startswith(f"the journal {journal.path} failed ({what}): ")
    assert "no such table" in str(info.value)


def test_a_journal_closes_from_a_worker_thread_with_every_row_kept(journal: Journal) -> None:
    """The daemon closes a run's journal off the event loop (the close checkpoints the log
    and syncs the disk): closed from another thread, nothing it committed is lost, and a
    use after the close fails naming the step."""
    import threading

    rid = start(journal)
    got: list[BaseException] = []

    def close() -> None:
        try:
            journal.close()
        except BaseException as exc:  # noqa: BLE001  # handed to the test's thread
            got.append(exc)

    t = threading.Thread(target=close)
    t.start()
    t.join()
    assert got == []
    assert [r["id"] for r in rows(journal, "SELECT id FROM runs")] == [rid]
    with pytest.raises(JournalFailed, match=r"failed \(runs\): "):
        journal.runs()


def test_the_journal_makes_its_directories(tmp_path: Path) -> None:
    j = Journal(tmp_path / "a" / "b" / "journal.sqlite3")
    try:
        assert j.path.exists()
    finally:
        j.close()


def test_a_transaction_commits_its_writes_at_once_or_none(journal: Journal) -> None:
    rid = start(journal)
    journal.released(rid, 1)
    journal.released(rid, 2)
    done = [RobotDone("r1", 1.0, DoneVia.TCP, 1.0, 2.0, POSE)]
    with journal.transaction():
        journal.completed(rid, 1, 0.5, done)
        other = sqlite3.connect(journal.path)  # another reader sees nothing yet
        assert other.execute("SELECT COUNT(*) FROM robot_segments").fetchone() == (0,)
        journal.completed(rid, 2, 0.5, done)
    assert other.execute("SELECT COUNT(*) FROM robot_segments").fetchone() == (2,)
    journal.released(rid, 3)

    def interrupted() -> None:
        with journal.transaction():
            journal.completed(rid, 3, 0.5, done)
            journal.released(rid, 4)
            raise RuntimeError("between two writes")

    with pytest.raises(RuntimeError):
        interrupted()
    assert other.execute("SELECT completed_at FROM segments WHERE segment = 3").fetchone() == (
        None,
    )
    assert other.execute("SELECT COUNT(*) FROM segments WHERE segment = 4").fetchone() == (0,)
    with journal.transaction():  # releases too: one commit for a block's
        journal.released(rid, 4)
        journal.released(rid, 5)
        assert other.execute("SELECT COUNT(*) FROM segments").fetchone() == (3,)
    assert other.execute("SELECT COUNT(*) FROM segments").fetchone() == (5,)
    other.close()


def test_a_journal_from_before_the_strain_columns_gains_them(tmp_path: Path) -> None:
    path = tmp_path / "old.sqlite3"
    with sqlite3.connect(path) as db:
        db.executescript(
            SCHEMA.replace(
                "    strain_mm REAL,                  -- the grasps' worst distance error during it\n"
                "    pause_ms REAL,                   -- its release waited this long for a slow link\n",
                "",
            )
        )
        assert "strain_mm" not in {r[1] for r in db.execute("PRAGMA table_info(segments)")}
    j = Journal(path)
    try:
        rid = start(j)
        j.released(rid, 1)
        j.completed(rid, 1, 0.5, [], 0.01, 0.0)
        assert j.segments(rid)[0]["strain_mm"] == 0.01
    finally:
        j.close()
