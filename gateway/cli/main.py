"""The `cellsync` command: the parser, assembled from each command module's table, and
the dispatch. Exit codes and output: gateway.cli.output."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from gateway.cli import logs, offline, ops, runs, serve, simulated, vplus
from gateway.cli.args import Commands
from gateway.cli.output import ExitCode, print_json, report_config_error
from gateway.errors import ConfigError


def build() -> tuple[argparse.ArgumentParser, Commands]:
    """The parser, and the table of every command (name -> its parser)."""
    p = argparse.ArgumentParser(
        prog="cellsync",
        description="Synchronized motion for two Cobra s600 robots (not a safety device).",
    )
    p.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])
    cmds = Commands(p.add_subparsers(dest="command", required=True, metavar="COMMAND"))
    for module in (simulated, offline, runs, serve, ops, vplus):
        module.register(cmds)
    completion = cmds.command(
        "completion",
        _completion,
        "print a shell completion script",
        json_help='{"shell", "script"} as one object',
    )
    completion.add_argument("shell", choices=["bash", "zsh", "tcsh"])
    return p, cmds


def main(argv: Sequence[str] | None = None) -> int:
    args = build()[0].parse_args(argv)
    logs.configure(sys.stderr, args.log_level)
    try:
        return int(args.handler(args))
    except ConfigError as exc:
        return report_config_error(args, exc)
    except KeyboardInterrupt:
        return ExitCode.FAILED


def _completion(args: argparse.Namespace) -> int:
    """The script for `source <(cellsync completion bash)` (or a completions directory);
    file and directory arguments were marked where each command made them."""
    import shtab

    script = shtab.complete(build()[0], shell=args.shell)
    if args.json:
        print_json({"shell": args.shell, "script": script})
    else:
        print(script)
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
