"""The ops CLI against the daemon on the simulated cell, as an operator runs it: status,
jogs in every frame (steps, hold-to-run on a real pseudo-terminal, the linked jog of the
carried object), the motion privilege, stopping a run at a boundary, the TCP listener."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import pty
import select
import signal
import socket
import subprocess
import time
from collections.abc import AsyncGenerator, AsyncIterator, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gateway.daemon.jog import HOLD_TTL_MS
from gateway.geometry.frames import to_cell, tool_to_base
from sim_controller import SimController
from sim_controller.spec import RunPhase
from tests.gateway.conftest import Served, ask_as_nobody, serving
from tests.support import cellsync, cellsync_async, edited, spawn_cellsync

# The daemon is a subprocess: real time, real sockets (no timing is asserted).
pytestmark = pytest.mark.realtime

DEMO = "gateway/config/examples/demo-carry.toml"


async def cli(served: Served, *args: str) -> subprocess.CompletedProcess[str]:
    return await asyncio.to_thread(served.cli, *args)


def cell_pose(served: Served, robot: str) -> np.ndarray:
    base = served.sim.config().robot(robot).base
    return to_cell(base, np.array(served.sim.controllers[robot].arm.pose()))


@contextlib.asynccontextmanager
async def subscribed(served: Served) -> AsyncIterator[AsyncGenerator[dict[str, Any], None]]:
    """The daemon's event stream, once the daemon has registered the subscription."""
    from gateway.daemon.client import events

    stream = events(served.runtime)
    await anext(stream)
    try:
        yield stream
    finally:
        await stream.aclose()


async def first(
    stream: AsyncGenerator[dict[str, Any], None],
    pred: Callable[[dict[str, Any]], bool],
    timeout: float = 20.0,
) -> dict[str, Any]:
    async with asyncio.timeout(timeout):
        async for event in stream:
            if pred(event):
                return event
    raise AssertionError("the stream ended")


async def start_run(served: Served) -> asyncio.subprocess.Process:
    """`cellsync run carry` of the demo's bar through the daemon, its events on stdout."""
    return await spawn_cellsync(
        "run",
        "carry",
        DEMO,
        "--json",
        "--runtime-dir",
        str(served.runtime),
        stdout=asyncio.subprocess.PIPE,
    )


def test_the_tool_frame_turns_with_the_tools_yaw() -> None:
    assert tool_to_base(0.0, [3.0, 4.0, 5.0, 6.0]) == pytest.approx([3.0, 4.0, 5.0, 6.0])
    assert tool_to_base(90.0, [10.0, 0.0, 0.0, 0.0]) == pytest.approx([0.0, 10.0, 0.0, 0.0])
    assert tool_to_base(-90.0, [0.0, 10.0, 2.0, 0.0]) == pytest.approx([10.0, 0.0, 2.0, 0.0])
    many = tool_to_base(np.array([30.0, 200.0]), np.array([[1.0, 2.0, 0, 0], [1.0, 2.0, 0, 0]]))
    assert np.linalg.norm(many[:, :2], axis=1) == pytest.approx([math.sqrt(5)] * 2)


async def test_status_shows_lines_caps_privilege_and_the_run(served: Served) -> None:
    await served.datagram()
    out = await cli(served, "status", "--json")
    st = json.loads(out.stdout)
    assert st["privilege"] is None and st["run"] is None
    for r in st["robots"]:
        assert r["lines"] == {"go_a": False, "go_b": False, "done": False}
        assert r["jog_caps"] == {"mmps": 250.0, "degps": 60.0}
    # the go lines as the module holds them, whoever wrote them: r2's B is output 3
    served.sim.module.write_outputs(3, [True])
    st = json.loads((await cli(served, "status", "--json")).stdout)
    assert {r["name"]: (r["lines"]["go_a"], r["lines"]["go_b"]) for r in st["robots"]} == {
        "r1": (False, False),
        "r2": (False, True),
    }
    served.sim.module.write_outputs(3, [False])
    text = await cli(served, "status")
    assert text.returncode == 0 and "privilege: free" in text.stdout and "r2" in text.stdout
    lines = text.stdout.splitlines()
    assert lines[0] == f"cell {st['cell']}: READY"
    assert all(len(line) <= 80 for line in lines), lines  # (it never asks the terminal)
    assert any(line.startswith("r1      ready       idle      lefty") for line in lines)
    assert any(line.startswith("r2      ready       idle      righty") for line in lines)


