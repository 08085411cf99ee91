"""The run journal: SQLite (standard library) in WAL mode, in the state directory.

What it records, and when (each step is one transaction, so a kill -9 at any instant
leaves the journal as it was after the last completed step):

- a run, before anything moves: the move file and cell file as they were (their hashes
  too), who started it, the mode, the plan's segment count and minimum duration;
- each segment *before* its go line is written (released_at), then, once every robot has
  finished it, when each robot's done was seen, how, the controller's own start and end
  times and reported pose: so after a crash the journal says which segments may have run
  (released) and which each robot is known to have completed;
- the run's end: outcome (done, fault, aborted), the fault, the metrics.

Segment numbers are the plan's (a resumed run continues the numbering of the run it
resumes), so "no segment executed twice" is a property of the table.
"""

from __future__ import annotations

import contextlib
import datetime
import getpass
import hashlib
import json
import os
import sqlite3
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from gateway.run.vocabulary import CarryMode, DoneVia, Metrics, Outcome, RunKind
from protocol.errors import CellsyncError

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY,
    kind TEXT NOT NULL,              -- carry | workspace
    mode TEXT NOT NULL,              -- lockstep | timed
    plan_hash TEXT NOT NULL,
    config_hash TEXT NOT NULL,
    move_file TEXT NOT NULL,         -- the text, as planned
    cell_file TEXT NOT NULL,
    started_by TEXT NOT NULL,
    started_at REAL NOT NULL,
    ended_at REAL,
    outcome TEXT NOT NULL DEFAULT 'running',   -- running | done | fault | aborted
    fault TEXT,
    segments INTEGER NOT NULL,       -- segments of the whole plan
    first_segment INTEGER NOT NULL,  -- 1, or where a resumed run starts
    resumed_from INTEGER REFERENCES runs(id),
    controller_run INTEGER NOT NULL, -- the run id the controllers were given
    min_total_s REAL NOT NULL,
    hints TEXT NOT NULL DEFAULT '{}', -- carry: each robot's joint 4 at the start (replans
                                     -- exactly); workspace: the task segment each robot's
                                     -- path of this run starts after (RunRow.offset)
    metrics TEXT,
    source TEXT                      -- the move or task file's name, as its user gave it
);
CREATE TABLE IF NOT EXISTS segments (
    run_id INTEGER NOT NULL REFERENCES runs(id),
    segment INTEGER NOT NULL,
    released_at REAL NOT NULL,
    completed_at REAL,
    skew_ms REAL,
    strain_mm REAL,                  -- the grasps' worst distance error during it
    pause_ms REAL,                   -- its release waited this long for a slow link
    PRIMARY KEY (run_id, segment)
);
CREATE TABLE IF NOT EXISTS robot_segments (
    run_id INTEGER NOT NULL REFERENCES runs(id),
    segment INTEGER NOT NULL,
    robot TEXT NOT NULL,
    done_at REAL,
    via TEXT,
    ctl_started REAL,
    ctl_ended REAL,
    x REAL, y REAL, z REAL, yaw REAL,
    PRIMARY KEY (run_id, segment, robot)
);
CREATE TABLE IF NOT EXISTS grants (  -- workspace runs: who held what (PROTOCOL.md 11)
    run_id INTEGER NOT NULL REFERENCES runs(id),
    robot TEXT NOT NULL,
    at REAL NOT NULL,
    what TEXT NOT NULL,              -- limit (to segment) | retreat (to point) | back (at point)
    segment INTEGER NOT NULL
);
"""


class JournalError(CellsyncError):
    """The journal does not hold what was asked for (no such run)."""


class JournalFailed(JournalError):
    """The journal could not be opened, read or written (a damaged file, a full disk, a
    directory that cannot be written): the text names the journal and SQLite's reason."""


def default_state_dir() -> Path:
    """$STATE_DIRECTORY (systemd's StateDirectory), $CELLSYNC_STATE_DIR, or ~/.local/state."""
    for var in ("CELLSYNC_STATE_DIR", "STATE_DIRECTORY"):
        if os.environ.get(var):
            return Path(os.environ[var].split(":")[0])
    return Path.home() / ".local" / "state" / "cellsync"


