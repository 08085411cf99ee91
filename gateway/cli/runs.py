"""`cellsync run carry|resume|stop` and `cellsync runs`: runs, through the daemon when one
runs (it owns the links; progress comes on its event stream), standalone otherwise."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
from typing import Any

from drivers.errors import LinkError
from gateway.cli.args import Commands, config_arg, daemon_args, file_arg, state_arg
from gateway.cli.connect import ask, daemon_running, endpoint_or_fail, follow
from gateway.cli.output import ExitCode, fail, print_json, print_record
from gateway.errors import ApiCode
from gateway.run.vocabulary import CarryMode
from protocol.errors import CellsyncError

MODES = [str(mode) for mode in CarryMode]


def register(cmds: Commands) -> None:
    run = cmds.group("run", "run a cooperative carry or a shared-workspace task, resume a carry, "
                     "bring the robots to a start")  # fmt: skip
    carry = run.command("carry", _carry, "plan, check and carry an object (move file)")
    file_arg(carry, "file")
    carry.add_argument("--mode", choices=MODES, default=CarryMode.LOCKSTEP.value)
    carry.add_argument("--block", type=int, default=20, help="segments per checkpoint (timed)")
    ws = run.command("workspace", _workspace, "two robots working in one shared space (task "
                     "file), under the supervisor")  # fmt: skip
    file_arg(ws, "file")
    approach = run.command("approach", _approach, "each robot to the start of a task or a plan "
                           "(task or move file), through the same interlock")  # fmt: skip
    file_arg(approach, "file")
    stop = run.command("stop", _stop, "stop the run at its next segment boundary")
    resume = run.command("resume", _resume, "continue a run that stopped on a fault")
    resume.add_argument("id", type=int)
    resume.add_argument("--mode", choices=MODES, help="default: the run's own")
    resume.add_argument("--block", type=int, default=20)
    runs = cmds.command("runs", _runs, "the run journal")
    runs.add_argument("action", nargs="?", choices=["list", "show"], default="list")
    runs.add_argument("id", nargs="?", type=int)
    for p in (carry, resume, stop, ws, approach):
        daemon_args(p)
    for p in (carry, resume, runs, ws, approach):
        config_arg(p)
        state_arg(p)


def _carry(args: argparse.Namespace) -> int:
    with open(args.file, encoding="utf-8") as f:
        move = f.read()
    return _start(args, "run_carry", {"move": move})


def _resume(args: argparse.Namespace) -> int:
    return _start(args, "run_resume", {"run": args.id})


def _start(args: argparse.Namespace, method: str, params: dict[str, Any]) -> int:
    """Through the daemon when it runs (it owns the links); standalone otherwise."""
    ep = endpoint_or_fail(args)
    if isinstance(ep, ExitCode):
        return ep
    if daemon_running(ep):
        params = {**params, "block": args.block}
        if args.mode:
            params["mode"] = args.mode
        return follow(args, ep, method, params)
    return _standalone(args, params)


def _workspace(args: argparse.Namespace) -> int:
    return _coordinated(args, approach=False)


def _approach(args: argparse.Namespace) -> int:
    return _coordinated(args, approach=True)


def _coordinated(args: argparse.Namespace, approach: bool) -> int:
    """A workspace run (or an approach), standalone: the daemon does not run them yet."""
    from gateway.config import load_cell
    from gateway.geometry import taskfile
    from gateway.geometry.task import TaskError
    from gateway.geometry.workspace import plan_workspace
    from gateway.run.journal import Journal, JournalFailed
    from gateway.run.workspace import WorkspaceRefused, WorkspaceRun

    ep = endpoint_or_fail(args)
    if isinstance(ep, ExitCode):
        return ep
    if daemon_running(ep):
        return fail(args, ApiCode.REFUSED, "the daemon holds the links and does not run "
                    "workspace tasks yet: stop it (systemctl stop cellsync) and run this again",
                    run_start=True)  # fmt: skip
    cfg, cell_text = load_cell(args.config)
    with open(args.file, encoding="utf-8") as f:
        text = f.read()
    try:
        plan: Any = None
        if not approach:
            plan = plan_workspace(cfg, taskfile.loads(text, args.file))
        journal = Journal.in_dir(args.state_dir)
    except TaskError as exc:
        return fail(args, ApiCode.REFUSED, str(exc), run_start=True)
    except JournalFailed as exc:
        return fail(args, ApiCode.FAILED, f"no run can start: {exc}")

    def emit(event: dict[str, Any]) -> None:
        if args.json:
            print_json(event)
        elif event.get("event") in ("start", "retreat", "done", "fault"):
            print(" ".join(f"{k}={v}" for k, v in event.items()), flush=True)

    async def go() -> Any:
        from gateway.run.cell import Cell

        async with Cell(cfg) as cell:
            the_plan = plan or await _approach_plan(cfg, cell, text, args.file)
            runner = WorkspaceRun(cfg, cell_text, text, the_plan, journal, emit=emit)
            return await runner.run(cell)

    try:
        result = asyncio.run(go())
    except (TaskError, WorkspaceRefused) as exc:
        return fail(args, ApiCode.REFUSED, str(exc), run_start=True)
    except LinkError as exc:
        return fail(args, ApiCode.UNREACHABLE, str(exc))
    finally:
        with contextlib.suppress(JournalFailed):
            journal.close()
    if result.outcome.value != "done":
        return fail(args, ApiCode.FAULT, result.fault or "fault", run=result.run_id)
    return ExitCode.OK


async def _approach_plan(cfg: Any, cell: Any, text: str, source: str) -> Any:
    """Where each robot stands (GETSTATE), and where the file's plan or task starts."""
    import numpy as np

    from gateway.config.tomlreader import parse_toml
    from gateway.geometry import movefile, planner, taskfile
    from gateway.geometry.approach import plan_approach
    from gateway.geometry.task import plan_paths

    here = {}
    for name, link in cell.links.items():
        st = await link.get_state()
        here[name] = np.array(st.joints)
    if taskfile.is_task(parse_toml(text, source)):
        paths = plan_paths(cfg, taskfile.loads(text, source))
        start = {p.robot: p.q[0] for p in paths}
    else:
        the_plan = planner.plan(cfg, movefile.loads(text, source))
        start = {rp.robot: rp.joints[0] for rp in the_plan.robots}
    return plan_approach(cfg, here, start, source)


