"""The daemon as a subprocess against the simulated cell: systemd's notify protocol on a
real datagram socket, the control API on its unix socket, the ops CLI as a user runs it."""

from __future__ import annotations

import asyncio
import json
import os
import signal
from pathlib import Path

import pytest

from tests.gateway.conftest import Served, ask_as_nobody
from tests.support import cellsync, cellsync_async, killed_on_a_release, spawn_cellsync

# The daemon is a subprocess: real time, real sockets (no timing is asserted).
pytestmark = pytest.mark.realtime


async def test_ready_status_and_a_clean_stop_on_sigterm(served: Served) -> None:
    ready = await served.datagram()
    assert ready.startswith(b"READY=1\nSTATUS=") and b"r1 ready" in ready and b"r2 ready" in ready
    status = await asyncio.to_thread(served.cli, "status", "--json")
    assert status.returncode == 0, status.stderr
    out = json.loads(status.stdout)
    assert out["ready"] is True and out["io"]["state"] == "ready"
    assert {r["name"]: r["link"] for r in out["robots"]} == {"r1": "ready", "r2": "ready"}
    assert all("POWER" in r["flags"] and len(r["joints"]) == 4 for r in out["robots"])
    served.proc.send_signal(signal.SIGTERM)
    assert await served.datagram() == b"STOPPING=1"
    assert await asyncio.wait_for(served.proc.wait(), 10) == 0
    lines = served.log.read_text().splitlines()
    assert lines and all(json.loads(line)["event"] for line in lines)  # JSON logs on stdout


async def test_a_stop_with_clients_connected_ends_them_without_an_error(served: Served) -> None:
    await served.datagram()
    sock = str(served.runtime / "control.sock")
    watching = await asyncio.open_unix_connection(sock)  # as `status --watch` is
    watching[1].write(b'{"v": 1, "id": 1, "method": "subscribe"}\n')
    assert json.loads(await watching[0].readline())["result"] == {"subscribed": True}
    idle = await asyncio.open_unix_connection(sock)  # connected, asking nothing
    served.proc.send_signal(signal.SIGTERM)
    assert await asyncio.wait_for(served.proc.wait(), 10) == 0
    for reader, writer in (watching, idle):
        while await reader.read(4096):  # each connection ends (the event first, perhaps)
            pass
        writer.close()
    logged = [json.loads(line) for line in served.log.read_text().splitlines()]
    errors = [e for e in logged if e["level"] in ("error", "critical") or "exception" in e]
    assert errors == []


async def test_stop_halts_motion_on_every_controller(served: Served) -> None:
    await served.datagram()
    arm = served.sim.controllers["r1"].arm
    x, y, z, yaw = arm.pose()
    arm.move_linear((x, y - 100.0, z, yaw), speed=20.0)  # a long, slow move in progress
    assert arm.moving()
    stop = await asyncio.to_thread(served.cli, "stop", "--json")
    assert stop.returncode == 0, stop.stderr
    assert json.loads(stop.stdout) == {"stopped": ["r1", "r2"], "unreachable": []}
    assert not arm.moving()


async def test_a_malformed_request_gets_an_error_and_the_daemon_goes_on(served: Served) -> None:
    await served.datagram()
    reader, writer = await asyncio.open_unix_connection(str(served.runtime / "control.sock"))
    for line, code in (
        (b"garbage\n", "bad_request"),
        (b"[1, 2]\n", "bad_request"),
        (b'{"v": 9, "method": "status"}\n', "bad_version"),
        (b'{"v": 1, "id": 3, "method": "launch"}\n', "unknown_method"),
        (b'{"v": 1, "id": 4, "method": "status", "params": {"x": 1}}\n', "bad_request"),
    ):
        writer.write(line)
        reply = json.loads(await reader.readline())
        assert reply["ok"] is False and reply["error"]["code"] == code, reply
    writer.write(b'{"v": 1, "id": 5, "method": "ping"}\n')
    reply = json.loads(await reader.readline())
    assert reply == {
        "v": 1,
        "id": 5,
        "ok": True,
        "result": {
            "ready": True,
            "uptime_s": reply["result"]["uptime_s"],
            "loop_lag_ms_max": reply["result"]["loop_lag_ms_max"],
        },
    }
    writer.close()


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to start a client of another uid")
async def test_a_client_of_another_uid_is_refused(served: Served) -> None:
    await served.datagram()
    assert oct(served.runtime.stat().st_mode & 0o777) == "0o750"
    assert oct((served.runtime / "control.sock").stat().st_mode & 0o777) == "0o660"
    served.runtime.chmod(0o755)  # loosened by mistake: the peer check still refuses
    (served.runtime / "control.sock").chmod(0o666)
    reply = await ask_as_nobody(served.runtime / "control.sock")
    assert reply["error"]["code"] == "forbidden" and "uid 65534" in reply["error"]["message"]


