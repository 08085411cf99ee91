"""The daemon in process, on the virtual clock (every instant exact): the I/O module kept as
a link is (a module that missed its deadline is probed back, shown down with its cause
meanwhile, and the cell is ready again without a restart), and a run stopped at any
moment of its start (validation, planning, download, arming, starting) ends there."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import subprocess
import sys
import threading
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from gateway.config.packaged import DEMO_CARRY, example_text
from gateway.daemon.client import call, events
from gateway.daemon.service import Daemon
from gateway.errors import ApiError
from gateway.geometry.carry import movefile
from gateway.geometry.workspace import taskfile
from gateway.geometry.workspace.plan import plan_workspace
from gateway.run.carry import run as carry_mod
from gateway.run.journal import Journal
from gateway.simcell.wiring import SimulatedCell
from tests.gateway.workspace.arms import at_start
from tests.support import on_virtual_clock, sim_config

MOVE = example_text(DEMO_CARRY)
TASK = example_text("workspace.toml")


def _done(ctl: Any) -> int:
    """The segments the controller has counted done in its current run."""
    run = ctl.program.run
    return 0 if run is None else int(run.done_segment)


DEADLINE_S = 0.05  # a real module's deadline


@dataclass
class InProcess:
    sim: SimulatedCell
    daemon: Daemon
    runtime: Path
    state: Path

    async def status(self) -> dict[str, Any]:
        result: dict[str, Any] = await call(self.runtime, "status")
        return result

    async def run_ends(self) -> tuple[str, str | None]:
        """Once the daemon's run has ended: its outcome and fault, as journalled."""
        task = self.daemon.runs.task
        assert task is not None
        await asyncio.wait_for(asyncio.shield(task), 60)
        journal = Journal(self.state / "journal.sqlite3")
        try:
            row = journal.runs()[0]
        finally:
            journal.close()
        return row.outcome.value, row.fault


# Not named "served": that fixture (tests/gateway/conftest.py) is the daemon as a
# subprocess, and a test using it runs on real time.
@pytest.fixture
async def daemon_cell(tmp_path: Path, request: pytest.FixtureRequest) -> AsyncIterator[InProcess]:
    """The daemon on the simulated cell; param "workspace": the arms at the packaged
    workspace task's start (else where the demo's carry starts)."""
    assert on_virtual_clock(), "these tests assert instants of the virtual clock"
    cfg = sim_config(io_timeout_s=DEADLINE_S)
    if getattr(request, "param", "carry") == "workspace":
        cfg = at_start(cfg, plan_workspace(cfg, taskfile.loads(TASK)))
    async with SimulatedCell(cfg, ephemeral=True) as sim:
        live = sim.config()
        daemon = Daemon(live, tmp_path / "run", state_dir=tmp_path / "state")
        stop = asyncio.Event()
        task = asyncio.create_task(daemon.run(stop))
        try:
            await asyncio.wait_for(daemon.ready.wait(), 10)
            yield InProcess(sim, daemon, tmp_path / "run", tmp_path / "state")
        finally:
            stop.set()
            await task


async def test_a_module_that_missed_its_deadline_comes_back_and_the_cell_runs_again(
    daemon_cell: InProcess,
) -> None:
    module = daemon_cell.sim.module
    assert module is not None
    loop = asyncio.get_running_loop()
    module.delay = 0.2  # every answer held 200 ms, four times the module's deadline
    with pytest.raises(ApiError, match=r"segment 1: I/O module: .*: no answer from .* in 50 ms"):
        await call(daemon_cell.runtime, "run_carry", {"move": MOVE})  # faults at its first write
    outcome, fault = await daemon_cell.run_ends()
    assert outcome == "fault" and "I/O module" in (fault or ""), fault
    held_at = loop.time()
    st = await daemon_cell.status()
    assert st["io"]["state"] != "ready" and st["ready"] is False  # not ready while it is down
    assert "no answer" in (st["io"]["error"] or ""), st["io"]
    with pytest.raises(ApiError, match=r"not every link is up: r1 ready, r2 ready, io "):
        await call(daemon_cell.runtime, "run_carry", {"move": MOVE})  # refused, naming the module
    await asyncio.sleep(1.0 - (loop.time() - held_at))  # the module is slow for a second
    stream = events(daemon_cell.runtime)
    assert (await anext(stream))["event"] == "subscribed"
    module.delay = 0.0
    healthy = loop.time()
    async with asyncio.timeout(10):
        async for event in stream:  # the daemon's own word that the module is back
            if event.get("event") == "io" and event["state"] == "ready":
                break
    back_s = loop.time() - healthy
    # probed each IO_RETRY_S while down (within the backend's own backoff): back within 5 s
    assert back_s <= 5.0, back_s
    st = await daemon_cell.status()
    assert st["ready"] is True and "error" not in st["io"]
    await call(daemon_cell.runtime, "run_carry", {"move": MOVE})  # a new carry runs to its end
    assert await daemon_cell.run_ends() == ("done", None)


