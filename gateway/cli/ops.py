"""The ops commands: status, stop, reset, teach and jog, clients of the daemon's control
API. Each prints a readable view on a terminal and JSON with --json."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import sys
import textwrap
from collections.abc import Awaitable, Callable, Mapping, Sequence
from typing import Any

from drivers.link import ControllerLink, LinkState
from gateway.cli.args import Commands, config_arg, daemon_args, file_arg
from gateway.cli.connect import ask, daemon_running, endpoint_or_fail, follow, guard
from gateway.cli.output import ExitCode, fail, human, print_json
from gateway.config.tomlreader import read_text
from gateway.daemon.client import Client, Endpoint, events
from gateway.daemon.jogcaps import JogMode
from gateway.errors import ApiCode
from gateway.run import stopreset

# status --watch shows poses again this often even when no event came (they move)
WATCH_REFRESH_S = 1.0
WATCH_RETRY_S = 1.0  # status --watch asks for a daemon that went away this often
STANDALONE_CONFIG = (
    "with no daemon running: the cell file whose controllers to reach directly (without "
    "it, the command needs the daemon)"
)

Show = Callable[[Any], None]  # a result on a terminal
# What a recovery command does to the cell's links itself when no daemon runs.
Standalone = Callable[[Mapping[str, ControllerLink], Sequence[str]], Awaitable[Mapping[str, Any]]]

JOG_FRAMES = tuple(f.value for f in JogMode)


def register(cmds: Commands) -> None:
    st = cmds.command(
        "status", _status, "both robots, their links and lines, the privilege, the run"
    )
    st.add_argument("--watch", action="store_true", help="keep showing it, as it changes")
    config_arg(st, STANDALONE_CONFIG)
    stop = cmds.command("stop", _stop, "stop all motion now (the arms brake, a run ends)")
    stop.add_argument("robots", nargs="*", help="default: every robot")
    config_arg(stop, STANDALONE_CONFIG)
    jog = cmds.command(
        "jog", _jog, "move a robot (steps or hold-to-run), or the carried object (--linked)"
    )
    _jog_args(jog)
    reset = cmds.command("reset", _reset, "clear latched faults once their cause is cleared")
    reset.add_argument("robots", nargs="*", help="default: every robot")
    config_arg(reset, STANDALONE_CONFIG)
    teach = cmds.command("teach", _teach, "record where the robots stand under a name")
    teach.add_argument("name", nargs="?", help="omit to list what is taught")
    teach.add_argument("--robot", action="append", help="only this robot (repeatable)")
    teach.add_argument("--grasps", action="store_true", help="print as [[grasp]] tables")
    for p in (st, stop, jog, reset, teach):
        daemon_args(p)


def _jog_args(jog: argparse.ArgumentParser) -> None:
    jog.add_argument("robot", nargs="?", help="the robot (none with --linked)")
    how = jog.add_mutually_exclusive_group()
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
    jog.add_argument(
        "--linked",
        action="store_true",
        help="move the carried object: both robots together, through the planner "
        "(with --by/--angle: a step; with --hold: hold-to-run in the cell frame)",
    )
    jog.add_argument(
        "--frame",
        choices=JOG_FRAMES,
        default=JOG_FRAMES[1],
        help="--hold: the frame the keys move in (default world)",
    )
    jog.add_argument(
        "--speed",
        type=float,
        default=10.0,
        help="deg/s or mm/s (default 10); never clamped: over a cap is refused",
    )
    jog.add_argument("--yaw-speed", type=float, default=10.0, help="--hold: deg/s of yaw keys")
    jog.add_argument(
        "--by",
        nargs=3,
        type=float,
        metavar=("DX", "DY", "DZ"),
        help="--linked: move the object by this, mm, cell frame",
    )
    jog.add_argument(
        "--angle",
        type=float,
        default=0.0,
        help="--linked: turn it about its middle, deg (counter-clockwise)",
    )
    file_arg(jog, "--object", help="--linked: its move file (default: the latest run's)")


# ---------------------------------------------------------------- the commands


def _status(args: argparse.Namespace) -> int:
    ep = endpoint_or_fail(args)
    if isinstance(ep, ExitCode):
        return ep
    if args.watch:
        return guard(args, watch(args, ep))
    if args.config and not daemon_running(ep):
        return _status_of_the_cell(args)
    code, st = ask(args, ep, "status", {})
    if code is not ExitCode.OK:
        return code
    return _show_status(args, st)


def _show_status(args: argparse.Namespace, st: dict[str, Any]) -> int:
    """The status as JSON or text; exit 0 when the cell is ready, 1 when it is not (so a
    script or a health check can tell)."""
    if args.json:
        print_json(st)
    else:
        print(status_view(st))
    return ExitCode.OK if st.get("ready") else ExitCode.FAILED


def _status_of_the_cell(args: argparse.Namespace) -> int:
    """status with no daemon: the controllers and the I/O module of --config, asked
    directly (nobody holds a privilege, no run is the daemon's)."""
    from drivers.errors import IoError
    from gateway.config import load_cell
    from gateway.daemon.status import cell_status
    from gateway.run.iomap import IoMap, make_io

    cfg = load_cell(args.config)[0]
    if args.log_level not in ("debug", "info"):
        # each link's failed connects would be logged as warnings before the table: the
        # table says why each link is down (link_error), once
        logging.getLogger("link").setLevel(logging.ERROR)

    async def look() -> dict[str, Any]:
        io = make_io(cfg) if cfg.io is not None else None
        async with stopreset.reachable(cfg) as cell:
            try:
                if io is not None:
                    with contextlib.suppress(IoError):  # status says the module is down
                        await io.open()
                iomap = IoMap.from_config(cfg) if io is not None else None
                ready = all(lk.state is LinkState.READY for lk in cell.links.values())
                return await cell_status(cfg, cell.links, io, iomap, ready=ready)
            finally:
                if io is not None:
                    await io.close()

    return _show_status(args, asyncio.run(look()))


def _stop(args: argparse.Namespace) -> int:
    def show(result: Any) -> None:
        stopped = ", ".join(result["stopped"]) or "none"
        unreachable = ", ".join(result["unreachable"]) or "none"
        print(f"stopped: {stopped}; unreachable: {unreachable}")

    return _request(args, "stop", {"robots": args.robots}, show, standalone=stopreset.stop)


def _reset(args: argparse.Namespace) -> int:
    def show(result: Any) -> None:
        print(f"reset: {', '.join(result['reset']) or 'none'}")
        for robot, why in result["refused"].items():
            print(f"  {robot}: {why}")

    return _request(args, "reset", {"robots": args.robots}, show, standalone=stopreset.reset)


def _teach(args: argparse.Namespace) -> int:
    def show(result: Any) -> None:
        records = result["robots"] if args.name else result
        if args.grasps and args.name:  # ready to paste into a move file
            import tomli_w

            grasps = [
                {
                    "robot": robot,
                    "pose": [round(v, 3) for v in rec["pose"]],
                    "q4": round(rec["joints"][3], 3),
                }
                for robot, rec in records.items()
            ]
            print(tomli_w.dumps({"grasp": grasps}), end="")
        elif args.name:
            print(f"taught {args.name}:")
            print("\n".join(taught_lines(records)))
        elif not records:
            print("no taught positions yet: `cellsync teach NAME` records where the robots stand")
        else:
            for name, robots in sorted(records.items()):
                print(f"{name}:")
                print("\n".join(taught_lines(robots)))

    if args.name:
        return _request(args, "teach", {"name": args.name, "robots": args.robot}, show)
    return _request(args, "taught", {}, show)


def taught_lines(robots: dict[str, Any]) -> list[str]:
    """Each robot of a taught position: when, where (x y z yaw), its joints; 80 columns."""
    out = []
    for robot, rec in sorted(robots.items()):
        when = human(rec.get("at"), "taught_at").rsplit(" ", 1)[0] if rec.get("at") else "-"
        pose = " ".join(f"{v:.2f}" for v in rec["pose"])
        joints = " ".join(f"{v:.2f}" for v in rec["joints"])
        out.append(f"  {robot} ({when}): at {pose}")
        out.append(f"  {' ' * len(robot)}   joints {joints}")
    return out


def _jog(args: argparse.Namespace) -> int:
    problem = _jog_usage(args)
    if problem is not None:
        return fail(args, ApiCode.BAD_REQUEST, problem)
    ep = endpoint_or_fail(args)
    if isinstance(ep, ExitCode):
        return ep
    if args.hold:
        from gateway.cli.keyhold import hold

        return guard(args, hold(args, ep))
    if args.linked:
        return _linked(args, ep)
    params: dict[str, Any] = {"robot": args.robot, "speed": args.speed}
    if args.joint:
        axis = args.joint[0]
        if axis != int(axis):
            return fail(args, ApiCode.BAD_REQUEST, f"--joint: AXIS is 1 to 4, got {axis:g}")
        params.update(mode=JogMode.JOINT, axis=int(axis), delta=args.joint[1])
    elif args.world:
        params.update(mode=JogMode.WORLD, by=list(args.world))
    else:
        params.update(mode=JogMode.TOOL, by=list(args.tool))
    return _one(args, ep, "jog", params, _say_jog)


def _say_jog(result: dict[str, Any]) -> None:
    said = f"{result['robot']}: jog started"
    if result.get("replaced"):  # the step in progress ends where the arm is now
        said += f" (it replaces the jog in progress: {result['replaced']})"
    print(said)


def _jog_usage(args: argparse.Namespace) -> str | None:
    """What is wrong with a jog's arguments (argparse cannot say it all), or None."""
    steps = [name for name in ("joint", "world", "tool") if getattr(args, name)]
    if args.linked:
        if args.robot:
            return "--linked moves the carried object: name no robot"
        if steps:
            return f"--linked moves the object in the cell frame: not with --{steps[0]}"
        if not args.hold and not (args.by or args.angle):
            return "--linked needs --by and/or --angle (a step), or --hold"
        return None
    if not args.robot:
        return "jog: name the robot (or --linked for the carried object)"
    if not steps and not args.hold:
        return "jog: one of --joint, --world, --tool, --hold (or --linked)"
    if args.by or args.angle or args.object:
        return "--by, --angle and --object go with --linked"
    return None


def _linked(args: argparse.Namespace, ep: Endpoint) -> int:
    params: dict[str, Any] = {"speed": args.speed}
    if args.by:
        params["by"] = list(args.by)
    if args.angle:
        params["angle"] = args.angle
    if args.object:
        params["object"] = read_text(args.object)
    return follow(args, ep, "jog_linked", params)


# ---------------------------------------------------------------- helpers


def _request(
    args: argparse.Namespace,
    method: str,
    params: dict[str, Any],
    show: Show,
    standalone: Standalone | None = None,
) -> int:
    """One request to the daemon; with no daemon running, ``standalone`` (if the command
    has one) acts on the cell in --config directly: recovery must not need the daemon."""
    ep = endpoint_or_fail(args)
    if isinstance(ep, ExitCode):
        return ep
    if standalone is not None and args.config and not daemon_running(ep):
        return _on_the_cell(args, standalone, show)
    return _one(args, ep, method, params, show)


def _on_the_cell(args: argparse.Namespace, action: Standalone, show: Show) -> int:
    """``action`` on the cell's own links: every controller that can be reached."""
    from gateway.config import load_cell

    cfg = load_cell(args.config)[0]
    names = [r.name for r in cfg.robots]
    unknown = [r for r in args.robots if r not in names]
    if unknown:
        return fail(
            args,
            ApiCode.BAD_REQUEST,
            f"robots: some of {', '.join(names)}, got {', '.join(unknown)}",
        )

    async def act() -> dict[str, Any]:
        async with stopreset.reachable(cfg) as cell:
            return dict(await action(cell.links, args.robots or names))

    result = asyncio.run(act())
    if args.json:
        print_json(result)
    else:
        show(result)
    return ExitCode.OK


def _one(
    args: argparse.Namespace, ep: Endpoint, method: str, params: dict[str, Any], show: Show
) -> int:
    """One request; its result as JSON (--json) or through ``show``."""
    code, result = ask(args, ep, method, params)
    if code is not ExitCode.OK:
        return code
    if args.json:
        print_json(result)
    else:
        show(result)
    return ExitCode.OK


STATUS_WIDTH = 80  # the status fits a terminal of this many columns


def status_view(st: dict[str, Any]) -> str:
    """The status as text that fits STATUS_WIDTH columns: a header that says whether the
    cell is ready and, if not, why; a line per robot, then its pose and joints, or why
    its link is down; the module, the privilege, the run."""
    robots = st["robots"]
    io = st.get("io")
    if st["ready"]:
        head = f"cell {st['cell']}: READY"
    else:
        why = [f"{r['name']} {r['link']}" for r in robots if r["link"] != "ready"]
        if io is not None and io.get("state") != "ready":
            why.append(f"I/O module {io.get('state')}")
        head = f"cell {st['cell']}: NOT READY" + (f" ({', '.join(why)})" if why else "")
    out = [head, f"{'robot':<8}{'link':<12}{'mode':<10}{'arm':<7}{'go A/B':<9}{'done':<6}flags"]
    for r in robots:
        lines = r.get("lines") or {}
        flags = [f for f in r.get("flags") or [] if f != "LEFTY"]
        arm = r.get("arm") or "-"
        go = f"{_level(lines.get('go_a'))}/{_level(lines.get('go_b'))}"
        out.append(
            f"{r['name']:<8}{r['link']:<12}{r.get('mode') or '-':<10}{arm:<7}{go:<9}"
            f"{_level(lines.get('done')):<6}{' '.join(flags) or '-'}"
        )
        if r.get("pose") is not None:
            pose = " ".join(f"{v:.1f}" for v in r["pose"])
            joints = " ".join(f"{v:.1f}" for v in r.get("joints") or [])
            out.append(f"  at {pose} (x y z yaw)   joints {joints}")
        cause = r.get("link_error") or r.get("state_error")
        if cause:
            out.extend(_wrapped(f"  {r['link']}: {cause}"))
    if io is not None:
        state = f"I/O module {io['backend']}: {io['state']}"
        out.extend(_wrapped(state + (f": {io['error']}" if io.get("error") else "")))
    grant = st.get("privilege")
    out.append(f"privilege: {grant['detail']}" if grant else "privilege: free")
    run = st.get("run")
    if run:
        out.append(
            f"run {run['run']} ({run['mode']}, by {run['by']}): segment {run['segment']} "
            f"of {run['of']}"
        )
    return "\n".join(out)


def _wrapped(text: str) -> list[str]:
    return textwrap.wrap(text, STATUS_WIDTH, subsequent_indent="    ") or [text]


def _level(v: bool | None) -> str:
    return "-" if v is None else "on" if v else "off"


async def watch(args: argparse.Namespace, ep: Endpoint) -> int:
    """status, shown again at every event from the daemon (and every second for poses): a
    live view on a terminal, else the status at each change (JSON lines with --json).
    When the daemon goes away (a restart) it says so and waits for it: Ctrl-C quits. A
    daemon that cannot be reached at the start is an error (exit 3), not a wait."""
    live = None
    if not args.json and sys.stdout.isatty():
        from rich.live import Live

        live = Live(auto_refresh=False)
        live.start()

    def show(st: dict[str, Any] | None) -> None:
        from rich.text import Text

        gone = "the daemon is not reachable: waiting for it to come back (Ctrl-C quits)"
        if live is not None:
            live.update(Text(gone if st is None else status_view(st)), refresh=True)
        elif args.json:
            print_json(
                {"ok": False, "code": "unreachable", "error": gone, "waiting": True}
                if st is None
                else st
            )
        else:
            print(gone if st is None else status_view(st) + "\n", flush=True)

    try:
        await _watch_session(ep, show, first=True)
        while True:
            show(None)
            await asyncio.sleep(WATCH_RETRY_S)  # the pace of asking for a daemon that is gone
            await _watch_session(ep, show, first=False)
    finally:
        if live is not None:
            live.stop()


async def _watch_session(
    ep: Endpoint, show: Callable[[dict[str, Any] | None], None], first: bool
) -> None:
    """One connection's watch, until the daemon goes away. The first one's connection
    failure is raised (nothing was ever watched); a later one's is the daemon still gone."""
    try:
        stream = events(ep)
        await anext(stream)  # subscribed
    except (OSError, TimeoutError, StopAsyncIteration) as exc:
        if first:  # (an end of stream at once is as much a daemon not reachable)
            raise ConnectionError(str(exc) or "the daemon closed the connection") from exc
        return
    pending = asyncio.ensure_future(anext(stream))
    try:
        async with Client(ep) as client:
            while True:
                show(await client.call("status"))
                done, _ = await asyncio.wait({pending}, timeout=WATCH_REFRESH_S)
                if done:
                    try:
                        pending.result()
                    except StopAsyncIteration:
                        return  # the daemon went away
                    pending = asyncio.ensure_future(anext(stream))
    except (OSError, TimeoutError):
        return  # the connection broke: the daemon went away
    finally:
        pending.cancel()
