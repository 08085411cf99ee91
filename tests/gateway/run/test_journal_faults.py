"""A journal that cannot be written never wedges the cell and never mislabels a run: each
case with its own test (a run refused by a damaged journal gives the privilege back; the
daemon checks its state directory before READY=1; a disk that fills mid-run holds the
robots and says so; `cellsync runs` on a damaged journal answers without a traceback)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gateway.run.carry.lockstep import Lockstep
from gateway.run.errors import CarryFault
from tests.gateway.conftest import Served
from tests.gateway.run.test_carry import CELL_TEXT, MOVE, Rig, rig  # noqa: F401  (the rig fixture)
from tests.support import cellsync, cellsync_async

GARBAGE = b"this is not an SQLite database, whatever its name says\n" * 20


async def test_a_run_refused_by_a_damaged_journal_gives_the_privilege_back(served: Served) -> None:
    await served.datagram()
    (served.state / "journal.sqlite3").write_bytes(GARBAGE)  # damaged while the daemon runs
    for wal in served.state.glob("journal.sqlite3-*"):
        wal.unlink()
    run = await cellsync_async(
        "run",
        "carry",
        "gateway/config/examples/demo-carry.toml",
        "--json",
        "--runtime-dir",
        str(served.runtime),
    )
    assert run.returncode == 1, run.stdout + run.stderr
    assert "is not a database" in json.loads(run.stdout)["error"]
    st = json.loads(
        (await cellsync_async("status", "--json", "--runtime-dir", str(served.runtime))).stdout
    )
    assert st["privilege"] is None and st["run"] is None  # nothing holds the cell
    jog = await cellsync_async(
        "jog", "r1", "--joint", "4", "1", "--json", "--runtime-dir", str(served.runtime)
    )
    assert jog.returncode == 0, jog.stdout + jog.stderr


@pytest.mark.parametrize("damage", ["a file", "not a database"])
def test_the_daemon_refuses_to_start_on_a_state_directory_it_cannot_journal_in(
    tmp_path: Path, damage: str
) -> None:
    state = tmp_path / "state"
    if damage == "a file":
        state.write_text("a file where the directory should be")
    else:
        state.mkdir()
        (state / "journal.sqlite3").write_bytes(GARBAGE)
    out = cellsync(
        "serve",
        "--config",
        "gateway/config/examples/sim-cell.toml",
        "--state-dir",
        str(state),
        "--runtime-dir",
        str(tmp_path / "run"),
        timeout=30,
    )
    assert out.returncode == 2, out.stderr
    assert str(state) in out.stderr and "Traceback" not in out.stderr
    assert ("cannot be written" if damage == "a file" else "is not a database") in out.stderr


async def test_a_disk_that_fills_mid_run_holds_the_robots_and_says_so(rig: Rig) -> None:  # noqa: F811
    carry = rig.carry()

    def fill_the_disk(unit: int, engine: Lockstep) -> None:
        if unit == 3:  # the journal may not grow by one page from here: SQLITE_FULL
            db = rig.journal._db
            db.execute(f"PRAGMA max_page_count = {db.execute('PRAGMA page_count').fetchone()[0]}")

    carry.before_unit = fill_the_disk
    with pytest.raises(
        CarryFault, match="database or disk is full: no robot is released again"
    ) as exc:
        await carry.run(MOVE)  # fails once a write needs a new page
    await rig.held()
    done = rig.completed()
    released = [s["segment"] for s in rig.journal.segments(exc.value.run_id)]
    # no robot ran a segment whose release the journal did not keep; they end together
    assert 3 <= max(done.values()) <= max(released) and max(done.values()) - min(done.values()) <= 1
    assert rig.journal.run(exc.value.run_id).outcome == "running"  # its end could not be kept


def test_runs_on_a_damaged_journal_says_so_without_a_traceback(tmp_path: Path) -> None:
    (tmp_path / "journal.sqlite3").write_bytes(GARBAGE)
    out = cellsync("runs", "--state-dir", str(tmp_path), "--json")
    assert out.returncode == 1 and "Traceback" not in out.stderr
    said = json.loads(out.stdout)  # with --json, the error is JSON too
    assert said["ok"] is False and "is not a database" in said["error"]
    shown = cellsync("runs", "show", "1", "--state-dir", str(tmp_path))
    assert shown.returncode == 1 and "Traceback" not in shown.stderr
    assert "is not a database" in shown.stderr