@pytest.mark.parametrize("after_ms", [0, 10, 50, 150, 400])
@pytest.mark.parametrize("daemon_cell", ["carry", "workspace", "resume"], indirect=True)
async def test_a_run_stopped_while_it_starts_ends_there_and_nothing_moves_after_the_answer(
    daemon_cell: InProcess, after_ms: int, request: pytest.FixtureRequest
) -> None:
    """`run stop` 0 to 400 ms after `run carry`, `run workspace` or `run resume` (of a carry
    stopped 1 s in): answered (never no_run), the run ends stopped (or never starts), and
    nothing moves after the answer but the segment a robot was in (a carry's robots finish
    it together)."""
    ctls = {c.name: c for c in daemon_cell.sim.controllers.controllers}
    kind = request.node.callspec.params["daemon_cell"]
    if kind == "workspace":
        asked = call(daemon_cell.runtime, "run_workspace", {"task": TASK})
    elif kind == "resume":
        first = (await call(daemon_cell.runtime, "run_carry", {"move": MOVE}))["run"]
        await asyncio.sleep(1.0)  # a second of the carry: then it is stopped
        await call(daemon_cell.runtime, "run_stop")
        assert await daemon_cell.run_ends() == ("stopped", "stopped by the operator")
        asked = call(daemon_cell.runtime, "run_resume", {"run": first})
    else:
        asked = call(daemon_cell.runtime, "run_carry", {"move": MOVE})
    started = asyncio.ensure_future(asked)
    await asyncio.sleep(after_ms / 1000)
    answer = await call(daemon_cell.runtime, "run_stop")
    assert answer["stopping"] is True
    at_answer = {n: c.arm.pose() for n, c in ctls.items()}
    done_at_answer = {n: _done(c) for n, c in ctls.items()}
    refused: ApiError | None = None
    try:
        reply = await started
    except ApiError as exc:
        refused = exc
    if refused is not None:  # stopped before it started: refused as stopped, nothing sent
        assert answer["started"] is False, answer
        assert refused.code.value == "fault", refused
        assert str(refused).startswith("stopped by the operator before the run started"), refused
        assert {n: c.arm.pose() for n, c in ctls.items()} == at_answer
        return
    assert reply["run"] >= 1  # it had reached its START: it releases nothing more
    outcome, fault = await daemon_cell.run_ends()
    assert outcome == "stopped" and fault == "stopped by the operator", (outcome, fault)
    for name, ctl in ctls.items():  # at most the segment it was in, then still
        assert _done(ctl) <= done_at_answer[name] + 1, name
        assert not ctl.arm.moving(), name


