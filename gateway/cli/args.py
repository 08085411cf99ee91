"""The command table, and the arguments several commands share.

Each command registers its parser and its handler in one call (argparse's set_defaults),
so adding a command touches one place, and every command gets ``--json`` from the table.
Arguments that name files or directories are marked for shell completion as they are
made (shtab's ``complete`` attribute).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import shtab

Handler = Callable[[argparse.Namespace], int]
LOG_LEVELS = ("debug", "info", "warning", "error")


def log_level_arg(p: argparse.ArgumentParser, top: bool = False) -> None:
    """--log-level, given before the command or after it (``cellsync serve --log-level
    info``): the command's own copy leaves the top level's value alone unless it is given."""
    default = "warning" if top else argparse.SUPPRESS
    p.add_argument("--log-level", default=default, choices=LOG_LEVELS, help="what is logged")


class Commands:
    """Where commands are registered: a level of subcommands, and every leaf so far."""

    def __init__(
        self,
        sub: Any,
        prefix: str = "cellsync",
        leaves: dict[str, argparse.ArgumentParser] | None = None,
    ) -> None:
        self._sub = sub  # argparse's subparsers action (its class is private)
        self.prefix = prefix
        self.leaves: dict[str, argparse.ArgumentParser] = {} if leaves is None else leaves

    def command(
        self, name: str, handler: Handler, help: str, json_help: str = "print one JSON object"
    ) -> argparse.ArgumentParser:
        """A command: its parser (add its own arguments to it) and its handler."""
        p: argparse.ArgumentParser = self._sub.add_parser(name, help=help)
        p.set_defaults(handler=handler)
        p.add_argument("--json", action="store_true", help=json_help)
        log_level_arg(p)
        self.leaves[f"{self.prefix} {name}"] = p
        return p

    def group(self, name: str, help: str, metavar: str = "WHAT") -> Commands:
        """A command with subcommands of its own (``cellsync run carry``)."""
        p: argparse.ArgumentParser = self._sub.add_parser(name, help=help)
        sub = p.add_subparsers(dest=f"{name}_command", required=True, metavar=metavar)
        return Commands(sub, f"{self.prefix} {name}", self.leaves)


def file_arg(p: argparse.ArgumentParser, *names: str, **kw: Any) -> None:
    """An argument that names a file (completed as one)."""
    setattr(p.add_argument(*names, **kw), "complete", shtab.FILE)  # noqa: B010


def dir_arg(p: argparse.ArgumentParser, *names: str, **kw: Any) -> None:
    """An argument that names a directory (completed as one)."""
    setattr(p.add_argument(*names, **kw), "complete", shtab.DIRECTORY)  # noqa: B010


def config_arg(
    p: argparse.ArgumentParser, help: str = "cell file (default: the packaged simulated cell)"
) -> None:
    file_arg(p, "--config", help=help)


def state_arg(p: argparse.ArgumentParser) -> None:
    dir_arg(p, "--state-dir", help="where the journal lives (default: $STATE_DIRECTORY)")


def daemon_args(p: argparse.ArgumentParser) -> None:
    """How a client reaches the daemon (gateway.cli.connect)."""
    dir_arg(p, "--runtime-dir", help="the daemon's socket directory (default: $RUNTIME_DIRECTORY)")
    p.add_argument("--connect", metavar="HOST:PORT", help="the daemon's loopback TCP listener")
    file_arg(p, "--token-file", help="with --connect: the token (default: $CELLSYNC_TOKEN)")
