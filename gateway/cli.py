"""The `cellsync` command.

Exit codes, the same for every subcommand:
  0  done
  1  the operation failed (a controller refused, a link was lost, a fault)
  2  bad input: usage, configuration, plan; nothing was sent to any controller
  3  a controller or the daemon could not be reached
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import sys
from collections.abc import Sequence
from typing import Any

import structlog

from drivers.errors import LinkError
from gateway import config as config_mod
from gateway import logs
from gateway.errors import ConfigError
from protocol.errors import CellsyncError

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_UNREACHABLE = 3

log = structlog.get_logger("cli")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cellsync",
        description="Synchronized motion for two Cobra s600 robots (not a safety device).",
    )
    p.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser("demo", help="run the demo on an in-process simulated cell")
    demo.add_argument("--config", help="cell file (default: the packaged simulated cell)")
    demo.add_argument("--json", action="store_true", help="print one JSON object")

    sim = sub.add_parser("sim", help="serve a simulated cell until stopped")
    sim.add_argument("--config", help="cell file (default: the packaged simulated cell)")
    sim.add_argument(
        "--ephemeral", action="store_true", help="bind free ports instead of the configured ones"
    )
    sim.add_argument("--scan-ms", type=float, help="every controller's I/O scan period (0: none)")
    sim.add_argument("--json", action="store_true", help="say where it listens as one JSON line")

    bench = sub.add_parser("bench", help="measurements, printed as JSON")
    bench_sub = bench.add_subparsers(dest="bench_command", required=True, metavar="WHAT")
    b_io = bench_sub.add_parser("io", help="raw round trips of the configured I/O backend")
    b_io.add_argument("--samples", type=int, default=2000)
    b_sync = bench_sub.add_parser("sync", help="short segments through the lockstep engine")
    b_sync.add_argument("--segments", type=int, default=1000)
    b_plan = bench_sub.add_parser("plan", help="plan and validate a 10,000-segment carry")
    b_plan.add_argument("--segments", type=int, default=10_000)
    b_plan.add_argument("--repeat", type=int, default=11)
    b_carry = bench_sub.add_parser("carry", help="the same carry in lockstep and timed mode")
    b_carry.add_argument("--move", help="move file (default: the demo's bar, finely cut)")
    b_daemon = bench_sub.add_parser("daemon", help="the daemon's start-up, memory and idle CPU")
    b_daemon.add_argument("--seconds", type=float, default=30.0)
    for b in (b_io, b_sync, b_plan, b_carry, b_daemon):
        b.add_argument("--config", help="cell file (default: a simulated cell, scan period 0)")
        b.add_argument("--json", action="store_true", help="JSON (the only output format)")

    pl = sub.add_parser("plan", help="plan and validate a cooperative carry (move file)")
    pl.add_argument("file")
    pl.add_argument("--config", help="cell file (default: the packaged simulated cell)")
    pl.add_argument("--json", action="store_true")

    pt = sub.add_parser("plot", help="draw a plan's top view (SVG or PNG)")
    pt.add_argument("file")
    pt.add_argument("-o", "--output", required=True, help="plan.svg or plan.png")
    pt.add_argument("--config", help="cell file (default: the packaged simulated cell)")
    pt.add_argument("--json", action="store_true")

    cal = sub.add_parser("calibrate", help="robot 2's base from points touched by both robots")
    cal.add_argument("file", help="points file: [[point]] r1 = [x, y, z], r2 = [x, y, z]")
    cal.add_argument("--json", action="store_true")

    run_p = sub.add_parser("run", help="run a cooperative carry, or resume one")
    run_sub = run_p.add_subparsers(dest="run_command", required=True, metavar="WHAT")
    carry_p = run_sub.add_parser("carry", help="plan, check and carry an object (move file)")
    carry_p.add_argument("file")
    carry_p.add_argument("--mode", choices=["lockstep", "timed"], default="lockstep")
    carry_p.add_argument("--block", type=int, default=20, help="segments per checkpoint (timed)")
    rstop_p = run_sub.add_parser("stop", help="stop the run at its next segment boundary")
    rstop_p.add_argument("--json", action="store_true")
    resume_p = run_sub.add_parser("resume", help="continue a run that stopped on a fault")
    resume_p.add_argument("id", type=int)
    resume_p.add_argument("--mode", choices=["lockstep", "timed"], help="default: the run's own")
    resume_p.add_argument("--block", type=int, default=20)
    runs_p = sub.add_parser("runs", help="the run journal")
    runs_p.add_argument("action", nargs="?", choices=["list", "show"], default="list")
    runs_p.add_argument("id", nargs="?", type=int)
    for p_ in (carry_p, resume_p, rstop_p):
        _daemon_args(p_)
    for p_ in (carry_p, resume_p, runs_p):
        p_.add_argument("--config", help="cell file (default: the packaged simulated cell)")
        p_.add_argument("--state-dir", help="where the journal lives (default: $STATE_DIRECTORY)")
        p_.add_argument("--json", action="store_true")

    serve = sub.add_parser("serve", help="run the daemon (systemd Type=notify)")
    serve.add_argument("--config", required=True, help="cell file, e.g. /etc/cellsync/cell.toml")
    serve.add_argument("--json", action="store_true", help="JSON log lines even on a terminal")
    serve.add_argument(
        "--state-dir", help="journal and taught positions (default: $STATE_DIRECTORY)"
    )
    st_p = sub.add_parser(
        "status", help="both robots, their links and lines, the privilege, the run"
    )
    st_p.add_argument("--watch", action="store_true", help="keep showing it, as it changes")
    stop_p = sub.add_parser("stop", help="stop all motion now (the arms brake, a run ends)")
    stop_p.add_argument("robots", nargs="*", help="default: every robot")
    jog_p = sub.add_parser(
        "jog", help="move a robot (steps or hold-to-run), or the carried object (--linked)"
    )
    jog_p.add_argument("robot", nargs="?", help="the robot (none with --linked)")
    how = jog_p.add_mutually_exclusive_group()
    how.add_argument(
        "--joint",
        nargs=2,
        type=float,
        metavar=("AXIS", "DELTA"),
        help="joint AXIS (1-4) by DELTA deg (mm for joint 3)",
    )
    how.add_argument(
        "--world",
        nargs=4,
        type=float,
        metavar=("DX", "DY", "DZ", "DYAW"),
        help="the tool in a straight line in the robot's frame, mm and deg",
    )
    how.add_argument(
        "--tool",
        nargs=4,
        type=float,
        metavar=("DX", "DY", "DZ", "DYAW"),
        help="the same along the tool's own x and y (z up)",
    )
    how.add_argument(
        "--hold",
        action="store_true",
        help="hold-to-run on this terminal: moves only while a key is held",
    )
    jog_p.add_argument(
        "--linked",
        action="store_true",
        help="move the carried object: both robots together, through the planner "
        "(with --by/--angle: a step; with --hold: hold-to-run in the cell frame)",
    )
    jog_p.add_argument(
        "--frame",
        choices=["joint", "world", "tool"],
        default="world",
        help="--hold: the frame the keys move in (default world)",
    )
    jog_p.add_argument(
        "--speed",
        type=float,
        default=10.0,
        help="deg/s or mm/s (default 10); never clamped: over a cap is refused",
    )
    jog_p.add_argument("--yaw-speed", type=float, default=10.0, help="--hold: deg/s of yaw keys")
    jog_p.add_argument(
        "--by",
        nargs=3,
        type=float,
        metavar=("DX", "DY", "DZ"),
        help="--linked: move the object by this, mm, cell frame",
    )
    jog_p.add_argument(
        "--angle",
        type=float,
        default=0.0,
        help="--linked: turn it about its middle, deg (counter-clockwise)",
    )
    jog_p.add_argument("--object", help="--linked: its move file (default: the latest run's)")
    reset_p = sub.add_parser("reset", help="clear latched faults once their cause is cleared")
    reset_p.add_argument("robots", nargs="*", help="default: every robot")
    teach_p = sub.add_parser("teach", help="record where the robots stand under a name")
    teach_p.add_argument("name", nargs="?", help="omit to list what is taught")
    teach_p.add_argument("--robot", action="append", help="only this robot (repeatable)")
    teach_p.add_argument("--grasps", action="store_true", help="print as [[grasp]] tables")
    serve.add_argument(
        "--runtime-dir", help="the control socket's directory (default: $RUNTIME_DIRECTORY)"
    )
    for p_ in (st_p, stop_p, jog_p, teach_p, reset_p):
        _daemon_args(p_)
        p_.add_argument("--json", action="store_true")

    comp = sub.add_parser("completion", help="print a shell completion script")
    comp.add_argument("shell", choices=["bash", "zsh", "tcsh"])
    comp.add_argument("--json", action="store_true", help='{"shell", "script"} as one object')

    cfg = sub.add_parser("config", help="configuration tools")
    cfg_sub = cfg.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    check = cfg_sub.add_parser("check", help="validate a cell file completely")
    check.add_argument("file")
    check.add_argument("--json", action="store_true")
    return p


def _daemon_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--runtime-dir", help="the daemon's socket directory (default: $RUNTIME_DIRECTORY)"
    )
    p.add_argument("--connect", metavar="HOST:PORT", help="the daemon's loopback TCP listener")
    p.add_argument("--token-file", help="with --connect: the token (default: $CELLSYNC_TOKEN)")


def _load(path: str | None) -> config_mod.CellConfig:
    return config_mod.load(path) if path else config_mod.load_default_sim()


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logs.configure(sys.stderr, args.log_level)
    try:
        if args.command == "demo":
            return _demo(args)
        if args.command == "sim":
            return _sim(args)
        if args.command == "config":
            return _config_check(args)
        if args.command == "bench":
            return _bench(args)
        if args.command in ("plan", "plot"):
            return _plan(args)
        if args.command == "calibrate":
            return _calibrate(args)
        if args.command == "run":
            return _run(args)
        if args.command == "runs":
            return _runs(args)
        if args.command == "serve":
            return _serve(args)
        if args.command in ("status", "stop", "jog", "teach", "reset"):
            from gateway import ops

            return ops.command(args)
        if args.command == "completion":
            return _completion(args)
    except ConfigError as exc:
        if getattr(args, "json", False):
            _print_json({"ok": False, "source": exc.source, "problems": exc.problems})
        else:
            print(f"cellsync: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return EXIT_FAILED
    return EXIT_BAD_INPUT  # pragma: no cover - argparse rejects unknown commands


def _print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, sort_keys=True) + "\n")
    sys.stdout.flush()


def _config_check(args: argparse.Namespace) -> int:
    cfg = config_mod.load(args.file)
    if args.json:
        _print_json(
            {
                "ok": True,
                "source": cfg.source,
                "cell": cfg.name,
                "robots": [r.name for r in cfg.robots],
            }
        )
    else:
        print(f"{cfg.source}: ok ({cfg.name}, robots {', '.join(r.name for r in cfg.robots)})")
    return EXIT_OK


def _demo(args: argparse.Namespace) -> int:
    from gateway.carry import load_cell
    from gateway.demo import run_demo  # the demo wiring imports the simulator

    cfg, text = load_cell(args.config)
    reports, carried = asyncio.run(run_demo(cfg, text))
    ok = all(r.connected and r.moved for r in reports) and carried.get("ok", False)
    if args.json:
        out: dict[str, Any] = {"cell": cfg.name, "ok": ok, "robots": [r.as_json() for r in reports]}
        out["carry"] = carried
        _print_json(out)
    else:
        print(f"cellsync demo on the simulated cell {cfg.name!r}")
        for r in reports:
            state = "ok" if r.connected and r.moved else f"FAILED: {r.error}"
            print(
                f"  {r.name}: connected={r.connected} moved={r.moved} "
                f"segments={r.segments_done} excursion={r.max_excursion_mm:.1f} mm  {state}"
            )
            print(f"      final joints {r.final_joints}")
        if carried.get("ok"):
            print(f"  carry: {carried['segments']} segments in lockstep; start skew p50/p99 "
                  f"{carried['skew_ms_p50']}/{carried['skew_ms_p99']} ms, idle gap p99 "
                  f"{carried['gap_ms_p99']} ms, grasp-distance error max "
                  f"{carried['grasp_error_mm_max']} mm, {carried['total_s']} s "
                  f"(plan minimum {carried['min_total_s']} s)")  # fmt: skip
        else:
            print(f"  carry: FAILED: {carried.get('error', 'not run')}")
    if not ok:
        return EXIT_UNREACHABLE if not all(r.connected for r in reports) else EXIT_FAILED
    return EXIT_OK


def _plan(args: argparse.Namespace) -> int:
    from gateway import movefile, planner

    cell = _load(args.config)
    req = movefile.load(args.file)
    try:
        result = planner.plan(cell, req)
    except planner.PlanError as exc:
        if args.json:
            _print_json({"ok": False, "error": str(exc), "move": exc.move, "point": exc.point,
                         "robot": exc.robot})  # fmt: skip
        else:
            print(f"cellsync: {args.file}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    summary: dict[str, Any] = {"ok": True, "object": req.name, **result.summary()}
    if args.command == "plot":
        from gateway.plot import plot

        summary["plot"] = str(
            plot(cell, result, args.output, f"{req.name}: {result.segments} segments")
        )
    if args.json:
        _print_json(summary)
    else:
        for key, value in summary.items():
            print(f"{key}: {value}")
    return EXIT_OK


def _run(args: argparse.Namespace) -> int:
    """Through the daemon when it runs (it owns the links); standalone otherwise."""
    from gateway import ops

    try:
        ep = ops.endpoint(args)
    except (OSError, ValueError) as exc:
        ops.report_error(args, "bad_request", str(exc))
        return EXIT_BAD_INPUT
    if ops.daemon_running(ep):
        return ops.run(args, ep)
    if args.run_command == "stop":
        ops.report_error(args, "unreachable", "no daemon runs: a standalone run stops with "
                         "Ctrl-C in its own terminal")  # fmt: skip
        return EXIT_UNREACHABLE
    return _run_standalone(args)


def _run_standalone(args: argparse.Namespace) -> int:
    from gateway import carry
    from gateway.journal import Journal
    from gateway.progress import reporter

    cfg, text = carry.load_cell(args.config)
    journal = Journal.in_dir(args.state_dir)
    mode = args.mode
    if mode is None:  # a resumed run goes on as it ran
        try:
            mode = journal.run(args.id).mode
        except CellsyncError as exc:
            _report_error(args, "refused", str(exc))
            return EXIT_BAD_INPUT
    options = carry.CarryOptions(mode=mode, block=args.block, expected_skew_ms=cfg.expected_skew_ms)
    view = reporter(args.json)
    runner = carry.Carry(cfg, journal, cell_text=text, options=options, emit=view)
    try:
        with view:
            if args.run_command == "carry":
                with open(args.file, encoding="utf-8") as f:
                    move = f.read()
                asyncio.run(runner.run(move))
            else:
                asyncio.run(runner.resume(args.id))
    except carry.CarryRefused as exc:
        _report_error(args, "refused", str(exc))
        return EXIT_BAD_INPUT
    except carry.CarryFault as exc:
        _report_error(args, "fault", str(exc), run=exc.run_id)
        return EXIT_FAILED
    except LinkError as exc:
        _report_error(args, "unreachable", str(exc))
        return EXIT_UNREACHABLE
    finally:
        journal.close()
    return EXIT_OK


def _report_error(args: argparse.Namespace, kind: str, text: str, **extra: Any) -> None:
    from gateway.ops import report_error

    report_error(args, kind, text, **extra)


def _runs(args: argparse.Namespace) -> int:
    from gateway.journal import Journal, JournalError

    journal = Journal.in_dir(args.state_dir)
    try:
        if args.action == "show":
            if args.id is None:
                raise JournalError("runs show needs a run id")
            row = journal.run(args.id)
            detail = {**row.as_json(), "segments_recorded": len(journal.segments(row.id)),
                      "last_completed": journal.last_completed(row.id)}  # fmt: skip
            if args.json:
                _print_json(detail)
            else:
                for key, value in detail.items():
                    print(f"{key}: {value}")
            return EXIT_OK
        rows = journal.runs()
        if args.json:
            _print_json([r.as_json() for r in rows])
        else:
            from rich.console import Console
            from rich.table import Table

            table = Table("id", "mode", "outcome", "segments", "from", "started by", "resumed from")
            for r in rows:
                table.add_row(str(r.id), r.mode, r.outcome, str(r.segments), str(r.first_segment),
                              r.started_by, str(r.resumed_from or ""))  # fmt: skip
            Console().print(table)
    except JournalError as exc:
        print(f"cellsync: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        journal.close()
    return EXIT_OK


def _calibrate(args: argparse.Namespace) -> int:
    from gateway import calibrate

    p1, p2, tol = calibrate.load_points(args.file)
    try:
        result = calibrate.fit(p1, p2, tol)
    except calibrate.CalibrationRefused as exc:
        out: dict[str, Any] = {"ok": False, "error": str(exc)}
        if exc.result is not None:
            out.update(exc.result.as_json())
        if args.json:
            _print_json(out)
        else:
            print(f"cellsync: calibration refused: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.json:
        _print_json({"ok": True, **result.as_json()})
    else:
        b = result.as_json()["base"]
        print(
            f"robot 2 base in robot 1's frame: x={b['x']} y={b['y']} z={b['z']} alpha={b['alpha']}"
        )
        print("residuals (mm): " + ", ".join(f"{r:.3f}" for r in result.residuals))
    return EXIT_OK


def _bench(args: argparse.Namespace) -> int:
    from gateway import bench

    if args.bench_command == "plan":
        _print_json(bench.bench_plan(_load(args.config), args.segments, args.repeat))
        return EXIT_OK
    if args.bench_command == "daemon":
        _print_json(asyncio.run(bench.bench_daemon(args.seconds)))
        return EXIT_OK
    if args.bench_command == "carry":
        from gateway.carry import CarryFault, CarryRefused, load_cell

        cell_cfg, text = load_cell(args.config)
        move = None
        if args.move:
            with open(args.move, encoding="utf-8") as f:
                move = f.read()
        try:
            result = asyncio.run(bench.bench_carry(cell_cfg if args.config else None, text, move))
        except (CarryFault, CarryRefused) as exc:
            _print_json({"ok": False, "error": str(exc)})
            return EXIT_FAILED
        _print_json(result)
        return EXIT_OK
    cfg = config_mod.load(args.config) if args.config else None
    if cfg is not None and cfg.io is None:
        raise ConfigError(cfg.source, ["io: the benchmarks need an [io] module"])

    async def measure(c: config_mod.CellConfig) -> dict[str, Any]:
        if args.bench_command == "io":
            return await bench.bench_io(c, args.samples)
        return await bench.bench_sync(c, args.segments)

    async def go() -> dict[str, Any]:
        if cfg is not None:
            return await measure(cfg)
        async with bench.simulated_cell_process(scan_ms=0.0) as sim_cfg:
            return await measure(sim_cfg)

    try:
        result = asyncio.run(go())
    except CellsyncError as exc:
        _print_json({"ok": False, "error": str(exc)})
        return EXIT_FAILED
    _print_json(result)
    return EXIT_OK


def _serve(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gateway.daemon import Daemon, check_daemon_config
    from gateway.ops import runtime_dir

    level = args.log_level if args.log_level != "warning" else "info"
    logs.configure(sys.stdout, level, json=True if args.json else None)
    cfg = config_mod.load(args.config)  # every problem named; the daemon does not start on any
    check_daemon_config(cfg)  # the group and the token file, before anything starts
    text = Path(args.config).read_text(encoding="utf-8")

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        state = Path(args.state_dir) if args.state_dir else None
        runtime = Path(runtime_dir(args.runtime_dir))
        daemon = Daemon(cfg, runtime, state_dir=state, cell_text=text)
        await daemon.run(stop)

    asyncio.run(main())
    return EXIT_OK


FILE_ARGS = {"file", "config", "move", "object", "token_file", "output"}
DIR_ARGS = {"state_dir", "runtime_dir"}


def _completion(args: argparse.Namespace) -> int:
    """The script for `source <(cellsync completion bash)` (or a completions directory)."""
    import shtab

    parser = _parser()
    parsers = [parser]
    while parsers:  # mark the arguments that name files and directories, at every level
        for action in parsers.pop()._actions:
            if isinstance(action, argparse._SubParsersAction):
                parsers.extend(action.choices.values())
            elif action.dest in FILE_ARGS:
                action.complete = shtab.FILE  # type: ignore[attr-defined]
            elif action.dest in DIR_ARGS:
                action.complete = shtab.DIRECTORY  # type: ignore[attr-defined]
    script = shtab.complete(parser, shell=args.shell)
    if args.json:
        _print_json({"shell": args.shell, "script": script})
    else:
        print(script)
    return EXIT_OK


def _sim(args: argparse.Namespace) -> int:
    from gateway import simwiring

    cfg = _load(args.config)
    scan = None if args.scan_ms is None else args.scan_ms / 1000.0

    async def serve() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        async with simwiring.SimulatedCell(cfg, ephemeral=args.ephemeral, scan_s=scan) as cell:
            if args.json:
                live = cell.config()
                _print_json({"cell": live.name, "io": None if live.io is None else
                             {"backend": live.io.backend, **live.io.params},
                             "robots": {r.name: {"host": r.host, "port": r.port}
                                        for r in live.robots}})  # fmt: skip
            else:
                for line in cell.describe():
                    print(line, flush=True)
            await stop.wait()

    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(serve())
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