def digest(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


@dataclass(frozen=True)
class RunRow:
    id: int
    kind: RunKind
    mode: CarryMode
    plan_hash: str
    config_hash: str
    move_file: str
    cell_file: str
    started_by: str
    started_at: float
    ended_at: float | None
    outcome: Outcome
    fault: str | None
    segments: int
    first_segment: int
    resumed_from: int | None
    controller_run: int
    min_total_s: float
    hints: dict[str, float]
    metrics: Metrics | None
    source: str | None = None  # the move or task file's name (None: not known)

    def offset(self, robot: str) -> int:
        """The task or plan segment before this run's segment 1 for ``robot``: what its
        controller counts plus this is the segment in the plan's own numbering (a resumed
        workspace run starts each robot where it stood, so each has its own)."""
        if self.kind is RunKind.WORKSPACE:
            return int(self.hints.get(robot, 0))
        return self.first_segment - 1

    def as_json(self, full: bool = False) -> dict[str, object]:
        out = {k: v for k, v in vars(self).items() if full or k not in ("move_file", "cell_file")}
        for key in ("started_at", "ended_at"):  # beside the epoch: the instant, readable
            when = getattr(self, key)
            out[key.replace("_at", "")] = None if when is None else _iso(when)
        return out


class RobotDone(NamedTuple):
    """One robot's completion of a segment, as the engine saw it."""

    robot: str
    done_at: float | None  # the gateway's clock when the done was first seen
    via: DoneVia | None
    ctl_started: float | None  # the controller's own clock
    ctl_ended: float | None
    pose: tuple[float, float, float, float] | None  # as the controller reported it


class Journal:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._open()

    def _open(self) -> None:
        with self._failing("open"):
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # One connection, used from one thread at a time: the event loop's, and a
            # worker's for the close (its checkpoint syncs the disk; the daemon's runs close
            # theirs off the loop, once nothing else uses them).
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            # NORMAL in WAL mode: a committed transaction survives a crash of the process
            # (kill -9); only a power loss can lose the last ones, never consistency.
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._db.executescript(SCHEMA)
            # Columns added since the first schema: a journal written before them gains
            # them (empty for its old rows).
            have = {row[1] for row in self._db.execute("PRAGMA table_info(segments)")}
            for column in ("strain_mm", "pause_ms"):
                if column not in have:
                    self._db.execute(f"ALTER TABLE segments ADD COLUMN {column} REAL")
            if "source" not in {row[1] for row in self._db.execute("PRAGMA table_info(runs)")}:
                self._db.execute("ALTER TABLE runs ADD COLUMN source TEXT")

    @classmethod
    def in_dir(cls, state_dir: str | Path | None = None) -> Journal:
        return cls(Path(state_dir or default_state_dir()) / "journal.sqlite3")

    def close(self) -> None:
        with self._failing("close"):
            self._db.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: object) -> None:
        """Closed on leaving the block; a failing close does not hide the block's own
        error (that one is the cause)."""
        if exc[0] is None:
            self.close()
        else:
            with contextlib.suppress(JournalFailed):
                self.close()

    @contextlib.contextmanager
    def _failing(self, what: str) -> Iterator[None]:
        """SQLite's and the file system's errors as JournalFailed, naming the journal and
        what it was doing. (A context, not a decorator: each method's own code stays
        plain, which is what the mutation tests can change.)"""
        try:
            yield
        except (sqlite3.Error, OSError) as exc:
            raise JournalFailed(f"the journal {self.path} failed ({what}): {exc}") from exc

    @contextlib.contextmanager
    def _rolled_back_on_error(self, own: bool) -> Iterator[None]:
        try:
            yield
        except BaseException:
            if own and self._db.in_transaction:
                with contextlib.suppress(sqlite3.Error):
                    self._db.execute("ROLLBACK")
            raise

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        """Several writes as one transaction: one commit (a TIMED block's segments)."""
        with self._failing("transaction"):
            self._db.execute("BEGIN")
        try:
            yield
        except BaseException:
            if self._db.in_transaction:
                with contextlib.suppress(sqlite3.Error):
                    self._db.execute("ROLLBACK")
            raise
        with self._failing("commit"):
            self._db.execute("COMMIT")

    def _tx(self, sql: str, args: tuple[object, ...]) -> sqlite3.Cursor:
        if self._db.in_transaction:  # part of the caller's (transaction())
            return self._db.execute(sql, args)
        with self._db:  # one transaction
            return self._db.execute(sql, args)

    # ---------------------------------------------------------------- writing

    def start_run(
        self,
        *,
        mode: CarryMode,
        move_file: str,
        cell_file: str,
        segments: int,
        first_segment: int,
        controller_run: int,
        min_total_s: float,
        hints: dict[str, float],
        resumed_from: int | None = None,
        started_by: str | None = None,
        kind: RunKind = RunKind.CARRY,
        source: str | None = None,
    ) -> int:
        with self._failing("start run"):
            cur = self._tx(
                "INSERT INTO runs (kind, mode, plan_hash, config_hash, move_file, cell_file, "
                "started_by, started_at, segments, first_segment, resumed_from, controller_run, "
                "min_total_s, hints, source) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    kind,
                    mode,
                    digest(move_file),
                    digest(cell_file),
                    move_file,
                    cell_file,
                    started_by or _who(),
                    time.time(),
                    segments,
                    first_segment,
                    resumed_from,
                    controller_run,
                    min_total_s,
                    json.dumps(hints),
                    source,
                ),
            )
            assert cur.lastrowid is not None
            return cur.lastrowid

    def set_controller_run(self, run_id: int, controller_run: int) -> None:
        with self._failing("set controller run"):
            self._tx("UPDATE runs SET controller_run = ? WHERE id = ?", (controller_run, run_id))

    def released(self, run_id: int, segment: int) -> None:
        with self._failing("released"):
            self._tx(
                "INSERT INTO segments (run_id, segment, released_at) VALUES (?, ?, ?)",
                (run_id, segment, time.time()),
            )

    def completed(
        self,
        run_id: int,
        segment: int,
        skew_ms: float | None,
        robots: list[RobotDone],
        strain_mm: float | None = None,
        pause_ms: float | None = None,
    ) -> None:
        """Segment done on every robot: its row and every robot's, in one transaction
        (the caller's, when it has one open)."""
        own = not self._db.in_transaction
        with self._failing("completed"), self._rolled_back_on_error(own):
            if own:
                self._db.execute("BEGIN")
            self._db.execute(
                "UPDATE segments SET completed_at = ?, skew_ms = ?, strain_mm = ?, pause_ms = ? "
                "WHERE run_id = ? AND segment = ?",
                (time.time(), skew_ms, strain_mm, pause_ms, run_id, segment),
            )
            self._db.executemany(
                "INSERT INTO robot_segments (run_id, segment, robot, done_at, via, ctl_started, "
                "ctl_ended, x, y, z, yaw) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    (run_id, segment, r, at, via, t0, t1, *(pose or (None,) * 4))
                    for r, at, via, t0, t1, pose in robots
                ],
            )
            if own:
                self._db.execute("COMMIT")

    def robot_done(
        self,
        run_id: int,
        segment: int,
        robot: str,
        ctl: tuple[float, float] | None,
        pose: tuple[float, float, float, float] | None,
        via: DoneVia = DoneVia.TCP,
    ) -> None:
        """One robot finished a segment the others did not (recorded at a fault), or was
        found at a segment's end when a run resumed (via 'found at resume')."""
        with self._failing("robot done"):
            t0, t1 = ctl if ctl else (None, None)
            self._tx(
                "INSERT OR IGNORE INTO robot_segments (run_id, segment, robot, via, ctl_started, "
                "ctl_ended, x, y, z, yaw) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (run_id, segment, robot, via, t0, t1, *(pose or (None,) * 4)),
            )

    def grant(self, run_id: int, robot: str, what: str, segment: int) -> None:
        """A workspace run's grant, as sent (limit, retreat) or as reported (back)."""
        with self._failing("grant"):
            self._tx(
                "INSERT INTO grants (run_id, robot, at, what, segment) VALUES (?, ?, ?, ?, ?)",
                (run_id, robot, time.time(), what, segment),
            )

    def grants(self, run_id: int) -> list[tuple[str, str, int]]:
        """(robot, what, segment) of a workspace run's grants, in order."""
        with self._failing("grants"):
            cur = self._db.execute(
                "SELECT robot, what, segment FROM grants WHERE run_id = ? ORDER BY rowid", (run_id,)
            )
            return [(str(r), str(w), int(k)) for r, w, k in cur.fetchall()]

    def end_run(
        self, run_id: int, outcome: Outcome, fault: str | None, metrics: Metrics | None
    ) -> None:
        with self._failing("end run"):
            self._tx(
                "UPDATE runs SET ended_at = ?, outcome = ?, fault = ?, metrics = ? WHERE id = ?",
                (time.time(), outcome, fault, json.dumps(metrics) if metrics else None, run_id),
            )

    # ---------------------------------------------------------------- reading

    def unfinished(self) -> list[RunRow]:
        """Runs that never ended (the gateway died during them), oldest first."""
        with self._failing("unfinished"):
            cur = self._db.execute(
                "SELECT * FROM runs WHERE outcome = ? ORDER BY id", (Outcome.RUNNING,)
            )
            return [self._row(r, cur) for r in cur.fetchall()]

    def runs(self, limit: int = 50) -> list[RunRow]:
        with self._failing("runs"):
            cur = self._db.execute("SELECT * FROM runs ORDER BY id DESC LIMIT ?", (limit,))
            return [self._row(r, cur) for r in cur.fetchall()]

    def latest(self, kind: RunKind) -> RunRow | None:
        """The latest run of this kind (its files included), or None."""
        with self._failing("latest"):
            cur = self._db.execute(
                "SELECT * FROM runs WHERE kind = ? ORDER BY id DESC LIMIT 1", (kind,)
            )
            row = cur.fetchone()
            return None if row is None else self._row(row, cur)

    def run(self, run_id: int) -> RunRow:
        with self._failing("run"):
            cur = self._db.execute("SELECT * FROM runs WHERE id = ?", (run_id,))
            row = cur.fetchone()
            if row is None:
                raise JournalError(f"no run {run_id} in {self.path}")
            return self._row(row, cur)

    def segments(self, run_id: int) -> list[dict[str, float | None]]:
        with self._failing("segments"):
            cur = self._db.execute(
                "SELECT segment, released_at, completed_at, skew_ms, strain_mm, pause_ms "
                "FROM segments WHERE run_id = ? ORDER BY segment",
                (run_id,),
            )
            keys = ("segment", "released_at", "completed_at", "skew_ms", "strain_mm", "pause_ms")
            return [dict(zip(keys, r, strict=True)) for r in cur]

    def robot_segments(self, run_id: int) -> list[dict[str, Any]]:
        """Every robot's row of every segment of a run, in segment order."""
        with self._failing("robot segments"):
            cur = self._db.execute(
                "SELECT segment, robot, done_at, via, ctl_started, ctl_ended FROM robot_segments "
                "WHERE run_id = ? ORDER BY segment, robot",
                (run_id,),
            )
            keys = ("segment", "robot", "done_at", "via", "ctl_started", "ctl_ended")
            return [dict(zip(keys, r, strict=True)) for r in cur]

    def last_completed(self, run_id: int) -> dict[str, int]:
        """Per robot, the last segment the journal knows it completed (0: none)."""
        with self._failing("last completed"):
            cur = self._db.execute(
                "SELECT robot, MAX(segment) FROM robot_segments WHERE run_id = ? GROUP BY robot",
                (run_id,),
            )
            return {robot: int(seg) for robot, seg in cur}

    def chain(self, run_id: int) -> Iterator[RunRow]:
        """The run and the runs it resumed, newest first."""
        row: RunRow | None = self.run(run_id)
        while row is not None:
            yield row
            row = self.run(row.resumed_from) if row.resumed_from else None

    def executions(self, run_id: int) -> list[tuple[int, str]]:
        """(segment, robot) for every recorded completion of the run's whole chain."""
        with self._failing("executions"):
            ids = [r.id for r in self.chain(run_id)]
            marks = ",".join("?" * len(ids))
            cur = self._db.execute(
                f"SELECT segment, robot FROM robot_segments WHERE run_id IN ({marks}) "
                "ORDER BY segment, robot",
                ids,
            )
            return [(int(s), str(r)) for s, r in cur]

    @staticmethod
    def _row(row: tuple[Any, ...], cur: sqlite3.Cursor) -> RunRow:  # SQLite's values: typed here
        names = [d[0] for d in cur.description]
        data = dict(zip(names, row, strict=True))
        data["metrics"] = json.loads(data["metrics"]) if data["metrics"] else None
        data["hints"] = json.loads(data["hints"])
        data["mode"], data["outcome"] = CarryMode(data["mode"]), Outcome(data["outcome"])
        data["kind"] = RunKind(data["kind"])
        return RunRow(**data)


def _iso(epoch: float) -> str:
    return datetime.datetime.fromtimestamp(epoch, datetime.UTC).isoformat(timespec="seconds")


def _who() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return f"uid {os.getuid()}"
