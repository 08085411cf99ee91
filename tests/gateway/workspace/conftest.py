"""The exhaustive proof's numbers, printed at the end of the run (issue 13: "it prints the
number of states")."""

from __future__ import annotations

from typing import Any

PROOF_LINES: list[str] = []


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if PROOF_LINES:
        terminalreporter.section("shared-workspace protocol, explored exhaustively")
        for line in PROOF_LINES:
            terminalreporter.write_line(line)