def _stop(args: argparse.Namespace) -> int:
    ep = endpoint_or_fail(args)
    if isinstance(ep, ExitCode):
        return ep
    if not daemon_running(ep):
        return fail(args, ApiCode.UNREACHABLE, "no daemon runs: a standalone run stops with "
                    "Ctrl-C in its own terminal")  # fmt: skip
    code, result = ask(args, ep, "run_stop", {})
    if code is not ExitCode.OK:
        return code
    if args.json:
        print_json(result)
    else:
        print(f"run {result['run']}: stopping at the next segment boundary")
    return ExitCode.OK


def _standalone(args: argparse.Namespace, params: dict[str, Any]) -> int:
    from gateway.cli.progress import reporter
    from gateway.config import load_cell
    from gateway.run.carry import Carry, CarryOptions
    from gateway.run.errors import CarryFault, CarryRefused
    from gateway.run.journal import Journal, JournalFailed

    cfg, text = load_cell(args.config)
    try:
        journal = Journal.in_dir(args.state_dir)
    except JournalFailed as exc:
        return fail(args, ApiCode.FAILED, f"no run can start: {exc}")
    try:
        mode = CarryMode(args.mode) if args.mode else journal.run(args.id).mode  # a resumed
    except CellsyncError as exc:  # run goes on as it ran
        journal.close()
        code = ApiCode.FAILED if isinstance(exc, JournalFailed) else ApiCode.REFUSED
        return fail(args, code, str(exc), run_start=True)
    options = CarryOptions(mode=mode, block=args.block)
    view = reporter(args.json)
    runner = Carry(cfg, journal, cell_text=text, options=options, emit=view)
    try:
        with view:
            if "move" in params:
                asyncio.run(runner.run(params["move"]))
            else:
                asyncio.run(runner.resume(params["run"]))
    except CarryRefused as exc:
        return fail(args, ApiCode.REFUSED, str(exc), run_start=True)
    except CarryFault as exc:
        return fail(args, ApiCode.FAULT, str(exc), run=exc.run_id)
    except LinkError as exc:
        return fail(args, ApiCode.UNREACHABLE, str(exc))
    except JournalFailed as exc:  # before anything moved: the run could not be journalled
        return fail(args, ApiCode.FAILED, str(exc))
    finally:
        with contextlib.suppress(JournalFailed):
            journal.close()
    return ExitCode.OK


def _runs(args: argparse.Namespace) -> int:
    from gateway.run.journal import Journal, JournalError, JournalFailed

    try:
        journal = Journal.in_dir(args.state_dir)
    except JournalFailed as exc:
        print(f"cellsync: {exc}", file=sys.stderr)
        return ExitCode.FAILED
    try:
        if args.action == "show":
            if args.id is None:
                raise JournalError("runs show needs a run id")
            row = journal.run(args.id)
            detail = {**row.as_json(), "segments_recorded": len(journal.segments(row.id)),
                      "last_completed": journal.last_completed(row.id)}  # fmt: skip
            print_record(args, detail)
            return ExitCode.OK
        rows = journal.runs()
        if args.json:
            print_json([r.as_json() for r in rows])
        else:
            from rich.console import Console
            from rich.table import Table

            table = Table("id", "mode", "outcome", "segments", "from", "started by", "resumed from")
            for r in rows:
                table.add_row(str(r.id), r.mode, r.outcome, str(r.segments), str(r.first_segment),
                              r.started_by, str(r.resumed_from or ""))  # fmt: skip
            Console().print(table)
    except JournalError as exc:  # no such run: bad input; a damaged journal: a failure
        print(f"cellsync: {exc}", file=sys.stderr)
        return ExitCode.FAILED if isinstance(exc, JournalFailed) else ExitCode.BAD_INPUT
    finally:
        with contextlib.suppress(JournalFailed):
            journal.close()
    return ExitCode.OK
