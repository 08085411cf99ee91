"""The root of cellsync's one error tree, and the protocol layer's branch of it.

Every exception that cellsync raises on purpose derives from :class:`CellsyncError`.
It lives here, at the bottom of the import chain (protocol <- drivers <- gateway), so
that every layer can extend it without importing a layer above it.
"""

from __future__ import annotations


class CellsyncError(Exception):
    """Base of every error cellsync raises on purpose."""


class ProtocolError(CellsyncError):
    """A line that breaks the wire protocol.

    ``line`` is the offending line as received (decoded with replacement characters
    when it was not ASCII), so that a log or an error reply can quote it.
    """

    def __init__(self, reason: str, line: bytes | str | None = None) -> None:
        if isinstance(line, bytes):
            line = line.decode("ascii", errors="replace")
        self.reason = reason
        self.line = line
        quoted = "" if line is None else f": {_quote(line)}"
        super().__init__(f"{reason}{quoted}")


def _quote(line: str, limit: int = 160) -> str:
    text = line if len(line) <= limit else line[:limit] + "..."
    return repr(text)
