"""`cellsync run carry|workspace|approach|resume|stop` and `cellsync runs`: runs, through
the daemon when one runs (it owns the links; progress comes on its event stream),
standalone otherwise."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
from pathlib import Path
from typing import Any

from drivers.errors import LinkError
from gateway.cli.args import Commands, config_arg, daemon_args, file_arg, state_arg
from gateway.cli.connect import ask, daemon_running, endpoint_or_fail, follow
from gateway.cli.output import ExitCode, fail, human, print_json, print_record, problem
from gateway.config.tomlreader import read_text
from gateway.errors import ApiCode
from gateway.run.vocabulary import CARRY_MODES, CarryMode, Outcome, RunKind
from protocol.errors import CellsyncError

MODES = [str(mode) for mode in CARRY_MODES]  # a workspace run has none


def register(cmds: Commands) -> None:
    run = cmds.group(
        "run",
        "run a cooperative carry or a shared-workspace task, resume either, "
        "bring the robots to a start",
    )
    carry = run.command("carry", _carry, "plan, check and carry an object (move file)")
    file_arg(carry, "file")
    carry.add_argument("--mode", choices=MODES, default=CarryMode.LOCKSTEP.value)
    carry.add_argument("--block", type=int, default=20, help="segments per checkpoint (timed)")
    ws = run.command(
        "workspace",
        _workspace,
        "two robots working in one shared space (task file), under the supervisor",
    )
    file_arg(ws, "file")
    approach = run.command(
        "approach",
        _approach,
        "each robot to the start of a task or a plan "
        "(task or move file), through the same interlock",
    )
    file_arg(approach, "file")
    stop = run.command("stop", _stop, "stop the run at its next segment boundary")
    resume_help = (
        "continue a run that stopped on a fault or a stop: a carry, or a workspace "
        "run from where each robot stands"
    )
    resume = run.command("resume", _resume, resume_help)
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
    from gateway.geometry.carry import movefile

    move = read_text(args.file)  # unreadable or not text: ConfigError, exit 2
    if _is_task(move, args.file):
        return problem(
            args,
            f"{args.file}: a shared-workspace task, not a move file: `cellsync run workspace "
            f"{args.file}` runs it",
        )
    movefile.loads(move, args.file)  # every problem named, with the file's name: exit 2
    return _start(args, "run_carry", {"move": move, "file_name": _name(args.file)})


def _name(path: str) -> str:
    """A file's name for the journal: its absolute path (the run is found again by it)."""
    return str(Path(path).resolve())


def _is_task(text: str, source: str) -> bool:
    """A task file (a [task] table), or a move file (read as TOML: ConfigError if not)."""
    from gateway.config.tomlreader import parse_toml
    from gateway.geometry.workspace import taskfile

    return taskfile.is_task(parse_toml(text, source))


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
    """A workspace run (or an approach): through the daemon when it runs, else standalone.
    Its plan is validated completely before anything moves."""
    ep = endpoint_or_fail(args)
    if isinstance(ep, ExitCode):
        return ep
    text = read_text(args.file)
    if not approach and not _is_task(text, args.file):
        return problem(
            args,
            f"{args.file}: a move file (a carry), not a shared-workspace task: `cellsync run "
            f"carry {args.file}` runs it",
        )
    from gateway.geometry.workspace import taskfile

    task = None if approach else taskfile.loads(text, args.file)  # its keys: exit 2
    if daemon_running(ep):
        method, key = ("run_approach", "file") if approach else ("run_workspace", "task")
        return follow(args, ep, method, {key: text, "file_name": _name(args.file)})
    from gateway.config import load_cell
    from gateway.geometry.workspace.plan import plan_workspace
    from gateway.geometry.workspace.task import TaskError

    cfg, cell_text = load_cell(args.config)
    try:  # validated completely (reachability, a schedule) before the cell is connected
        planned = None if task is None else plan_workspace(cfg, task)
    except TaskError as exc:
        return fail(args, ApiCode.REFUSED, str(exc), run_start=True)

    async def build(cell: Any, journal: Any, emit: Any) -> Any:
        from gateway.run.workspace.approach import approach_plan, start_joints
        from gateway.run.workspace.run import WorkspaceRun

        if planned is None:
            start = start_joints(cfg, text, args.file)
            plan: Any = await approach_plan(cfg, cell, start, args.file)
        else:
            plan = planned
        return WorkspaceRun(cfg, cell_text, text, plan, journal, emit=emit, source=_name(args.file))

    return _standalone_workspace(args, cfg, build)


