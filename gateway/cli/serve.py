"""`cellsync serve`: the daemon in the foreground (systemd Type=notify, never forks)."""

from __future__ import annotations

import argparse
import asyncio
import gc
import signal
import sys
from pathlib import Path

from gateway.cli import logs
from gateway.cli.args import Commands, dir_arg, file_arg
from gateway.cli.output import ExitCode, fail
from gateway.errors import ApiCode


def register(cmds: Commands) -> None:
    serve = cmds.command(
        "serve",
        _serve,
        "run the daemon (systemd Type=notify)",
        json_help="JSON log lines even on a terminal",
    )
    file_arg(serve, "--config", required=True, help="cell file, e.g. /etc/cellsync/cell.toml")
    dir_arg(
        serve,
        "--state-dir",
        help="journal and taught positions (default: "
        "$CELLSYNC_STATE_DIR or $STATE_DIRECTORY, else ~/.local/state/cellsync)",
    )
    dir_arg(
        serve,
        "--runtime-dir",
        help="the control socket's directory, one daemon each (default: "
        "$RUNTIME_DIRECTORY, else /run/cellsync as root, $XDG_RUNTIME_DIR/cellsync "
        "otherwise)",
    )


def _serve(args: argparse.Namespace) -> int:
    from gateway.config import load_cell
    from gateway.daemon.api import DaemonRunning
    from gateway.daemon.client import runtime_dir
    from gateway.daemon.service import Daemon, check_daemon_config

    level = args.log_level if args.log_level != "warning" else "info"
    logs.configure(sys.stdout, level, json=True if args.json else None)
    cfg, text = load_cell(args.config)  # every problem named; the daemon does not start on any
    check_daemon_config(cfg)  # the group and the token file, before anything starts

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        state = Path(args.state_dir) if args.state_dir else None
        runtime = Path(runtime_dir(args.runtime_dir))
        daemon = Daemon(cfg, runtime, state_dir=state, cell_text=text)
        # Everything made so far (modules, classes, the config) lives as long as the
        # daemon: out of the collector's sight, a full collection walks only what runs
        # make, and no longer holds the loop (and with it every link) for 20-30 ms.
        gc.freeze()
        await daemon.run(stop)

    try:
        asyncio.run(main())
    except DaemonRunning as exc:  # nothing was started: the first daemon goes on as it was
        return fail(args, ApiCode.BUSY, str(exc))
    return ExitCode.OK