async def test_a_tool_jog_moves_along_the_tools_own_axes(served: Served) -> None:
    await served.datagram()
    ctl = served.sim.controllers["r1"]
    x, y, z, yaw = ctl.arm.pose()
    assert yaw == pytest.approx(90.0)  # home: the tool's x points along the robot's y
    out = await cli(served, "jog", "r1", "--tool", "10", "0", "5", "0", "--speed", "50", "--json")
    assert out.returncode == 0, out.stdout + out.stderr
    await ctl.wait_until(lambda: not ctl.arm.moving(), timeout=5)
    assert ctl.arm.pose() == pytest.approx((x, y + 10.0, z + 5.0, yaw), abs=1e-3)


async def test_one_holder_of_the_motion_privilege_at_a_time(served: Served) -> None:
    await served.datagram()
    r1 = served.sim.controllers["r1"]
    long = await cli(served, "jog", "r1", "--world", "0", "-60", "0", "0", "--speed", "5", "--json")
    assert long.returncode == 0, long.stdout
    st = json.loads((await cli(served, "status", "--json")).stdout)
    assert st["privilege"]["holder"] == "jog" and st["privilege"]["robots"] == ["r1"]
    other = await cli(served, "jog", "r2", "--joint", "1", "1", "--json")
    assert other.returncode == 1 and "held by jog r1" in json.loads(other.stdout)["error"]
    q2 = served.sim.controllers["r2"].arm.joints()
    run = await cli(served, "run", "carry", DEMO, "--json")
    assert run.returncode == 1 and "held by jog r1" in json.loads(run.stdout)["error"]
    assert served.sim.controllers["r2"].arm.joints() == q2  # nothing else moved
    async with subscribed(served) as stream:
        stop = await cli(served, "stop", "r1", "--json")
        assert json.loads(stop.stdout) == {"stopped": ["r1"], "unreachable": []}
        assert not r1.arm.moving()
        released = await first(
            stream, lambda e: e.get("event") == "jog" and e["state"] == "stopped"
        )
        assert released["robot"] == "r1"
    again = await cli(served, "jog", "r2", "--joint", "1", "1", "--json")
    assert again.returncode == 0, again.stdout


def _read_until(fd: int, text: str, timeout: float = 15.0) -> str:
    seen = ""
    end = time.monotonic() + timeout
    while text not in seen:
        ready, _, _ = select.select([fd], [], [], max(0.0, end - time.monotonic()))
        if not ready:
            raise AssertionError(f"no {text!r} on the terminal; got {seen!r}")
        seen += os.read(fd, 4096).decode(errors="replace")
    return seen


class Terminal:
    """The CLI on a pseudo-terminal, as at an operator's keyboard."""

    def __init__(self, proc: asyncio.subprocess.Process, master: int) -> None:
        self.proc, self.master = proc, master

    async def hold(self, key: bytes, seconds: float) -> float:
        """Hold a key: the terminal repeats it at 33 Hz. Returns when it was let go."""
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            os.write(self.master, key)
            await asyncio.sleep(0.03)  # the key repeat's period, not a synchronisation
        return time.monotonic()

    async def hold_past(self, key: bytes, started: asyncio.Event, seconds: float) -> float:
        """Hold a key until ``started`` is set and ``seconds`` more: what it starts may take
        a while to start (a loaded machine). Returns when it was let go."""
        t_end = math.inf
        while time.monotonic() < t_end:
            if started.is_set() and t_end == math.inf:
                t_end = time.monotonic() + seconds
            os.write(self.master, key)
            await asyncio.sleep(0.03)  # the key repeat's period, not a synchronisation
        return time.monotonic()

    async def quit(self) -> int:
        os.write(self.master, b"x")
        return await asyncio.wait_for(self.proc.wait(), 10)