async def test_a_second_daemon_on_the_same_runtime_directory_refuses_naming_the_first(
    served: Served, tmp_path: Path
) -> None:
    """It starts nothing: no link, and the first daemon's socket stays, still answering."""
    await served.datagram()
    second = await cellsync_async(
        "serve",
        "--config",
        str(tmp_path / "cell.toml"),
        "--runtime-dir",
        str(served.runtime),
        "--state-dir",
        str(tmp_path / "state2"),
        "--json",
        timeout=30,
    )
    assert second.returncode == 1, second.stdout + second.stderr
    said = json.loads(second.stdout.splitlines()[-1])
    assert said["code"] == "busy"
    assert said["error"] == (
        f"another cellsync daemon (pid {served.proc.pid}) serves {served.runtime}: stop it, "
        "or give this one another --runtime-dir"
    )
    assert (served.runtime / "control.sock").exists()
    status = json.loads((await asyncio.to_thread(served.cli, "status", "--json")).stdout)
    assert status["ready"] is True
    for ctl in served.sim.controllers.controllers:
        assert ctl.sessions_served == 1  # the second never connected


def test_the_cli_says_when_no_daemon_runs(tmp_path: Path) -> None:
    out = cellsync("status", "--json", "--runtime-dir", str(tmp_path), timeout=30)
    assert out.returncode == 3
    assert "not reachable" in json.loads(out.stdout)["error"]


