"""The ops commands: clients of the daemon's control API (status, stop, reset, teach, jog,
runs through the daemon). Each prints a readable view on a terminal and JSON with --json
(or off a terminal, for the run progress); exit codes as in gateway.cli.

Where the daemon is: --connect HOST:PORT (its loopback TCP listener, with the token from
--token-file or $CELLSYNC_TOKEN), else the unix socket in --runtime-dir, else
$RUNTIME_DIRECTORY (as systemd sets it), else /run/cellsync for root, else a per-user
directory.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from pathlib import Path
from typing import Any

from gateway.api import ApiError, Client, Endpoint, call, events

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_UNREACHABLE = 3
# status --watch shows poses again this often even when no event came (they move)
WATCH_REFRESH_S = 1.0
# The daemon answers these codes before anything was sent to a controller: bad input.
BAD_INPUT_CODES = ("bad_request", "bad_version", "unknown_method", "speed_cap")
RUN_END_EVENTS = ("run.done", "run.fault", "run.stopped", "run.aborted")


class Unreachable(Exception):
    """The daemon cannot be reached (no socket, refused, timed out, bad token)."""


def runtime_dir(given: str | None) -> str:
    if given:
        return given
    if os.environ.get("RUNTIME_DIRECTORY"):
        return os.environ["RUNTIME_DIRECTORY"].split(":")[0]
    if os.getuid() == 0:
        return "/run/cellsync"
    base = os.environ.get("XDG_RUNTIME_DIR") or f"/tmp/cellsync-{os.getuid()}"  # per user, 0750
    return f"{base}/cellsync"


def endpoint(args: argparse.Namespace) -> Endpoint:
    """Where this command reaches the daemon (ValueError names what is wrong)."""
    connect = getattr(args, "connect", None) or os.environ.get("CELLSYNC_CONNECT")
    if not connect:
        return Endpoint.unix(runtime_dir(getattr(args, "runtime_dir", None)))
    host, _, port = connect.rpartition(":")
    host = host.strip("[]")
    if not host or not port.isdigit():
        raise ValueError(f"--connect: HOST:PORT, got {connect!r}")
    token_file = getattr(args, "token_file", None)
    if token_file:
        token = Path(token_file).read_text(encoding="utf-8").strip()
    else:
        token = os.environ.get("CELLSYNC_TOKEN", "")
    if not token:
        raise ValueError("--connect needs the daemon's token: --token-file or $CELLSYNC_TOKEN")
    return Endpoint(tcp=(host, int(port)), token=token)


def daemon_running(ep: Endpoint) -> bool:
    """A run goes through the daemon when one is there (it owns the links)."""
    return ep.tcp is not None or (ep.path is not None and ep.path.exists())


def print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, sort_keys=True) + "\n")
    sys.stdout.flush()


def report_error(args: argparse.Namespace, code: str, text: str, **extra: Any) -> None:
    if getattr(args, "json", False) or not sys.stdout.isatty():
        print_json({"ok": False, "code": code, "error": text, **extra})
    else:
        print(f"cellsync: {code}: {text}", file=sys.stderr)


def api_exit(exc: ApiError) -> int:
    """The exit code of a daemon's error: nothing was sent (bad input), the daemon would
    not serve us, or the operation failed."""
    if exc.code == "unauthorized":
        return EXIT_UNREACHABLE
    return EXIT_BAD_INPUT if exc.code in BAD_INPUT_CODES else EXIT_FAILED


def ask(args: argparse.Namespace, ep: Endpoint, method: str, params: dict[str, Any]
        ) -> tuple[int, Any]:  # fmt: skip
    """One request: (EXIT_OK, result), or (exit code, None) with the error reported."""
    try:
        return EXIT_OK, asyncio.run(call(ep, method, params))
    except ApiError as exc:
        if exc.code == "unauthorized":
            report_error(args, "unreachable", f"the daemon refused the token: {exc}")
        else:
            report_error(args, exc.code, str(exc))
        return api_exit(exc), None
    except (OSError, TimeoutError) as exc:
        report_error(args, "unreachable", f"the daemon is not reachable at {ep}: {exc}")
        return EXIT_UNREACHABLE, None


# ---------------------------------------------------------------- one request, one answer


def command(args: argparse.Namespace) -> int:
    """status, stop, reset, teach, jog (steps and linked)."""
    try:
        ep = endpoint(args)
    except (OSError, ValueError) as exc:
        report_error(args, "bad_request", str(exc))
        return EXIT_BAD_INPUT
    if args.command == "status" and args.watch:
        return _guard(args, watch(args, ep))
    if args.command == "jog":
        problem = _jog_usage(args)
        if problem is not None:
            report_error(args, "bad_request", problem)
            return EXIT_BAD_INPUT
    if args.command == "jog" and args.hold:
        from gateway.jogkeys import hold

        return _guard(args, hold(args, ep))
    if args.command == "jog" and args.linked:
        return _linked(args, ep)
    try:
        method, params = _request(args)
    except ValueError as exc:
        report_error(args, "bad_request", str(exc))
        return EXIT_BAD_INPUT
    code, result = ask(args, ep, method, params)
    if code != EXIT_OK:
        return code
    if args.json:
        print_json(result)
    else:
        _show(args, result)
    return EXIT_OK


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


def _guard(args: argparse.Namespace, coro: Any) -> int:
    try:
        return int(asyncio.run(coro))
    except ApiError as exc:
        report_error(args, exc.code, str(exc))
        return api_exit(exc)
    except (OSError, TimeoutError) as exc:
        report_error(args, "unreachable", f"the daemon is not reachable: {exc}")
        return EXIT_UNREACHABLE
    except KeyboardInterrupt:
        return EXIT_OK


def _request(args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    if args.command == "teach":
        if args.name:
            return "teach", {"name": args.name, "robots": args.robot}
        return "taught", {}
    if args.command == "reset":
        return "reset", {"robots": args.robots}
    if args.command == "stop":
        return "stop", {"robots": args.robots}
    if args.command == "jog":
        params: dict[str, Any] = {"robot": args.robot, "speed": args.speed}
        if args.joint:
            axis = args.joint[0]
            if axis != int(axis):
                raise ValueError(f"--joint: AXIS is 1 to 4, got {axis:g}")
            params.update(mode="joint", axis=int(axis), delta=args.joint[1])
        elif args.world:
            params.update(mode="world", by=list(args.world))
        else:
            params.update(mode="tool", by=list(args.tool))
        return "jog", params
    return "status", {}


def _show(args: argparse.Namespace, result: Any) -> None:
    if args.command == "status":
        from rich.console import Console

        Console().print(status_view(result))
    elif args.command == "jog":
        print(f"{result['robot']}: jog started")
    elif args.command == "reset":
        print(f"reset: {', '.join(result['reset']) or 'none'}")
        for robot, why in result["refused"].items():
            print(f"  {robot}: {why}")
    elif args.command == "teach":
        records = result["robots"] if args.name else result
        if args.grasps and args.name:  # ready to paste into a move file
            import tomli_w

            grasps = [
                {"robot": robot, "pose": [round(v, 3) for v in rec["pose"]],
                 "q4": round(rec["joints"][3], 3)}
                for robot, rec in records.items()
            ]  # fmt: skip
            print(tomli_w.dumps({"grasp": grasps}), end="")
        else:
            for key, value in records.items():
                print(f"{key}: {value}")
    else:
        stopped = ", ".join(result["stopped"]) or "none"
        unreachable = ", ".join(result["unreachable"]) or "none"
        print(f"stopped: {stopped}; unreachable: {unreachable}")


def status_view(st: dict[str, Any]) -> Any:
    """The status as a rich table (colour only where rich finds a terminal)."""
    from rich.table import Table

    grant = st.get("privilege")
    run = st.get("run")
    caption = [f"privilege: {grant['detail']}" if grant else "privilege: free"]
    if run:
        caption.append(f"run {run['run']} ({run['mode']}, {run['by']}): segment "
                       f"{run['segment']} of {run['of']}")  # fmt: skip
    if st.get("io"):
        caption.append(f"io {st['io']['backend']}: {st['io']['state']}")
    ready = "ready" if st["ready"] else "not ready"
    t = Table("robot", "link", "mode", "flags", "pose (x y z yaw)", "joints", "go", "done",
              title=f"cell {st['cell']}: {ready}", caption="; ".join(caption))  # fmt: skip
    for r in st["robots"]:
        pose = " ".join(f"{v:.2f}" for v in r.get("pose", []))
        joints = " ".join(f"{v:.2f}" for v in r.get("joints", []))
        lines = r.get("lines", {})
        flags = " ".join(r.get("flags", []))
        t.add_row(r["name"], r["link"], r.get("mode", "-"), flags, pose, joints,
                  _level(lines.get("go")), _level(lines.get("done")))  # fmt: skip
    return t


def _level(v: bool | None) -> str:
    return "-" if v is None else "on" if v else "off"


async def watch(args: argparse.Namespace, ep: Endpoint) -> int:
    """status, shown again at every event from the daemon (and every second for poses):
    a live table on a terminal, one JSON line a change off it."""
    stream = events(ep)
    await anext(stream)  # subscribed
    pending = asyncio.ensure_future(anext(stream))
    live = None
    if not args.json and sys.stdout.isatty():
        from rich.live import Live

        live = Live(auto_refresh=False)
        live.start()
    try:
        async with Client(ep) as client:
            while True:
                st = await client.call("status")
                if live is not None:
                    live.update(status_view(st), refresh=True)
                else:
                    print_json(st)
                done, _ = await asyncio.wait({pending}, timeout=WATCH_REFRESH_S)
                if done:
                    try:
                        pending.result()
                    except StopAsyncIteration:
                        return EXIT_UNREACHABLE  # the daemon went away
                    pending = asyncio.ensure_future(anext(stream))
    finally:
        pending.cancel()
        if live is not None:
            live.stop()


# ---------------------------------------------------------------- runs through the daemon


def run(args: argparse.Namespace, ep: Endpoint) -> int:
    """run carry / run resume / run stop through the daemon at ``ep``."""
    if args.run_command == "stop":
        return _stop_run(args, ep)
    params: dict[str, Any] = {"block": args.block}
    if args.mode:
        params["mode"] = args.mode
    if args.run_command == "carry":
        with open(args.file, encoding="utf-8") as f:
            params["move"] = f.read()
        return follow(args, ep, "run_carry", params)
    params["run"] = args.id
    return follow(args, ep, "run_resume", params)


def _stop_run(args: argparse.Namespace, ep: Endpoint) -> int:
    code, result = ask(args, ep, "run_stop", {})
    if code != EXIT_OK:
        return code
    if args.json:
        print_json(result)
    else:
        print(f"run {result['run']}: stopping at the next segment boundary")
    return EXIT_OK


def _linked(args: argparse.Namespace, ep: Endpoint) -> int:
    params: dict[str, Any] = {"speed": args.speed}
    if args.by:
        params["by"] = list(args.by)
    if args.angle:
        params["angle"] = args.angle
    if args.object:
        with open(args.object, encoding="utf-8") as f:
            params["object"] = f.read()
    return follow(args, ep, "jog_linked", params)


def follow(args: argparse.Namespace, ep: Endpoint, method: str, params: dict[str, Any]) -> int:
    """Ask the daemon to start a run, then show its run events until it ends."""
    from gateway.progress import reporter

    view = reporter(args.json)

    async def main() -> int:
        stream = events(ep)
        await anext(stream)  # subscribed: no event of this run can be missed
        try:
            run_id = (await call(ep, method, params, timeout=60))["run"]
        except ApiError as exc:
            report_error(args, exc.code, str(exc))
            # refused: the plan or the robots' start positions; nothing moved
            return EXIT_BAD_INPUT if exc.code == "refused" else api_exit(exc)
        with view:
            async for event in stream:
                kind = str(event.get("event", ""))
                if not kind.startswith("run.") or event.get("run") != run_id:
                    continue
                shown = {k: v for k, v in event.items() if k != "v"}  # the API's envelope
                view({**shown, "event": kind[4:]})
                if kind in RUN_END_EVENTS:
                    return EXIT_OK if kind == "run.done" else EXIT_FAILED
        return EXIT_FAILED  # the daemon went away during the run

    try:
        return asyncio.run(main())
    except (OSError, TimeoutError) as exc:
        report_error(args, "unreachable", f"the daemon is not reachable at {ep}: {exc}")
        return EXIT_UNREACHABLE
