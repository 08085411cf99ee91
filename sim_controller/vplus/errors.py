"""The interpreter's errors: each names the file and line, as V+ reports a program error.

VplusError is cellsync's (a program that does not load reaches the user through `vplus
check` and `cellsync sim`); VplusRuntimeError is the V+ system's own error inside a task,
which the task turns into a located VplusError or hands to its REACTE program."""

from __future__ import annotations

from protocol.errors import CellsyncError


class VplusError(CellsyncError):
    """Base of the interpreter's errors."""

    def __init__(self, file: str, line: int, reason: str) -> None:
        super().__init__(f"{file}:{line}: {reason}")
        self.file = file
        self.line = line
        self.reason = reason


class VplusSyntaxError(VplusError):
    """The program text does not parse (V+ would refuse to load it)."""


class VplusLoadError(VplusError):
    """The text parses but cannot load: a reserved word as a name, a missing program."""


class VplusRuntimeError(Exception):
    """An error while a task runs: a V+ error code and its message.

    Raised inside an instruction; the task turns it into a located VplusError (or calls
    its REACTE program) because only the task knows the program and line.
    """

    def __init__(self, code: int, message: str) -> None:
        super().__init__(f"{message} ({code})")
        self.code = code
        self.message = message