def _standalone_workspace(args: argparse.Namespace, cfg: Any, build: Any) -> int:
    """Run the workspace run ``build(cell, journal, emit)`` makes, on the cell's own links."""
    from gateway.cli.progress import reporter
    from gateway.errors import ConfigError
    from gateway.geometry.carry.planner import PlanError
    from gateway.geometry.workspace.task import TaskError
    from gateway.run.cell import Cell
    from gateway.run.journal import Journal, JournalFailed
    from gateway.run.workspace.run import WorkspaceRefused

    try:
        journal = Journal.in_dir(args.state_dir)
    except JournalFailed as exc:
        return fail(args, ApiCode.FAILED, f"no run can start: {exc}")
    view = reporter(args.json)

    async def go() -> Any:
        async with Cell(cfg) as cell:
            runner = await build(cell, journal, view)
            return await runner.run(cell)

    try:
        with view:
            result = asyncio.run(go())
    except (TaskError, WorkspaceRefused, PlanError, ConfigError) as exc:
        return fail(args, ApiCode.REFUSED, str(exc), run_start=True)
    except LinkError as exc:
        return fail(args, ApiCode.UNREACHABLE, str(exc))
    except JournalFailed as exc:
        return fail(args, ApiCode.FAILED, str(exc))
    finally:
        with contextlib.suppress(JournalFailed):
            journal.close()
    if result.outcome is not Outcome.DONE:
        return fail(args, ApiCode.FAULT, result.fault or "fault", run=result.run_id)
    return ExitCode.OK


def _stop(args: argparse.Namespace) -> int:
    ep = endpoint_or_fail(args)
    if isinstance(ep, ExitCode):
        return ep
    if not daemon_running(ep):
        return fail(
            args,
            ApiCode.UNREACHABLE,
            "no daemon runs: a standalone run stops with Ctrl-C in its own terminal",
        )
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
    from gateway.run.carry.run import Carry, CarryOptions
    from gateway.run.errors import CarryFault, CarryRefused
    from gateway.run.journal import Journal, JournalFailed

    cfg, text = load_cell(args.config)
    try:
        journal = Journal.in_dir(args.state_dir)
    except JournalFailed as exc:
        return fail(args, ApiCode.FAILED, f"no run can start: {exc}")
    if "run" in params and _kind(journal, params["run"]) is RunKind.WORKSPACE:
        journal.close()
        return _resume_workspace(args, cfg, text, params["run"])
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
                asyncio.run(runner.run(params["move"], source=params.get("file_name")))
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


def _kind(journal: Any, run_id: int) -> RunKind | None:
    try:
        return RunKind(journal.run(run_id).kind)
    except CellsyncError:  # no such run: the carry's resume says so
        return None


def _resume_workspace(args: argparse.Namespace, cfg: Any, cell_text: str, run_id: int) -> int:
    async def build(cell: Any, journal: Any, emit: Any) -> Any:
        from gateway.run.workspace.run import resumed_run

        return await resumed_run(cfg, cell_text, journal, run_id, cell, emit=emit)

    return _standalone_workspace(args, cfg, build)


def _runs(args: argparse.Namespace) -> int:
    from gateway.run.journal import Journal, JournalError, JournalFailed

    try:
        journal = Journal.in_dir(args.state_dir)
    except JournalFailed as exc:
        return problem(args, str(exc), ExitCode.FAILED)
    try:
        with journal:
            if args.action == "show":
                if args.id is None:
                    raise JournalError("runs show needs a run id")
                row = journal.run(args.id)
                detail = {
                    **row.as_json(),
                    "segments_recorded": len(journal.segments(row.id)),
                    "last_completed": journal.last_completed(row.id),
                }
                if not args.json:  # started_at and ended_at are shown readable already
                    detail.pop("started", None)
                    detail.pop("ended", None)
                print_record(args, detail)
                return ExitCode.OK
            rows = journal.runs()
            if args.json:
                print_json([r.as_json() for r in rows])
            else:
                from rich.console import Console
                from rich.table import Table

                if not rows:
                    print(f"no runs in the journal {journal.path}")
                    return ExitCode.OK
                table = Table("id", "started", "kind", "outcome", "segments", "by", "file")
                for r in rows:
                    span = (
                        f"{r.first_segment}-{r.segments}"
                        if r.first_segment > 1
                        else f"{r.segments}"
                    )
                    resumed = f" (resumes {r.resumed_from})" if r.resumed_from else ""
                    table.add_row(
                        str(r.id),
                        human(r.started_at, "started_at").rsplit(" ", 1)[0],
                        f"{r.kind} {r.mode}" if r.kind is RunKind.CARRY else str(r.kind),
                        f"{r.outcome}{resumed}",
                        span,
                        r.started_by,
                        Path(r.source).name if r.source else "-",
                    )
                Console().print(table)
    except JournalError as exc:  # no such run: bad input; a damaged journal: a failure
        failed = isinstance(exc, JournalFailed)
        return problem(args, str(exc), ExitCode.FAILED if failed else ExitCode.BAD_INPUT)
    return ExitCode.OK