@contextlib.asynccontextmanager
async def on_terminal(served: Served, *args: str) -> AsyncIterator[Terminal]:
    """Start the CLI on a pseudo-terminal; yields once it shows its keys."""
    master, slave = pty.openpty()
    proc = await spawn_cellsync(
        *args, "--runtime-dir", str(served.runtime), stdin=slave, stdout=slave, stderr=slave
    )
    os.close(slave)
    try:
        await asyncio.to_thread(_read_until, master, "x quits")
        yield Terminal(proc, master)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        os.close(master)


async def test_hold_to_run_moves_only_while_a_key_is_held(served: Served) -> None:
    await served.datagram()
    ctl = served.sim.controllers["r1"]
    x0 = ctl.arm.pose()[0]
    held = 0.6
    async with on_terminal(served, "jog", "r1", "--hold", "--speed", "20") as term:
        last_key = await term.hold(b"d", held)
        assert ctl.arm.moving()
        await ctl.wait_until(lambda: not ctl.arm.moving(), timeout=5)  # let go: it stops
        stopped_after = time.monotonic() - last_key
        assert await term.quit() == 0
    moved = ctl.arm.pose()[0] - x0
    # +x at 20 mm/s for about the time held, plus at most one hold TTL
    assert 0.5 * 20 * held < moved < 20 * (held + HOLD_TTL_MS / 1000) + 1.0
    assert stopped_after < HOLD_TTL_MS / 1000 + 0.5
    nottty = await cli(served, "jog", "r1", "--hold", "--json")
    assert nottty.returncode == 2 and "needs a terminal" in json.loads(nottty.stdout)["error"]


