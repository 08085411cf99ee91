"""Recovery without a daemon: `cellsync stop` and `cellsync reset` act on the cell file's
controllers directly when no daemon runs, as a standalone `run resume` needs them to."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from gateway.config import sim_text_with_ports
from gateway.run.cell import Cell
from gateway.simcell.wiring import SimulatedCell
from protocol.messages import ErrorCode, StateFlag
from tests.support import cellsync_async, sim_config

# The commands run as subprocesses: real time, real sockets.
pytestmark = pytest.mark.realtime


@pytest.fixture
async def cell(tmp_path: Path) -> AsyncIterator[tuple[SimulatedCell, list[str]]]:
    async with SimulatedCell(sim_config(scan_s=0.0), ephemeral=True) as sim:
        path = tmp_path / "cell.toml"
        path.write_text(sim_text_with_ports(sim.config()))
        # no daemon: its runtime directory does not exist
        yield sim, ["--config", str(path), "--runtime-dir", str(tmp_path / "no-daemon"), "--json"]


async def test_reset_without_a_daemon_clears_latched_faults(
    cell: tuple[SimulatedCell, list[str]],
) -> None:
    sim, args = cell
    for ctl in sim.controllers.controllers:  # an e-stop, opened and closed: faults latched
        ctl.set_estop(True)
        ctl.set_estop(False)
    for ctl in sim.controllers.controllers:  # latched by the program within a cycle
        await ctl.wait_until(lambda c=ctl: c.program.fault != ErrorCode.NONE, timeout=2)
    async with Cell(sim.config()) as links:
        flags = [(await lk.get_state()).state_flags for lk in links.links.values()]
    assert all(f & StateFlag.FAULT for f in flags)
    out = await cellsync_async("reset", *args)
    assert out.returncode == 0, out.stdout + out.stderr
    assert json.loads(out.stdout) == {"reset": ["r1", "r2"], "refused": {}}
    async with Cell(sim.config()) as links:
        flags = [(await lk.get_state()).state_flags for lk in links.links.values()]
    assert not any(f & StateFlag.FAULT for f in flags)


async def test_stop_without_a_daemon_stops_every_robot_it_can_reach(
    cell: tuple[SimulatedCell, list[str]],
) -> None:
    sim, args = cell
    out = await cellsync_async("stop", *args)
    assert out.returncode == 0, out.stdout + out.stderr
    assert json.loads(out.stdout) == {"stopped": ["r1", "r2"], "unreachable": []}
    # a controller serves one session: while another client holds r2's, r1 still stops
    async with Cell(sim.config()) as other:
        await other.links["r1"].close()
        out = await cellsync_async("stop", *args)
    assert json.loads(out.stdout) == {"stopped": ["r1"], "unreachable": ["r2"]}


async def test_a_robot_not_in_the_cell_file_is_bad_input(
    cell: tuple[SimulatedCell, list[str]],
) -> None:
    _, args = cell
    out = await cellsync_async("reset", "r9", *args)
    assert out.returncode == 2 and "r9" in json.loads(out.stdout)["error"]


async def test_status_without_a_daemon_asks_the_controllers_of_the_cell_file(
    cell: tuple[SimulatedCell, list[str]],
) -> None:
    sim, args = cell
    out = await cellsync_async("status", *args)
    assert out.returncode == 0, out.stdout + out.stderr
    st = json.loads(out.stdout)
    assert st["ready"] is True and st["privilege"] is None and st["run"] is None
    poses = {r["name"]: r["pose"] for r in st["robots"]}
    for name in ("r1", "r2"):
        assert poses[name] == pytest.approx(list(sim.controllers[name].arm.pose()), abs=1e-3)
    assert all(r["lines"] is not None and r["mode"] == "idle" for r in st["robots"])


async def test_without_a_cell_file_the_recovery_commands_still_need_the_daemon(
    cell: tuple[SimulatedCell, list[str]],
) -> None:
    _, args = cell
    no_config = [a for a in args if a != "--config" and not a.endswith("cell.toml")]
    for command in ("status", "stop", "reset"):
        out = await cellsync_async(command, *no_config)
        assert out.returncode == 3 and "not reachable" in json.loads(out.stdout)["error"]
