"""Commands that need no cell: `config check`, `plan`, `plot`, `calibrate`. Each reads
files, computes, prints; nothing is sent to any controller."""

from __future__ import annotations

import argparse
from typing import Any

from gateway import config as config_mod
from gateway.cli.args import Commands, config_arg, file_arg, state_arg
from gateway.cli.output import ExitCode, print_json, print_record, problem
from gateway.errors import ConfigError


def register(cmds: Commands) -> None:
    cfg = cmds.group("config", "configuration tools", metavar="ACTION")
    check = cfg.command("check", _config_check, "validate a cell file completely")
    file_arg(check, "file")
    plan = cmds.command(
        "plan",
        _plan,
        "plan and validate a cooperative carry (move file) or a shared-workspace task (task file)",
    )
    file_arg(plan, "file")
    config_arg(plan)
    plot = cmds.command(
        "plot",
        _plot,
        "draw a plan's top view, a journalled run's figures "
        "per segment, or a workspace task's paths and conflict map: plot FILE, "
        "plot run ID, plot workspace TASK (SVG or PNG)",
    )
    file_arg(
        plot,
        "file",
        help="a move file, 'run' followed by a run id, or 'workspace' followed by a task file",
    )
    plot.add_argument(
        "run_id",
        nargs="?",
        metavar="ID|TASK",
        help="with 'run': the run's id; with 'workspace': the task file",
    )
    file_arg(plot, "-o", "--output", required=True, help="plan.svg or plan.png")
    config_arg(plot)
    state_arg(plot)
    cal = cmds.command("calibrate", _calibrate, "robot 2's base from points touched by both robots")
    file_arg(cal, "file", help="points file: [[point]] r1 = [x, y, z], r2 = [x, y, z]")


def _config_check(args: argparse.Namespace) -> int:
    from gateway.daemon.service import read_token_file

    cfg = config_mod.load(args.file)
    _, problems = read_token_file(cfg)  # a token file `serve` would refuse is a problem here
    if problems:
        raise ConfigError(cfg.source, problems)
    found = config_mod.notes(cfg)
    if args.json:
        print_json(
            {
                "ok": True,
                "source": cfg.source,
                "cell": cfg.name,
                "robots": [r.name for r in cfg.robots],
                "notes": found,
            }
        )
    else:
        print(f"{cfg.source}: ok ({cfg.name}, robots {', '.join(r.name for r in cfg.robots)})")
        for note in found:
            print(f"{cfg.source}: note: {note}")
    return ExitCode.OK


def _plan(args: argparse.Namespace) -> int:
    return _planned(args, plot_to=None)


def _plot(args: argparse.Namespace) -> int:
    from gateway.geometry.plot import output_path

    output_path(args.output)  # a plot that cannot be written is refused before any work
    if args.file == "run":
        try:
            args.run_id = None if args.run_id is None else int(args.run_id)
        except ValueError:
            return problem(args, f"plot run: {args.run_id!r} is not a run id")
        return _plot_run(args)
    if args.file == "workspace":
        if args.run_id is None:
            return problem(args, "plot workspace needs a task file")
        return _plot_workspace(args, args.run_id)
    if args.run_id is not None:
        return problem(args, f"plot {args.file}: a run id goes with 'plot run ID'")
    return _planned(args, plot_to=args.output)


def _plot_workspace(args: argparse.Namespace, task_file: str) -> int:
    """The task's conflict map (`plot workspace TASK`, or `plot TASK`)."""
    from gateway.geometry.workspace import taskfile
    from gateway.geometry.workspace.plan import plan_workspace
    from gateway.geometry.workspace.plot import plot_workspace
    from gateway.geometry.workspace.task import TaskError

    cell = config_mod.load_cell(args.config)[0]
    task = taskfile.load(task_file)
    try:
        plan = plan_workspace(cell, task)
    except TaskError as exc:
        return problem(args, str(exc), details={"problems": exc.problems})
    out = plot_workspace(plan, args.output)
    print_record(args, {"ok": True, "task": task.name, "plot": str(out)})
    return ExitCode.OK