async def test_a_linked_jog_moves_the_carried_object_and_both_robots_with_it(
    served: Served,
) -> None:
    await served.datagram()
    p1, p2 = cell_pose(served, "r1"), cell_pose(served, "r2")
    none = await cli(served, "jog", "--linked", "--by", "0", "10", "0", "--json")
    assert none.returncode == 2 and "no run has carried" in json.loads(none.stdout)["error"]
    out = await cli(
        served,
        "jog",
        "--linked",
        "--by",
        "0",
        "10",
        "0",
        "--object",
        DEMO,
        "--speed",
        "20",
        "--json",
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert json.loads(out.stdout.splitlines()[-1])["event"] == "done"
    q1, q2 = cell_pose(served, "r1"), cell_pose(served, "r2")
    assert q1[:3] - p1[:3] == pytest.approx([0.0, 10.0, 0.0], abs=1e-3)
    assert q2[:3] - p2[:3] == pytest.approx([0.0, 10.0, 0.0], abs=1e-3)
    # then a turn about its middle, with the object of the latest run (the jog above)
    turn = await cli(served, "jog", "--linked", "--angle", "5", "--json")
    assert turn.returncode == 0, turn.stdout + turn.stderr
    t1, t2 = cell_pose(served, "r1"), cell_pose(served, "r2")
    assert math.dist(t1[:2], t2[:2]) == pytest.approx(250.0, abs=0.05)  # the grasp length
    middle = (q1[:2] + q2[:2]) / 2
    assert (t1[:2] + t2[:2]) / 2 == pytest.approx(middle, abs=1e-3)
    assert t1[3] - q1[3] == pytest.approx(5.0, abs=1e-3)
    runs = await cellsync_async("runs", "--json", "--state-dir", str(served.state), timeout=30)
    rows = json.loads(runs.stdout)
    assert all(r["started_by"].endswith("), linked jog") for r in rows[:2])
    far = await cli(served, "jog", "--linked", "--by", "0", "900", "0", "--json")
    assert far.returncode == 2 and "the plan is not valid" in json.loads(far.stdout)["error"]
    assert cell_pose(served, "r1") == pytest.approx(t1, abs=1e-6)  # nothing moved


async def test_run_stop_ends_a_run_at_a_boundary_and_it_resumes(served: Served) -> None:
    await served.datagram()
    async with subscribed(served) as stream:
        run = await start_run(served)
        await first(stream, lambda e: e.get("event") == "run.segment" and e["done"] >= 5)
    stop = await cli(served, "run", "stop", "--json")
    assert stop.returncode == 0, stop.stdout + stop.stderr
    out, _ = await run.communicate()
    assert run.returncode == 1
    last = json.loads(out.decode().splitlines()[-1])
    assert last["event"] == "stopped" and last["reason"] == "stopped by the operator"
    status = json.loads((await cli(served, "status", "--json")).stdout)
    segments = {r["name"]: r["segment"] for r in status["robots"]}
    assert len(set(segments.values())) == 1  # both at the same boundary
    assert not any(c.arm.moving() for c in served.sim.controllers.controllers)
    assert status["privilege"] is None and status["run"] is None
    resumed = await cli(served, "run", "resume", str(last["run"]), "--json")
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert json.loads(resumed.stdout.splitlines()[-1])["event"] == "done"
    nothing = await cli(served, "run", "stop", "--json")
    assert (
        nothing.returncode == 1 and "no run is in progress" in json.loads(nothing.stdout)["error"]
    )


def _run_over(ctl: SimController) -> bool:
    run = ctl.program.run
    return not ctl.arm.moving() and (run is None or run.phase is RunPhase.ENDED)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_the_tcp_listener_serves_only_clients_with_the_token(tmp_path: Path) -> None:
    token = tmp_path / "token"
    token.write_text("s3cret-token-of-the-cell\n")
    token.chmod(0o600)
    port = _free_port()
    extra = f'\n[daemon]\nlisten = "127.0.0.1:{port}"\ntoken_file = "{token}"\n'
    async with serving(tmp_path, extra) as served:
        await served.datagram()
        connect = ["--connect", f"127.0.0.1:{port}"]

        def tcp(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
            return cellsync(*args, *connect, timeout=30, extra_env=env)

        ok = await asyncio.to_thread(tcp, "status", "--json", "--token-file", str(token))
        assert ok.returncode == 0, ok.stdout + ok.stderr
        assert json.loads(ok.stdout)["ready"] is True
        via_env = await asyncio.to_thread(
            tcp, "status", "--json", env={"CELLSYNC_TOKEN": "s3cret-token-of-the-cell"}
        )
        assert via_env.returncode == 0
        wrong = await asyncio.to_thread(tcp, "stop", "--json", env={"CELLSYNC_TOKEN": "guess" * 4})
        assert wrong.returncode == 3 and "refused the token" in json.loads(wrong.stdout)["error"]
        none = await asyncio.to_thread(tcp, "status", "--json")
        assert (
            none.returncode == 2 and "needs the daemon's token" in json.loads(none.stdout)["error"]
        )
        # a client that skips auth gets an error and the connection closes
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(b'{"v": 1, "id": 1, "method": "stop"}\n')
        reply = json.loads(await reader.readline())
        assert reply["error"]["code"] == "unauthorized" and await reader.read() == b""
        writer.close()


async def test_the_daemon_refuses_to_start_with_a_token_others_can_read(tmp_path: Path) -> None:
    token = tmp_path / "token"
    token.write_text("s3cret-token-of-the-cell\n")
    token.chmod(0o644)
    extra = (
        f'\n[daemon]\nlisten = "127.0.0.1:{_free_port()}"\ntoken_file = "{token}"\n'
        'group = "no-such-group-here"\n'
    )
    async with serving(tmp_path, extra) as served:
        assert await asyncio.wait_for(served.proc.wait(), 20) == 2
        assert not (served.runtime / "control.sock").exists()
    err = await cellsync_async("serve", "--config", str(tmp_path / "cell.toml"), timeout=30)
    assert err.returncode == 2
    assert "daemon.token_file: " in err.stderr and "is readable by others" in err.stderr
    assert "daemon.group: no group 'no-such-group-here'" in err.stderr


async def test_sigterm_mid_run_stops_both_robots_at_a_boundary(served: Served) -> None:
    await served.datagram()
    async with subscribed(served) as stream:
        run = await start_run(served)
        event = await first(stream, lambda e: e.get("event") == "run.segment" and e["done"] >= 5)
    served.proc.send_signal(signal.SIGTERM)
    assert await asyncio.wait_for(served.proc.wait(), 20) == 0
    out, _ = await run.communicate()
    last = json.loads(out.decode().splitlines()[-1])
    assert last["event"] == "stopped" and last["reason"] == "the daemon was stopped"
    ctls = served.sim.controllers.controllers
    assert not any(c.arm.moving() for c in ctls)
    assert len({c.program.run.done_segment for c in ctls if c.program.run}) <= 1
    shown = await asyncio.to_thread(
        cellsync, "runs", "show", str(event["run"]), "--json", "--state-dir", str(served.state)
    )
    row = json.loads(shown.stdout)
    assert row["outcome"] == "stopped"
    done = row["last_completed"]
    assert len(set(done.values())) == 1 and min(done.values()) >= 5  # one boundary, journalled


async def test_a_linked_hold_moves_the_object_while_the_key_is_held(served: Served) -> None:
    await served.datagram()
    p1, p2 = cell_pose(served, "r1"), cell_pose(served, "r2")
    ctls = served.sim.controllers.controllers
    args = ("jog", "--linked", "--hold", "--object", DEMO, "--speed", "20")
    started = asyncio.Event()
    t_start = math.inf

    async def watch(stream: AsyncGenerator[dict[str, Any], None]) -> None:
        nonlocal t_start
        await first(stream, lambda e: e.get("event") == "run.start")
        t_start = time.monotonic()
        started.set()

    async with subscribed(served) as stream, on_terminal(served, *args) as term:
        watcher = asyncio.create_task(watch(stream))
        # +y, held 0.8 s past the move's start (planning it may take longer than that)
        last_key = await term.hold_past(b"w", started, 0.8)
        await watcher
        held = last_key - t_start
        # still carrying at key-up (between two segments an arm may stand for a cycle)
        assert not all(_run_over(c) for c in ctls)
        for c in ctls:
            await c.wait_until(lambda c=c: _run_over(c), timeout=5)
        stopped_after = time.monotonic() - last_key
        assert await term.quit() == 0
    q1, q2 = cell_pose(served, "r1"), cell_pose(served, "r2")
    d1, d2 = q1[:3] - p1[:3], q2[:3] - p2[:3]
    assert d1 == pytest.approx(d2, abs=1e-3)  # together: the object moved, not one arm
    assert d1[0] == pytest.approx(0.0, abs=1e-3) and d1[2] == pytest.approx(0.0, abs=1e-3)
    assert 4.0 < d1[1] < 20 * (held + HOLD_TTL_MS / 1000) + 2.0  # +y, about as long as held
    assert stopped_after < HOLD_TTL_MS / 1000 + 1.0  # the lease, one 2 mm segment, a margin
    assert math.dist(q1[:2], q2[:2]) == pytest.approx(250.0, abs=0.05)
    listed = await cellsync_async("runs", "--json", "--state-dir", str(served.state), timeout=30)
    rows = json.loads(listed.stdout)
    assert rows[0]["outcome"] == "stopped" and rows[0]["started_by"].endswith("(hold)")


async def test_a_bad_move_file_is_refused_by_the_daemon_naming_its_key(
    served: Served, tmp_path: Path
) -> None:
    await served.datagram()
    bad = tmp_path / "bad-move.toml"
    bad.write_text(edited(Path(DEMO).read_text(), lambda doc: doc["move"][1].update(angle="steep")))
    q = served.sim.controllers["r1"].arm.joints()
    out = await cli(served, "run", "carry", str(bad), "--json")
    assert out.returncode == 2, out.stdout + out.stderr
    assert "move[1].angle: must be a number" in json.loads(out.stdout)["error"]
    assert served.sim.controllers["r1"].arm.joints() == q
    assert json.loads((await cli(served, "status", "--json")).stdout)["privilege"] is None


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to start a client of another uid")
async def test_members_of_the_daemon_group_are_served_through_its_0750_directory(
    tmp_path: Path,
) -> None:
    import grp

    gid = grp.getgrnam("nogroup").gr_gid  # 65534, the child's
    async with serving(tmp_path, '\n[daemon]\ngroup = "nogroup"\n') as served:
        await served.datagram()
        for path in (served.runtime, served.runtime / "control.sock"):
            assert path.stat().st_gid == gid  # handed to the group, modes unchanged
        assert oct(served.runtime.stat().st_mode & 0o777) == "0o750"
        ping = b'{"v": 1, "id": 1, "method": "ping"}\n'
        assert (await ask_as_nobody(served.runtime / "control.sock", ping))["ok"] is True
