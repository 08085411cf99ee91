"""The gateway's branch of the error tree (rooted at protocol.errors.CellsyncError).

Every layer of the gateway raises these (or the run layer's CarryRefused / CarryFault and
the protocol's and drivers' own); the ops CLI turns each into one exit code
(gateway.cli.output).
"""

from __future__ import annotations

from enum import StrEnum

from protocol.errors import CellsyncError


class LocatedError(CellsyncError):
    """A file with problems: ``source`` names the file, ``problems`` lists every one, each
    naming its key (a cell file, a move file, a task file)."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = problems
        if len(problems) == 1:  # one problem reads as one line
            super().__init__(f"{source}: {problems[0]}")
        else:
            lines = "\n".join(f"  - {p}" for p in problems)
            super().__init__(f"{source}: {len(problems)} problems\n{lines}")


class InputError(CellsyncError):
    """A command's input cannot be used (an output path, a file kind, an argument's value):
    nothing was sent to a controller. The CLI exits 2."""


class ConfigError(LocatedError):
    """A configuration file is not valid."""


class ApiCode(StrEnum):
    """The error codes of the control API, as they go on the wire and into `--json`."""

    BAD_REQUEST = "bad_request"  # the request is malformed or out of range: nothing was sent
    BAD_VERSION = "bad_version"  # the request speaks another API version
    UNKNOWN_METHOD = "unknown_method"  # no such method
    SPEED_CAP = "speed_cap"  # a jog over the controller's cap: refused, never clamped
    UNAUTHORIZED = "unauthorized"  # a TCP client without the right token
    FORBIDDEN = "forbidden"  # a unix peer that is neither root, the daemon's user nor in its group
    BUSY = "busy"  # the motion privilege is held by someone else
    REFUSED = "refused"  # a controller (or, for a run, its pre-start checks) said no
    UNAVAILABLE = "unavailable"  # a link or the I/O module is not up
    NO_RUN = "no_run"  # run stop with no run in progress
    FAULT = "fault"  # a run stopped on a fault
    FAILED = "failed"  # anything else: a bug, logged by the daemon with its traceback
    # The CLI's own, never sent by the daemon: the daemon could not be reached at all.
    UNREACHABLE = "unreachable"


class ApiError(CellsyncError):
    """An error answered by (or for) the control API: ``code`` says what kind."""

    def __init__(self, code: ApiCode | str, message: str) -> None:
        try:
            self.code = ApiCode(code)
        except ValueError:  # a code from a newer daemon: keep the words, treat it as failed
            self.code = ApiCode.FAILED
        super().__init__(message)
