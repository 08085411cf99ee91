"""How a command reaches the daemon, asks it one thing, or follows a run it started.

Where the daemon is: --connect HOST:PORT (its loopback TCP listener, with the token from
--token-file or $CELLSYNC_TOKEN), else the unix socket in --runtime-dir, else the default
runtime directory (gateway.daemon.client.runtime_dir).
"""

from __future__ import annotations

import argparse
import asyncio
import os
from collections.abc import Coroutine
from pathlib import Path
from typing import Any

from gateway.cli.output import ExitCode, fail
from gateway.daemon.client import Endpoint, call, events, runtime_dir
from gateway.errors import ApiCode, ApiError
from gateway.run.vocabulary import RunEvent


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


# What to do when the daemon cannot be reached: where it comes from, and the way around it.
NO_DAEMON_HINT = (
    "is `cellsync serve` running (on a cell PC: `systemctl status cellsync`; here its "
    "--runtime-dir, or --connect HOST:PORT)? stop, reset and the run commands also work "
    "without it, on the cell file's controllers (--config)"
)


def unreachable(ep: Endpoint | None, exc: BaseException) -> str:
    where = f" at {ep}" if ep is not None else ""
    return f"the daemon is not reachable{where}: {exc}; {NO_DAEMON_HINT}"


def daemon_running(ep: Endpoint) -> bool:
    """A run goes through the daemon when one is there (it owns the links)."""
    return ep.tcp is not None or (ep.path is not None and ep.path.exists())


def api_failure(args: argparse.Namespace, exc: ApiError) -> ExitCode:
    if exc.code is ApiCode.UNAUTHORIZED:
        return fail(args, ApiCode.UNREACHABLE, f"the daemon refused the token: {exc}")
    return fail(args, exc.code, str(exc))


def ask(
    args: argparse.Namespace, ep: Endpoint, method: str, params: dict[str, Any]
) -> tuple[ExitCode, Any]:
    """One request: (OK, result), or (exit code, None) with the error reported."""
    try:
        return ExitCode.OK, asyncio.run(call(ep, method, params))
    except ApiError as exc:
        return api_failure(args, exc), None
    except (OSError, TimeoutError) as exc:
        return fail(args, ApiCode.UNREACHABLE, unreachable(ep, exc)), None


def guard(args: argparse.Namespace, coro: Coroutine[Any, Any, int]) -> int:
    """Run a client coroutine; its errors reported with their exit codes."""
    try:
        return int(asyncio.run(coro))
    except ApiError as exc:
        return fail(args, exc.code, str(exc))
    except (OSError, TimeoutError) as exc:
        return fail(args, ApiCode.UNREACHABLE, unreachable(None, exc))
    except KeyboardInterrupt:
        return ExitCode.OK


def follow(args: argparse.Namespace, ep: Endpoint, method: str, params: dict[str, Any]) -> int:
    """Ask the daemon to start a run, then show its run events until it ends."""
    from gateway.cli.progress import reporter  # rich: only for the commands that show runs

    view = reporter(args.json)

    async def main() -> int:
        stream = events(ep)
        await anext(stream)  # subscribed: no event of this run can be missed
        try:
            run_id = (await call(ep, method, params, timeout=60))["run"]
        except ApiError as exc:
            # refused: the plan or the robots' start positions; nothing moved
            return fail(args, exc.code, str(exc), run_start=True)
        with view:
            try:
                async for event in stream:
                    kind = str(event.get("event", ""))
                    if not kind.startswith("run.") or event.get("run") != run_id:
                        continue
                    shown = {k: v for k, v in event.items() if k != "v"}  # the API's envelope
                    view({**shown, "event": kind[4:]})
                    what = RunEvent(kind[4:]) if kind[4:] in tuple(RunEvent) else None
                    if what is not None and what.ends_run:
                        return ExitCode.OK if what is RunEvent.DONE else ExitCode.FAILED
            except OSError:  # the connection broke: the same as its end
                pass
        gone = (
            f"the daemon went away during run {run_id}: no segment is released after the "
            "one in progress, and the robots hold at its end; once the daemon is back, "
            f"`cellsync runs show {run_id}` says where they stopped and `cellsync run "
            f"resume {run_id}` goes on"
        )
        return fail(args, ApiCode.FAILED, gone, run=run_id)

    try:
        return asyncio.run(main())
    except (OSError, TimeoutError) as exc:
        return fail(args, ApiCode.UNREACHABLE, unreachable(ep, exc))


def endpoint_or_fail(args: argparse.Namespace) -> Endpoint | ExitCode:
    """The endpoint, or the bad-input exit code with the problem reported."""
    try:
        return endpoint(args)
    except (OSError, ValueError) as exc:
        return fail(args, ApiCode.BAD_REQUEST, str(exc))