async def test_a_carrys_computations_run_off_the_event_loop(
    daemon_cell: InProcess, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The steps whose cost grows with the move (its parse, its plan, the cell-frame track
    the strain is computed on; hundreds of thousands of points in a long carry) run on a
    worker thread: on the loop they delayed every ping and link by tens of ms (bench daemon).
    Each is the real function, recorded as it runs."""
    loop_thread = threading.get_ident()
    threads: dict[str, set[int]] = {}

    def recorded(name: str, real: Callable[..., Any]) -> Callable[..., Any]:
        def spy(*args: Any, **kwargs: Any) -> Any:
            threads.setdefault(name, set()).add(threading.get_ident())
            return real(*args, **kwargs)

        return spy

    monkeypatch.setattr(carry_mod._Track, "of", recorded("track", carry_mod._Track.of))
    monkeypatch.setattr(carry_mod.Carry, "_plan", recorded("plan", carry_mod.Carry._plan))
    monkeypatch.setattr(movefile, "loads", recorded("parse", movefile.loads))
    await call(daemon_cell.runtime, "run_carry", {"move": MOVE})
    assert await daemon_cell.run_ends() == ("done", None)
    assert set(threads) == {"track", "plan", "parse"}, threads
    assert all(loop_thread not in ids for ids in threads.values()), threads


def test_the_daemon_imports_its_runs_before_it_is_ready() -> None:
    """A run's modules (planner, strain, workspace) imported by the first request cost the
    loop some 40 ms; the daemon's own import brings them in, before READY=1."""
    probe = (
        "import sys, gateway.daemon.service; "
        "print(' '.join(m for m in ('gateway.run.carry.run', 'gateway.run.workspace.run', "
        "'gateway.geometry.carry.planner', 'gateway.geometry.workspace.plan', "
        "'gateway.run.workspace.approach') if m not in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"imported only when a run is asked for: {out.stdout}"


@pytest.mark.parametrize("daemon_cell", ["carry", "workspace"], indirect=True)
async def test_the_operators_brake_during_a_run_is_journalled_as_a_stop(
    daemon_cell: InProcess, request: pytest.FixtureRequest
) -> None:
    """`cellsync stop` (STOP: every arm brakes mid-segment) during a run: the run ends
    stopped, saying the operator stopped it, not a fault of a robot that never finished
    its segment; every arm is still."""
    if request.node.callspec.params["daemon_cell"] == "workspace":
        await call(daemon_cell.runtime, "run_workspace", {"task": TASK})
    else:
        await call(daemon_cell.runtime, "run_carry", {"move": MOVE})
    await asyncio.sleep(1.0)  # a second into the run: the arms are moving
    ctls = daemon_cell.sim.controllers.controllers
    assert any(c.arm.moving() for c in ctls)
    braked = await call(daemon_cell.runtime, "stop")
    assert sorted(braked["stopped"]) == ["r1", "r2"]
    outcome, fault = await daemon_cell.run_ends()
    assert outcome == "stopped", (outcome, fault)
    assert fault is not None and fault.startswith("stopped (all motion) by the operator"), fault
    assert not any(c.arm.moving() for c in ctls)


@contextlib.asynccontextmanager
async def _serving(
    tmp_path: Path, **daemon: Any
) -> AsyncIterator[tuple[SimulatedCell, Daemon, Any]]:
    """The daemon, its [daemon] settings replaced by ``daemon``, on the simulated cell,
    once ready: the cell, the daemon and its config; stopped on the way out."""
    async with SimulatedCell(sim_config(io_timeout_s=DEADLINE_S), ephemeral=True) as sim:
        live = sim.config()
        live = dataclasses.replace(live, daemon=dataclasses.replace(live.daemon, **daemon))
        served = Daemon(live, tmp_path / "run", state_dir=tmp_path / "state")
        stop = asyncio.Event()
        task = asyncio.create_task(served.run(stop))
        try:
            await asyncio.wait_for(served.ready.wait(), 10)
            yield sim, served, live
        finally:
            stop.set()
            await task


async def test_a_prometheus_scrape_reads_the_cells_state_and_the_runs_figures(
    tmp_path: Path,
) -> None:
    """The daemon's metrics endpoint, read by prometheus_client's own parser after a carry
    through the daemon: the run counted by kind and outcome, its segments, its skew and
    strain histograms, and the cell's state read at the scrape."""
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    async with _serving(tmp_path, metrics=("127.0.0.1", 0)) as (_, daemon, _live):
        run_id = (await call(tmp_path / "run", "run_carry", {"move": MOVE}))["run"]
        assert daemon.runs.task is not None
        await asyncio.wait_for(asyncio.shield(daemon.runs.task), 60)
        url = f"http://127.0.0.1:{daemon.metrics_port}/metrics"

        loop = asyncio.get_running_loop()
        got: asyncio.Future[str] = loop.create_future()

        def scrape() -> None:  # as Prometheus does, from outside the daemon's loop
            try:
                with urllib.request.urlopen(url, timeout=10) as r:
                    loop.call_soon_threadsafe(got.set_result, r.read().decode())
            except OSError as exc:
                loop.call_soon_threadsafe(got.set_exception, exc)

        # A thread of its own, not asyncio.to_thread: the virtual clock stands still
        # while a to_thread job runs, and the scrape's status needs the cell's time.
        threading.Thread(target=scrape, daemon=True).start()
        text = await got  # (no timeout in loop time: the scrape takes real time)
    samples = {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }
    with Journal(tmp_path / "state" / "journal.sqlite3") as journal:
        row = journal.run(run_id)
        segments = len(journal.segments(run_id))
    assert row.outcome.value == "done"
    assert samples[("cellsync_runs_total", (("kind", "carry"), ("outcome", "done")))] == 1
    assert samples[("cellsync_segments_total", (("kind", "carry"),))] == row.segments
    assert samples[("cellsync_carry_skew_seconds_count", ())] == segments
    assert samples[("cellsync_carry_strain_mm_count", ())] == segments
    assert samples[("cellsync_status_up", ())] == 1
    assert samples[("cellsync_ready", ())] == 1
    assert samples[("cellsync_io_up", ())] == 1
    assert samples[("cellsync_run_in_progress", ())] == 0
    for robot in ("r1", "r2"):
        assert samples[("cellsync_link_state", (("robot", robot), ("state", "ready")))] == 1
        assert samples[("cellsync_link_state", (("robot", robot), ("state", "backoff")))] == 0


TOKEN = "opcua-operator-token-0123456789"


def _token_file(tmp_path: Path) -> str:
    path = tmp_path / "token"
    path.write_text(TOKEN + "\n")
    path.chmod(0o600)
    return str(path)


async def test_an_opc_ua_client_reads_the_cell_from_the_daemon(tmp_path: Path) -> None:
    """asyncua's own client, on the daemon's OPC UA server over the cell's network: the
    motion device system's readiness, each controller's link, each arm's pose and joints
    as the simulated arm stands, and nothing it may write or call: without opcua_stop no
    Stop method, and a login with the daemon's token is not even offered."""
    from asyncua import Client, ua

    where = {"opcua": ("127.0.0.1", 48400), "token_file": _token_file(tmp_path)}
    async with _serving(tmp_path, **where) as (sim, daemon, live):
        await daemon.opcua.refresh()  # every value as the daemon sees it now
        async with Client("opc.tcp://127.0.0.1:48400/cellsync/") as client:
            idx = await client.get_namespace_index("urn:cellsync")

            async def read(*path: str) -> object:
                node = await client.nodes.objects.get_child([f"{idx}:{p}" for p in path])
                return await node.read_value()

            system = ("DeviceSet", live.name)
            assert await read(*system, "Ready") is True
            for robot in ("r1", "r2"):
                ctl = sim.controllers[robot]
                assert await read(*system, "Controllers", robot, "LinkState") == "ready"
                pose = await read(*system, "MotionDevices", robot, "Pose")
                assert pose == pytest.approx(list(ctl.arm.pose()), abs=1e-3)
                joints = await read(*system, "MotionDevices", robot, "Joints")
                assert joints == pytest.approx(list(ctl.arm.joints()), abs=1e-3)
            arm = await read(*system, "MotionDevices", "r2", "ArmConfiguration")
            assert arm == "righty"
            assert await read(*system, "Run", "InProgress") is False
            node = await client.nodes.objects.get_child([f"{idx}:{p}" for p in (*system, "Ready")])
            with pytest.raises(ua.UaStatusCodeError):  # read-only
                await node.write_value(False)
            system_node = await node.get_parent()
            names = {(await n.read_browse_name()).Name for n in await system_node.get_children()}
            assert "Ready" in names and "Stop" not in names
            segment = asyncio.Event()  # the run's first segment done, as published
            daemon.api.listeners.append(
                lambda e: segment.set() if e.get("event") == "run.segment" else None
            )
            run_id = (await call(tmp_path / "run", "run_carry", {"move": MOVE}))["run"]
            await segment.wait()
            await daemon.opcua.refresh()
            assert await read(*system, "Run", "InProgress") is True
            assert await read(*system, "Run", "Id") == run_id
            assert await read(*system, "Run", "Segment") >= 1
        login = Client("opc.tcp://127.0.0.1:48400/cellsync/")
        login.set_user("alice")
        login.set_password(TOKEN)
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await login.connect()
        with contextlib.suppress(Exception):
            await login.disconnect()
        assert refused.value.code == ua.StatusCodes.BadIdentityTokenRejected


def _stop_server(tmp_path: Path, port: int) -> dict[str, Any]:
    """The [daemon] settings of an OPC UA server that offers Stop."""
    return {"opcua": ("127.0.0.1", port), "opcua_stop": True, "token_file": _token_file(tmp_path)}


async def _stop_node(client: Any, system: str) -> tuple[Any, Any]:
    idx = await client.get_namespace_index("urn:cellsync")
    node = await client.nodes.objects.get_child([f"{idx}:DeviceSet", f"{idx}:{system}"])
    return node, await node.get_child(f"{idx}:Stop")


async def test_an_opc_ua_operator_logged_in_with_the_token_stops_a_carry(tmp_path: Path) -> None:
    """opcua_stop: a session with a user name and the daemon's token as its password calls
    Stop mid-carry; every arm brakes, the run ends stopped, and the journal names the
    operator and the way the stop came."""
    from asyncua import Client

    url = "opc.tcp://127.0.0.1:48401/cellsync/"
    async with _serving(tmp_path, **_stop_server(tmp_path, 48401)) as (sim, daemon, live):
        await call(tmp_path / "run", "run_carry", {"move": MOVE})
        await asyncio.sleep(1.0)  # a second into the run: the arms are moving
        ctls = sim.controllers.controllers
        assert any(c.arm.moving() for c in ctls)
        client = Client(url)
        client.set_user("alice")
        client.set_password(TOKEN)
        async with client:
            system, stop = await _stop_node(client, live.name)
            said = await system.call_method(stop)
        assert said == "stopped: r1, r2"
        task = daemon.runs.task
        assert task is not None
        await asyncio.wait_for(asyncio.shield(task), 60)
        assert not any(c.arm.moving() for c in ctls)
    with Journal(tmp_path / "state" / "journal.sqlite3") as journal:
        row = journal.runs()[0]
    assert row.outcome.value == "stopped", row
    said = "stopped (all motion) by the operator 'alice' over OPC UA"
    assert row.fault is not None and row.fault.startswith(said), row.fault  # (as `stop`'s)
    key = tmp_path / "state" / "opcua" / "opcua-key.pem"
    assert key.stat().st_mode & 0o777 == 0o600  # the password's decryption key


async def test_an_anonymous_opc_ua_session_reads_but_cannot_call_stop(tmp_path: Path) -> None:
    """opcua_stop on: a session without a login still reads the cell, and its call of Stop
    is refused (BadUserAccessDenied) without stopping anything: the run ends done."""
    from asyncua import Client, ua

    async with _serving(tmp_path, **_stop_server(tmp_path, 48402)) as (_, daemon, live):
        await call(tmp_path / "run", "run_carry", {"move": MOVE})
        await asyncio.sleep(1.0)
        async with Client("opc.tcp://127.0.0.1:48402/cellsync/") as client:
            system, stop = await _stop_node(client, live.name)
            idx = await client.get_namespace_index("urn:cellsync")
            assert await (await system.get_child(f"{idx}:Ready")).read_value() is True
            with pytest.raises(ua.UaStatusCodeError) as refused:
                await system.call_method(stop)
        assert refused.value.code == ua.StatusCodes.BadUserAccessDenied
        task = daemon.runs.task
        assert task is not None
        await asyncio.wait_for(asyncio.shield(task), 60)
    with Journal(tmp_path / "state" / "journal.sqlite3") as journal:
        row = journal.runs()[0]
    assert row.outcome.value == "done", row


async def test_an_opc_ua_login_with_a_wrong_password_is_refused(tmp_path: Path) -> None:
    """opcua_stop on: a user name with a password that is not the daemon's token is
    refused at the session's activation."""
    from asyncua import Client, ua

    async with _serving(tmp_path, **_stop_server(tmp_path, 48403)):
        client = Client("opc.tcp://127.0.0.1:48403/cellsync/")
        client.set_user("mallory")
        client.set_password(TOKEN[:-1] + "x")
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await client.connect()
        with contextlib.suppress(Exception):
            await client.disconnect()
    assert refused.value.code == ua.StatusCodes.BadUserAccessDenied


async def test_a_step_jog_that_replaces_one_in_progress_says_so(daemon_cell: InProcess) -> None:
    """A second step of a robot still moving its first replaces it (as on the pendant): the
    answer names the jog it replaced, and the first answer names none."""
    first = await call(
        daemon_cell.runtime,
        "jog",
        {"robot": "r1", "mode": "world", "by": [20, 0, 0, 0], "speed": 10},
    )
    assert first == {"robot": "r1", "started": True}
    await asyncio.sleep(0.5)  # half a second into a 2 s step: r1 is moving
    assert daemon_cell.sim.controllers["r1"].arm.moving()
    second = await call(
        daemon_cell.runtime,
        "jog",
        {"robot": "r1", "mode": "joint", "axis": 3, "delta": -5, "speed": 10},
    )
    assert second == {"robot": "r1", "started": True, "replaced": "jog r1 world step"}


async def test_the_links_idle_while_nothing_holds_the_motion_privilege(
    daemon_cell: InProcess,
) -> None:
    """Ready and still: every link on the idle heartbeat. A jog holds the privilege: the
    links are busy from its command on, and idle again once the arm stands still."""
    links = daemon_cell.daemon.cell.links
    assert all(link.idle for link in links.values())
    idled = asyncio.Event()
    daemon_cell.daemon.privilege.listeners.append(
        lambda grant: idled.set() if grant is None else None
    )
    params = {"robot": "r1", "mode": "world", "by": [5, 0, 0, 0], "speed": 10}
    await call(daemon_cell.runtime, "jog", params)
    assert not any(link.idle for link in links.values())  # busy before the arm moves
    await idled.wait()  # the jog's privilege given back: the arm stands still
    assert not daemon_cell.sim.controllers["r1"].arm.moving()
    assert all(link.idle for link in links.values())