def _plot_run(args: argparse.Namespace) -> int:
    from gateway.run.carry.plot import plot_run
    from gateway.run.journal import Journal, JournalError, JournalFailed
    from protocol.errors import CellsyncError

    if args.run_id is None:
        return problem(args, "plot run needs a run id")
    try:
        journal = Journal.in_dir(args.state_dir)
    except JournalFailed as exc:
        return problem(args, str(exc), ExitCode.FAILED)
    try:
        with journal:
            tolerance = _tolerance(journal, args.run_id)
            out = plot_run(journal, args.run_id, args.output, tolerance)
    except JournalError as exc:
        failed = isinstance(exc, JournalFailed)
        return problem(args, str(exc), ExitCode.FAILED if failed else ExitCode.BAD_INPUT)
    except CellsyncError as exc:
        return problem(args, str(exc))
    print_record(args, {"ok": True, "run": args.run_id, "plot": str(out)})
    return ExitCode.OK


def _tolerance(journal: Any, run_id: int) -> float | None:
    """The run's linkage tolerance, from the move file it was planned from."""
    from gateway.geometry.carry import movefile
    from protocol.errors import CellsyncError

    try:
        return movefile.loads(journal.run(run_id).move_file).settings.linkage_tolerance_mm
    except CellsyncError:  # a move file this version cannot read: no tolerance line
        return None


def _planned(args: argparse.Namespace, plot_to: str | None) -> int:

    from gateway.geometry.carry import movefile, planner

    cell = config_mod.load_cell(args.config)[0]
    if _is_task_file(args.file):
        return _planned_task(args, cell) if plot_to is None else _plot_workspace(args, args.file)
    req = movefile.load(args.file)
    try:
        result = planner.plan(cell, req)
    except planner.PlanError as exc:
        where = {"move": exc.move, "point": exc.point, "robot": exc.robot}
        text = str(exc) if args.json else f"{args.file}: {exc}"
        return problem(args, text, details=where)
    summary: dict[str, Any] = {"ok": True, "object": req.name, **result.summary()}
    if plot_to is not None:
        from gateway.geometry.plot import plot

        summary["plot"] = str(
            plot(cell, result, plot_to, f"{req.name}: {result.segments} segments")
        )
    print_record(args, summary)
    return ExitCode.OK


def _is_task_file(path: str) -> bool:
    from gateway.config.tomlreader import read_toml
    from gateway.geometry.workspace.taskfile import is_task

    return is_task(read_toml(path))


def _planned_task(args: argparse.Namespace, cell: config_mod.CellConfig) -> int:
    from gateway.geometry.workspace import taskfile
    from gateway.geometry.workspace.plan import plan_workspace
    from gateway.geometry.workspace.task import TaskError

    task = taskfile.load(args.file)
    try:
        plan = plan_workspace(cell, task)
    except TaskError as exc:
        return problem(args, str(exc), details={"problems": exc.problems})
    print_record(args, {"ok": True, **plan.summary()})
    return ExitCode.OK


def _calibrate(args: argparse.Namespace) -> int:

    from gateway.geometry import calibrate

    p1, p2, tol = calibrate.load_points(args.file)
    try:
        result = calibrate.fit(p1, p2, tol)
    except calibrate.CalibrationRefused as exc:
        out: dict[str, Any] = {"ok": False, "error": str(exc)}
        if exc.result is not None:
            out.update(exc.result.as_json())
        extra = {k: v for k, v in out.items() if k not in ("ok", "error")}
        text = str(exc) if args.json else f"calibration refused: {exc}"
        return problem(args, text, details=extra)
    if args.json:
        print_json({"ok": True, **result.as_json()})
    else:
        b = result.as_json()["base"]
        print(
            f"robot 2 base in robot 1's frame: x={b['x']} y={b['y']} z={b['z']} alpha={b['alpha']}"
        )
        print("residuals (mm): " + ", ".join(f"{r:.3f}" for r in result.residuals))
    return ExitCode.OK
