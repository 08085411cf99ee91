"""The drivers' branch of the error tree (rooted at protocol.errors.CellsyncError)."""

from __future__ import annotations

from protocol.errors import CellsyncError
from protocol.messages import ErrorCode


class LinkError(CellsyncError):
    """A controller link could not do what was asked. ``robot`` names the controller."""

    def __init__(self, robot: str, message: str) -> None:
        self.robot = robot
        super().__init__(f"{robot}: {message}")


class ConnectFailed(LinkError):
    """TCP connect failed or timed out."""


class HandshakeFailed(LinkError):
    """The controller refused HELLO or did not answer it in time."""


class LinkDown(LinkError):
    """The session is not open (never was, or was lost while a request was pending)."""


class RequestTimeout(LinkError):
    """No reply within the request's deadline. The request may or may not have acted."""


class ControllerRefused(LinkError):
    """The controller answered ERR: it did not do what was asked."""

    def __init__(self, robot: str, request: str, code: int, text: str) -> None:
        self.code = code
        self.text = text
        try:
            label = ErrorCode(code).name
        except ValueError:
            label = str(code)
        super().__init__(robot, f"{request} refused: {label} ({code}) {text}".rstrip())


class DownloadFailed(LinkError):
    """A point list was not confirmed (count or checksum differ, or a point was refused)."""


class IoError(CellsyncError):
    """A digital I/O backend could not do what was asked. ``backend`` names it."""

    def __init__(self, backend: str, message: str) -> None:
        self.backend = backend
        super().__init__(f"{backend}: {message}")


class IoUnavailable(IoError):
    """The module is not connected (never was, or the link was lost) and did not come back."""


class IoTimeout(IoError):
    """No answer within the call's deadline. A write may or may not have been applied;
    the backend drops its link so that a late answer can never be taken for a newer one."""


class IoRefused(IoError):
    """The module answered with an error (a Modbus exception, an unknown command)."""


class UnknownBackend(IoError):
    """No backend of that name, or its optional dependency is missing."""
