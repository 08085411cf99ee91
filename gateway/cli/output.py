"""What every command prints and returns: the exit codes, JSON, and errors.

Exit codes, the same for every command:
  0  done
  1  the operation failed (a controller refused, a link was lost, a fault)
  2  bad input: usage, configuration, plan; nothing was sent to any controller
  3  a controller or the daemon could not be reached

JSON (``--json``, and run progress off a terminal) is one object a line on stdout; an
error is {"ok": false, "code": ..., "error": ...}. Without --json errors go to stderr as
one ``cellsync: ...`` line, on a terminal or not.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import textwrap
from collections.abc import Mapping
from enum import IntEnum
from typing import Any

from gateway.errors import ApiCode, ConfigError


class ExitCode(IntEnum):
    OK = 0  # done
    FAILED = 1  # the operation failed: a controller refused, a link was lost, a fault
    BAD_INPUT = 2  # usage, configuration, a plan or a start refused: nothing was sent
    UNREACHABLE = 3  # a controller or the daemon could not be reached


class OutputClosed(Exception):
    """The reader of stdout went away (`cellsync status --watch | head`). Not an OSError,
    so that no handler of a connection's errors takes it for the daemon's."""


class GuardedStdout:
    """sys.stdout, whose broken pipe is OutputClosed (every other call passed through)."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        try:
            return int(self._stream.write(text))
        except BrokenPipeError:
            raise OutputClosed from None

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            raise OutputClosed from None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


def output_closed() -> ExitCode:
    """After OutputClosed: stdout pointed at /dev/null (the interpreter's last flush then
    has nowhere to fail), and the exit code of an output nobody read (as Python's docs
    on SIGPIPE advise)."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.__stdout__.fileno() if sys.__stdout__ is not None else 1)
    return ExitCode.FAILED


# The daemon answers these before anything was sent to a controller: bad input.
_BAD_INPUT = {ApiCode.BAD_REQUEST, ApiCode.BAD_VERSION, ApiCode.UNKNOWN_METHOD, ApiCode.SPEED_CAP}
_UNREACHABLE = {ApiCode.UNAUTHORIZED, ApiCode.UNREACHABLE}


def exit_code(code: ApiCode, *, run_start: bool = False) -> ExitCode:
    """The exit code of an error. ``run_start``: a run's start was refused (its plan or
    the robots' start positions): nothing moved, so that is bad input too."""
    if code in _UNREACHABLE:
        return ExitCode.UNREACHABLE
    if code in _BAD_INPUT or (run_start and code is ApiCode.REFUSED):
        return ExitCode.BAD_INPUT
    return ExitCode.FAILED


def wants_json(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "json", False))


def print_json(obj: object) -> None:
    sys.stdout.write(json.dumps(obj, sort_keys=True) + "\n")
    sys.stdout.flush()


def print_record(args: argparse.Namespace, record: dict[str, object]) -> None:
    """A result: one JSON object with --json, else one ``key: value`` line per field, in
    words a user reads (human_lines)."""
    if wants_json(args):
        print_json(record)
    else:
        for line in human_lines(record):
            print(line)


def human_lines(record: dict[str, object], indent: str = "") -> list[str]:
    """``key: value`` lines: a float rounded to what it means (seconds, a key ending in
    ``_s``, to the millisecond), None as "-", true/false as yes/no, an epoch time (a key
    ending in ``_at``) as a local date and time, a table as ``a=1, b=2``, a list of tables
    one indented line each."""
    out = []
    for key, value in record.items():
        if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            out.append(f"{indent}{key}:")
            for v in value:  # one entry a line, wrapped within 80 columns
                out.extend(
                    textwrap.wrap(
                        human(v),
                        80,
                        initial_indent=f"{indent}  - ",
                        subsequent_indent=f"{indent}    ",
                    )
                )
        else:
            line = f"{indent}{key}: {human(value, key)}"
            out.extend(textwrap.wrap(line, 80, subsequent_indent=f"{indent}    ") or [line])
    return out


def human(value: object, key: str = "") -> str:
    """One value as a user reads it (see human_lines)."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float) and key.endswith("_at"):
        return datetime.datetime.fromtimestamp(value).astimezone().strftime("%Y-%m-%d %H:%M:%S %Z")
    if isinstance(value, float) and key.endswith("_s"):
        return f"{value:.3f}"  # seconds to the millisecond: the controllers' resolution
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, dict):
        return ", ".join(f"{k}={human(v, str(k))}" for k, v in value.items()) or "-"
    if isinstance(value, list | tuple):
        return ", ".join(human(v) for v in value) or "-"
    return str(value)


def report_error(args: argparse.Namespace, code: ApiCode, text: str, **extra: object) -> None:
    """An error as JSON on stdout with --json, else a line on stderr (on a terminal or
    not: a script that wants JSON asks for it)."""
    if wants_json(args):
        print_json({"ok": False, "code": code, "error": text, **extra})
    else:
        print(f"cellsync: {code}: {text}", file=sys.stderr)


def fail(
    args: argparse.Namespace, code: ApiCode, text: str, *, run_start: bool = False, **extra: object
) -> ExitCode:
    """Report an error; its exit code."""
    report_error(args, code, text, **extra)
    return exit_code(code, run_start=run_start)


def problem(
    args: argparse.Namespace,
    text: str,
    code: ExitCode = ExitCode.BAD_INPUT,
    details: Mapping[str, object] | None = None,
) -> ExitCode:
    """An error a command found itself (no daemon involved): one JSON object (with its
    ``details``) with --json, else ``cellsync: text`` on stderr; ``code``, returned."""
    if wants_json(args):
        print_json({"ok": False, "error": text, **(details or {})})
    else:
        print(f"cellsync: {text}", file=sys.stderr)
    return code


def report_config_error(args: argparse.Namespace, exc: ConfigError) -> ExitCode:
    """A file that is not valid: every problem, each naming its key."""
    if wants_json(args):
        print_json({"ok": False, "error": str(exc), "source": exc.source, "problems": exc.problems})
    else:
        print(f"cellsync: {exc}", file=sys.stderr)
    return ExitCode.BAD_INPUT