def test_the_daemon_does_not_start_on_a_bad_config(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[cell]\nname = "x"\n[[robot]]\nname = "r1"\nhost = "h"\nport = 0\n')
    out = cellsync(
        "serve", "--config", str(bad), "--runtime-dir", str(tmp_path / "run"), timeout=30
    )
    assert out.returncode == 2
    assert "robot[0].port: must be within 1..65535" in out.stderr
    assert not (tmp_path / "run").exists()


async def test_jog_steps_a_robot_through_the_daemon_and_bad_jogs_move_nothing(
    served: Served,
) -> None:
    await served.datagram()
    ctl = served.sim.controllers["r1"]
    q0 = ctl.arm.joints()
    ok = await asyncio.to_thread(
        served.cli, "jog", "r1", "--joint", "1", "5", "--speed", "20", "--json"
    )
    assert ok.returncode == 0, ok.stderr
    await ctl.wait_until(lambda: not ctl.arm.moving(), timeout=5)
    assert ctl.arm.joints()[0] == pytest.approx(q0[0] + 5.0, abs=1e-6)
    q1 = ctl.arm.joints()
    for args, code, text in (
        (("r1", "--joint", "1", "5", "--speed", "500"), 2, "over the jog cap"),
        (("r9", "--joint", "1", "5"), 2, "robot: one of r1, r2"),
        # a step whose end is out of range is bad input: refused before anything is sent
        (("r1", "--joint", "2", "200"), 2, "joint 2 would be at 290.000, outside -150..150"),
        (("r1", "--world", "900", "0", "0", "0"), 2, "the move would end pose 0"),
        (("r1", "--joint", "1", "1e9"), 2, "joint 1 would be at 1000000005.000"),
    ):
        out = await asyncio.to_thread(served.cli, "jog", *args, "--json")
        assert out.returncode == code, (args, out.stdout, out.stderr)
        assert text in json.loads(out.stdout)["error"]
    assert ctl.arm.joints() == q1 and not ctl.arm.moving()


async def test_subscribers_get_link_events_as_they_happen(served: Served) -> None:
    from gateway.daemon.client import events

    await served.datagram()
    stream = events(served.runtime)
    assert (await anext(stream))["event"] == "subscribed"
    served.sim.controllers["r2"].drop_connection()  # the link goes down and comes back
    states = []
    async with asyncio.timeout(10):
        async for event in stream:
            if event.get("robot") == "r2":
                states.append(event["state"])
                if event["state"] == "ready":
                    break
    assert states[0] == "backoff" and states[-1] == "ready"
    await stream.aclose()


async def _watching(served: Served) -> asyncio.subprocess.Process:
    """`cellsync status --watch --json` on the served daemon, its lines on a pipe."""
    return await spawn_cellsync(
        "status",
        "--watch",
        "--json",
        "--runtime-dir",
        str(served.runtime),
        stdout=asyncio.subprocess.PIPE,
    )


async def test_status_watch_prints_a_line_at_every_change(served: Served) -> None:
    await served.datagram()
    watch = await _watching(served)
    try:
        assert watch.stdout is not None
        first = json.loads(await asyncio.wait_for(watch.stdout.readline(), 10))
        assert {r["link"] for r in first["robots"]} == {"ready"}
        r2 = served.sim.controllers["r2"]
        r2.set_silent(True)  # it answers no HELLO: r2 stays down until the watch has shown it
        r2.drop_connection()

        async def r2_link() -> str:
            st = json.loads(await watch.stdout.readline())
            return str(next(r["link"] for r in st["robots"] if r["name"] == "r2"))

        async with asyncio.timeout(30):  # a line with r2 down, then one with it back
            while (down := await r2_link()) == "ready":
                pass
            r2.set_silent(False)
            while await r2_link() != "ready":
                pass
        assert down in ("backoff", "connecting", "handshaking")
    finally:
        watch.terminate()
        await watch.wait()


async def test_status_watch_into_a_closed_pipe_ends_quietly(served: Served) -> None:
    """`cellsync status --watch | head -3`: once the reader has gone, the watch ends with
    exit 1 and says nothing (not that the daemon is unreachable, not a traceback)."""
    await served.datagram()
    r, w = os.pipe()
    try:
        watch = await spawn_cellsync(
            "status",
            "--watch",
            "--runtime-dir",
            str(served.runtime),
            stdout=w,
            stderr=asyncio.subprocess.PIPE,
        )
    finally:
        os.close(w)
    try:
        first = await asyncio.to_thread(os.read, r, 4096)  # the first view: the reader's part
        assert first.startswith(b"cell "), first
    finally:
        os.close(r)  # the reader goes away, as head does
    assert watch.stderr is not None
    said = await asyncio.wait_for(watch.stderr.read(), 30)
    assert await watch.wait() == 1
    assert said == b"", said


async def test_status_watch_waits_for_a_restarted_daemon(served: Served, tmp_path: Path) -> None:
    await served.datagram()
    watch = await _watching(served)
    try:
        assert watch.stdout is not None
        first = json.loads(await asyncio.wait_for(watch.stdout.readline(), 10))
        assert first["ready"] is True
        served.proc.send_signal(signal.SIGTERM)  # the daemon restarts: first it goes
        assert await asyncio.wait_for(served.proc.wait(), 10) == 0
        async with asyncio.timeout(30):
            while "waiting" not in (said := json.loads(await watch.stdout.readline())):
                pass
        assert said["code"] == "unreachable" and watch.returncode is None  # still watching
        served.proc = await spawn_cellsync(
            "serve",
            "--config",
            str(tmp_path / "cell.toml"),
            "--runtime-dir",
            str(served.runtime),
            "--state-dir",
            str(served.state),
            extra_env={"NOTIFY_SOCKET": str(tmp_path / "notify")},
        )
        async with asyncio.timeout(30):  # then it comes back, and the watch with it
            while not json.loads(await watch.stdout.readline()).get("ready"):
                pass
    finally:
        watch.terminate()
        await watch.wait()


async def test_teach_records_named_positions_and_prints_grasps(served: Served) -> None:
    await served.datagram()
    none = await asyncio.to_thread(served.cli, "teach")
    assert none.returncode == 0 and none.stdout.startswith("no taught positions yet")
    out = await asyncio.to_thread(served.cli, "teach", "pick-1", "--json")
    assert out.returncode == 0, out.stderr
    taught = json.loads(out.stdout)
    pose = served.sim.controllers["r1"].arm.pose()
    assert taught["robots"]["r1"]["pose"] == pytest.approx(list(pose), abs=1e-3)
    listed = json.loads((await asyncio.to_thread(served.cli, "teach", "--json")).stdout)
    assert set(listed) == {"pick-1"} and set(listed["pick-1"]) == {"r1", "r2"}
    text = (await asyncio.to_thread(served.cli, "teach")).stdout.splitlines()
    assert text[0] == "pick-1:" and all(len(line) <= 80 for line in text), text
    x, y, z, yaw = pose
    assert any(line.endswith(f": at {x:.2f} {y:.2f} {z:.2f} {yaw:.2f}") for line in text), text
    assert "{" not in "".join(text) and "[" not in "".join(text)  # no Python reprs
    grasps = await asyncio.to_thread(served.cli, "teach", "pick-2", "--robot", "r2", "--grasps")
    assert grasps.stdout.startswith('[[grasp]]\nrobot = "r2"\npose = [')
    bad = await asyncio.to_thread(served.cli, "teach", "no good", "--json")
    assert bad.returncode == 2 and "name:" in json.loads(bad.stdout)["error"]


async def test_run_carry_goes_through_the_daemon_when_it_runs(served: Served) -> None:
    await served.datagram()
    out = await asyncio.to_thread(
        served.cli, "run", "carry", "gateway/config/examples/demo-carry.toml", "--json"
    )
    assert out.returncode == 0, out.stdout + out.stderr
    events = [json.loads(line) for line in out.stdout.splitlines()]
    assert events[0]["event"] == "start" and events[-1]["event"] == "done"
    run_id = events[-1]["run"]
    # the daemon journals in its own state directory
    shown = await cellsync_async(
        "runs", "show", str(run_id), "--json", "--state-dir", str(served.state), timeout=30
    )
    assert json.loads(shown.stdout)["outcome"] == "done"
    bad = await asyncio.to_thread(
        served.cli, "run", "carry", "gateway/config/examples/carry.toml", "--json"
    )
    assert bad.returncode == 2
    assert "not at the plan's start" in json.loads(bad.stdout.splitlines()[-1])["error"]


async def test_the_daemon_killed_mid_run_and_restarted_resumes_from_the_controllers(
    served: Served, tmp_path: Path
) -> None:
    from gateway.daemon.client import events

    await served.datagram()
    stream = events(served.runtime)
    await anext(stream)
    run = await spawn_cellsync(
        "run",
        "carry",
        "gateway/config/examples/demo-carry.toml",
        "--json",
        "--runtime-dir",
        str(served.runtime),
        stdout=asyncio.subprocess.PIPE,
    )
    async with asyncio.timeout(20):
        async for event in stream:
            if event.get("event") == "run.segment" and event["done"] >= 10:
                served.proc.send_signal(signal.SIGKILL)  # the daemon dies mid-run
                run_id = event["run"]
                break
    await served.proc.wait()
    out, _ = await run.communicate()
    assert run.returncode == 1  # and the CLI says what happened
    said = json.loads(out.decode().splitlines()[-1])
    assert said["run"] == run_id and "the daemon went away during run" in said["error"]
    for ctl in served.sim.controllers.controllers:  # the controllers hold the robots
        await ctl.wait_until(lambda c=ctl: not c.connected and not c.arm.moving(), timeout=5)
    # a new daemon on the same state and runtime directories
    served.proc = await spawn_cellsync(
        "serve",
        "--config",
        str(tmp_path / "cell.toml"),
        "--runtime-dir",
        str(served.runtime),
        "--state-dir",
        str(served.state),
        extra_env={"NOTIFY_SOCKET": str(tmp_path / "notify")},
    )
    assert (await served.datagram()).startswith(b"READY=1")
    status = json.loads((await asyncio.to_thread(served.cli, "status", "--json")).stdout)
    segments = {r["name"]: r["segment"] for r in status["robots"]}
    assert (
        len(set(segments.values())) == 1 and min(segments.values()) >= 10
    )  # state from the controllers
    assert all("FAULT" in r["flags"] for r in status["robots"])  # the session was lost mid-run
    shown = await cellsync_async(
        "runs", "show", str(run_id), "--json", "--state-dir", str(served.state), timeout=30
    )
    row = json.loads(shown.stdout)  # reconciled at restart: ended, and the in-flight segment
    assert row["outcome"] == "interrupted"  # the controllers finished is journalled
    assert row["last_completed"] == segments
    assert f"r1 had completed segment {segments['r1']}" in row["fault"]
    cleared = await asyncio.to_thread(served.cli, "reset", "--json")  # the operator clears them
    assert json.loads(cleared.stdout) == {"reset": ["r1", "r2"], "refused": {}}
    resumed = await asyncio.to_thread(served.cli, "run", "resume", str(run_id), "--json")
    said = json.loads(resumed.stdout.splitlines()[-1])
    if resumed.returncode == 2:  # killed as it released: one segment apart, refused
        assert killed_on_a_release(run_id, min(segments.values()), said["error"]), said
        return
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert said["event"] == "done"


async def test_the_lag_probe_sees_the_loop_held_right_after_it_is_armed(tmp_path: Path) -> None:
    """A run's start arms the probe and may then hold the loop (planning on it): the stall
    is measured from the moment the probe is armed, not from when its task first runs (a
    1.5 s stall on a resume was reported as 2 ms). A lower bound: a loaded machine only
    adds to it."""
    import time

    from gateway.config import load_cell
    from gateway.daemon.service import LAG_PROBE_S, Daemon

    cfg, _ = load_cell(None)
    daemon = Daemon(cfg, tmp_path / "run", state_dir=tmp_path / "state")
    daemon._probe_lag()
    time.sleep(0.3)  # noqa: ASYNC251  # the loop held, as work on it would hold it
    assert daemon._prober is not None
    await daemon._prober  # nothing is busy: it measures once and ends
    ping = await daemon._ping({})
    assert ping["loop_lag_ms_max"] >= 300.0 - 1000 * LAG_PROBE_S, ping  # late past its due
    await daemon.cell.close()


async def test_the_watchdog_pings_only_while_the_daemon_is_healthy(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import socket as socketmod

    from gateway.config import load_cell
    from gateway.daemon.notify import Notifier
    from gateway.daemon.service import Daemon
    from gateway.simcell.wiring import SimulatedCell

    cfg, _ = load_cell(None)
    async with SimulatedCell(cfg, ephemeral=True) as sim:
        sock = socketmod.socket(socketmod.AF_UNIX, socketmod.SOCK_DGRAM)
        sock.bind(str(tmp_path / "notify"))
        sock.setblocking(False)
        monkeypatch.setenv("WATCHDOG_USEC", "100000")  # a ping every 50 ms
        monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
        daemon = Daemon(
            sim.config(),
            tmp_path / "run",
            notifier=Notifier(str(tmp_path / "notify")),
            state_dir=tmp_path / "state",
        )
        stop = asyncio.Event()
        task = asyncio.create_task(daemon.run(stop))
        loop = asyncio.get_running_loop()

        async def datagram() -> bytes:
            return await asyncio.wait_for(loop.sock_recv(sock, 4096), 10)

        try:
            seen = [await datagram() for _ in range(4)]
            assert any(d.startswith(b"READY=1") for d in seen) and b"WATCHDOG=1" in seen
            assert daemon.health() is None
            await daemon.api.close()  # the control API stops serving: unhealthy
            assert daemon.health() == "the control API is not serving"
            while True:  # drain what was sent before
                try:
                    sock.recv(4096)
                except BlockingIOError:
                    break
            with pytest.raises(TimeoutError):  # three periods and no ping
                await asyncio.wait_for(loop.sock_recv(sock, 4096), 0.3)
        finally:
            stop.set()
            await task
            sock.close()


async def test_status_keeps_every_field_while_a_link_reconnects(served: Served) -> None:
    from gateway.daemon.client import events

    await served.datagram()
    stream = events(served.runtime)
    await anext(stream)
    r2 = served.sim.controllers["r2"]
    r2.set_silent(True)  # it answers no HELLO: r2 stays down while we look
    r2.drop_connection()
    async with asyncio.timeout(30):
        async for event in stream:
            if (
                event.get("event") == "link"
                and event["robot"] == "r2"
                and event["state"] != "ready"
            ):
                break
    await stream.aclose()
    out = await asyncio.to_thread(served.cli, "status", "--json")
    st = json.loads(out.stdout)
    up, down = (next(r for r in st["robots"] if r["name"] == n) for n in ("r1", "r2"))
    r2.set_silent(False)
    assert up["link"] == "ready" and down["link"] != "ready"
    assert set(down) == set(up)  # no key vanishes: unknown values are null
    assert all(down[k] is None for k in ("mode", "joints", "pose", "flags", "run", "segment"))
    assert up["pose"] is not None and up["jog_caps"] == {"mmps": 250.0, "degps": 60.0}
