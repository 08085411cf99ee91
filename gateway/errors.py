"""The gateway's branch of the error tree (rooted at protocol.errors.CellsyncError)."""

from __future__ import annotations

from protocol.errors import CellsyncError


class ConfigError(CellsyncError):
    """A configuration file is not valid. ``problems`` lists every one, each naming its key."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = problems
        lines = "\n".join(f"  - {p}" for p in problems)
        super().__init__(f"{source}: {len(problems)} problem(s)\n{lines}")
