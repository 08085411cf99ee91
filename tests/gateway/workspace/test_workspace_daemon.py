"""Workspace runs through the daemon (`cellsync serve` on the interpreted V+ cell): the ops
CLI's `run approach`, `run workspace`, `status`, `run stop` and `run resume`, as an
operator runs them, with the arms sampled every ms throughout."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest

from gateway.daemon.client import call, events
from gateway.errors import ApiCode, ApiError
from gateway.geometry.workspace import taskfile
from gateway.geometry.workspace.plan import plan_workspace
from gateway.run.journal import Journal
from gateway.run.vocabulary import DoneVia, Outcome
from tests.gateway.conftest import serving
from tests.gateway.workspace.arms import TASK_TEXT, ArmSampler, gaps
from tests.support import sim_config, spawn_cellsync

# The daemon is a subprocess: real time, real sockets (no timing is asserted).
pytestmark = pytest.mark.realtime


async def test_a_workspace_task_runs_stops_and_resumes_through_the_daemon(tmp_path: Path) -> None:
    task = tmp_path / "task.toml"
    task.write_text(TASK_TEXT)
    plan = plan_workspace(sim_config(io_timeout_s=0.5), taskfile.loads(TASK_TEXT))
    async with serving(tmp_path) as served:
        await served.datagram()  # READY=1
        async with ArmSampler(served.sim) as arms:
            # The arms stand at the simulator's homes: refused before anything is journalled.
            out = await asyncio.to_thread(served.cli, "run", "workspace", str(task), "--json")
            assert out.returncode == 2, out.stdout + out.stderr
            said = json.loads(out.stdout.splitlines()[-1])
            assert "point 0" in said["error"] and "run approach" in said["error"], said
            out = await asyncio.to_thread(served.cli, "run", "approach", str(task), "--json")
            assert out.returncode == 0, out.stdout + out.stderr
            assert json.loads(out.stdout.splitlines()[-1])["event"] == "done"

            stream = events(served.runtime)
            await anext(stream)  # subscribed before the run starts
            proc = await spawn_cellsync(
                "run",
                "workspace",
                str(task),
                "--json",
                "--runtime-dir",
                str(served.runtime),
                stdout=asyncio.subprocess.PIPE,
            )
            status = None
            async with asyncio.timeout(60):
                async for event in stream:
                    if event.get("event") == "run.segment" and event["robot"] == "r1":
                        if event["segment"] == 4 and status is None:
                            status = await call(served.runtime, "status")
                            with pytest.raises(ApiError) as busy:  # one run at a time
                                await call(served.runtime, "run_approach", {"file": TASK_TEXT})
                            assert busy.value.code is ApiCode.BUSY, busy.value
                        if event["segment"] == 12:
                            stop = await asyncio.to_thread(served.cli, "run", "stop", "--json")
                            assert stop.returncode == 0, stop.stdout + stop.stderr
                            break
            await stream.aclose()
            out_b, _ = await proc.communicate()
            assert proc.returncode == 1  # it ended, but not done
            lines = [json.loads(x) for x in out_b.decode().splitlines()]
            ended = next(x for x in lines if x.get("event") == "stopped")
            first = int(ended["run"])
            assert status is not None and status["run"]["run"] == first
            assert status["run"]["mode"] == "workspace" and "r1" in status["run"]["robots"]
            assert status["privilege"]["holder"] == "run", status["privilege"]

            out = await asyncio.to_thread(served.cli, "run", "resume", str(first), "--json")
            assert out.returncode == 0, out.stdout + out.stderr
            done = json.loads(out.stdout.splitlines()[-1])
            assert done["event"] == "done"
            assert done["segments_done"] == [p.segments for p in plan.paths]
            second = int(done["run"])
    journal = Journal(served.state / "journal.sqlite3")
    assert journal.run(first).outcome is Outcome.STOPPED
    assert journal.run(second).resumed_from == first
    for p in plan.paths:
        tcp = sorted(
            r["segment"]
            for rid in (first, second)
            for r in journal.robot_segments(rid)
            if r["robot"] == p.robot and r["via"] == DoneVia.TCP
        )
        assert tcp == list(range(1, p.segments + 1))  # each segment run once, over both
    journal.close()
    assert gaps(sim_config(), arms.samples).min() > 0.0


async def test_bad_workspace_requests_are_refused_by_name_and_nothing_runs(tmp_path: Path) -> None:
    demo = Path("gateway/config/examples/demo-carry.toml").read_text()
    bad_task = TASK_TEXT.replace("cycles = 1", "cycles = 0")
    async with serving(tmp_path) as served:
        await served.datagram()
        for method, params, code, words in (
            ("run_workspace", {}, ApiCode.BAD_REQUEST, "task: the task file's text"),
            ("run_workspace", {"task": bad_task}, ApiCode.BAD_REQUEST, "cycles"),
            (  # the file's name, as the client gives it, names its problems
                "run_workspace",
                {"task": bad_task, "file_name": "/cells/a/task.toml"},
                ApiCode.BAD_REQUEST,
                "^/cells/a/task.toml: .*cycles",
            ),
            (
                "run_carry",
                {"move": "[[nothing]]", "file_name": "/cells/a/bar.toml"},
                ApiCode.BAD_REQUEST,
                "^/cells/a/bar.toml: ",
            ),
            ("run_carry", {"move": demo, "file_name": 7}, ApiCode.BAD_REQUEST, "file_name: "),
            (
                "run_approach",
                {"file": "[[nothing]]"},
                ApiCode.BAD_REQUEST,
                "the task or move file: ",
            ),
            (
                "run_carry",
                {"move": demo, "mode": "workspace"},
                ApiCode.BAD_REQUEST,
                "mode: lockstep or timed",
            ),
            ("run_resume", {"run": 999}, ApiCode.REFUSED, "999"),
            ("run_stop", {}, ApiCode.NO_RUN, "no run is in progress"),
        ):
            with pytest.raises(ApiError, match=words) as err:
                await call(served.runtime, method, params)
            assert err.value.code is code, (method, err.value.code, err.value)
        status = await call(served.runtime, "status")
        assert status["run"] is None and status["privilege"] is None
        for ctl in served.sim.controllers.controllers:
            assert not ctl.arm.moving()
    journal = Journal(served.state / "journal.sqlite3")
    assert journal.runs() == []
    journal.close()
