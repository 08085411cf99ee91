"""The run layer's errors: refused before anything moved, or stopped during the run."""

from __future__ import annotations

from gateway.run.vocabulary import Outcome
from protocol.errors import CellsyncError


class CarryRefused(CellsyncError):
    """Refused before anything moved (bad plan, robots not at the start, a fault)."""


class RunFault(CellsyncError):
    """A fault a run found itself (a pose off the plan, a report out of order, a silent
    robot, the handshake stopped): its text names the cause whole, so it is journalled as
    it is (gateway/run/lifecycle.py)."""


class CarryFault(CellsyncError):
    """Stopped during the run: no robot released again; ``run_id`` names the journal run,
    ``segment`` the plan segment the fault was found at (None if not in a segment)."""

    def __init__(
        self,
        run_id: int,
        reason: str,
        segment: int | None = None,
        outcome: Outcome = Outcome.FAULT,
    ) -> None:
        self.run_id = run_id
        self.segment = segment
        self.outcome = outcome  # FAULT, or STOPPED (by stop(): at a boundary, on purpose)
        super().__init__(f"run {run_id}: {reason}")
