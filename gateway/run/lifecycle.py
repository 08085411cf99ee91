"""One run on the controllers, from its journal row to its last event: the part that every
run kind shares (a carry, gateway/run/carry/run.py; a workspace run, gateway/run/workspace/run.py).

What it owns, once for both, because the fault paths are what keeps the robots safe:
- the controllers' run number for a journal run (`controller_run_id`);
- the readiness check of each robot before anything is journalled (`not_ready`);
- ARM and START of every link (`arm_and_start`), and ABORT of every link (`abort_all`);
- the fault ladder (`ControllerRun.guarded`): whatever ends the run's body (its own
  ending, a fault it found, a lost link, a journal that cannot write, the gateway being
  stopped), the robots are halted first, then the run kind concludes (its records and
  figures), then the journal row is ended, then the last event is emitted, in that order.

Each run kind keeps only its own loop (the lockstep releases, or the supervisor's grants)
and its two hooks: how its robots are halted, and what it records at the end.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import structlog

from drivers.errors import LinkError
from drivers.io import IoBackend
from drivers.link import ControllerLink
from gateway.config import CellConfig
from gateway.run.cell import Cell
from gateway.run.errors import RunFault
from gateway.run.iomap import make_io
from gateway.run.journal import Journal, JournalFailed
from gateway.run.vocabulary import SLOW_TEXT, CarryMode, Metrics, Outcome, RunEvent
from protocol import messages as m
from protocol.errors import CellsyncError
from protocol.messages import StateFlag

log = structlog.get_logger("cellsync.run")

# The controllers number their runs 1..999999 (RUN's field, PROTOCOL.md); the journal's ids
# grow without bound, so they wrap: two runs that share a number are 999,999 runs apart.
CONTROLLER_RUNS = 999_999

# What ends a run that the gateway itself stopped (the daemon cancelled it).
ABORTED_TEXT = "the gateway stopped during the run"


def controller_run_id(journal_id: int) -> int:
    """The run number the controllers see for journal run ``journal_id``."""
    return journal_id % CONTROLLER_RUNS + 1


def not_ready(name: str, st: m.State) -> str | None:
    """Why robot ``name`` cannot start a run now (its STATE), or None: the first of an
    open e-stop, a latched fault, power off, manual mode, a reduced monitor speed, busy."""
    flags = st.state_flags
    if flags & StateFlag.ESTOP:
        return f"{name}: the e-stop is open"
    if flags & StateFlag.FAULT:
        return f"{name}: latched fault {st.error}: clear it (RESET) first"
    if not flags & StateFlag.POWER:
        return f"{name}: high power is off"
    if flags & StateFlag.MANUAL:
        return f"{name}: the pendant is in manual mode"
    if flags & StateFlag.SLOW:
        return f"{name}: {SLOW_TEXT}"
    if flags & (StateFlag.ARMED | StateFlag.RUNNING | StateFlag.MOVING):
        return f"{name}: busy (a run is armed or running, or it is moving)"
    return None


@contextlib.asynccontextmanager
async def connected(
    cfg: CellConfig, cell: Cell | None, io: IoBackend | None
) -> AsyncIterator[tuple[Cell, IoBackend | None]]:
    """The daemon's own links and module where given, fresh ones (closed after) where not;
    no module where the cell file has none."""
    async with contextlib.AsyncExitStack() as stack:
        if cell is None:
            cell = await stack.enter_async_context(Cell(cfg))
        if io is None and cfg.io is not None:
            io = await stack.enter_async_context(make_io(cfg))
        yield cell, io


@dataclass
class Ending:
    """How a run ended: DONE until something says otherwise."""

    outcome: Outcome = Outcome.DONE
    reason: str | None = None
    segment: int | None = None  # the plan segment it ended at (None: not known or not one)
    # Set when the operator braked the robots (`cellsync stop`): what follows (a robot
    # that never reports its segment done, a controller's run ended) is the brake's doing,
    # and the run ends stopped, saying so, not faulted.
    braked: str | None = None
    # what kind of fault ended it (the exception's class: LockstepFault, LinkLost, ...),
    # for telemetry's faults by cause; None unless it faulted
    cause: str | None = None

    @property
    def done(self) -> bool:
        return self.outcome is Outcome.DONE

    def end(self, outcome: Outcome, reason: str, segment: int | None = None) -> None:
        self.outcome, self.reason, self.segment = outcome, reason, segment

    def fault(self, reason: str, segment: int | None = None, cause: str = "RunFault") -> None:
        """A fault ends the run, unless the operator's brake caused it: then it is stopped
        (resumable from where the robots stand), and the reason says both."""
        if self.braked is not None:
            self.end(Outcome.STOPPED, f"{self.braked} (then: {reason})", segment)
        else:
            self.end(Outcome.FAULT, reason, segment)
            self.cause = cause


# A run's figures: the journal keeps the scalars, the last event carries them all.
Figures = dict[str, Any]
Halt = Callable[[Ending], Awaitable[None]]  # stop the robots of a run that did not end done
Conclude = Callable[[Ending], Awaitable[Figures]]  # the run kind's figures, once halted
Record = Callable[[], None]  # the run kind's last journal rows (may raise JournalFailed)


class ControllerRun:
    """Journal run ``jid`` on ``links``: its controller run number (journalled at once),
    its ARM and START, and its ending (`guarded`)."""

    def __init__(
        self,
        journal: Journal,
        jid: int,
        mode: CarryMode,
        links: Mapping[str, ControllerLink],
        emit: Callable[[dict[str, Any]], None],
    ) -> None:
        self.journal = journal
        self.jid = jid
        self.mode = mode
        self.links = links
        self.emit = emit
        self.number = controller_run_id(jid)
        self.ending = Ending()
        self.metrics: Figures = {}
        journal.set_controller_run(jid, self.number)

    async def arm_and_start(
        self,
        trigger: m.Trigger,
        tolerance_mm: float,
        block: int,
        armed: Callable[[], Awaitable[None]] | None = None,
    ) -> None:
        """ARM every controller, then (once ``armed`` confirms what it checks between, e.g.
        every go line low) START every one: no robot is started before all are armed."""
        for link in self.links.values():
            await link.ok(
                m.Arm, run=self.number, trigger=trigger, tolerance=tolerance_mm, block=block
            )
        if armed is not None:
            await armed()
        for link in self.links.values():
            await link.ok(m.Start, run=self.number)

    async def abort_all(self, links: Iterable[ControllerLink] | None = None) -> None:
        """End this run on every controller at once (each stops at its segment's end):
        no later go edge or grant can move anything. A link that cannot be told is logged;
        its controller's run ends on its own session's loss (PROTOCOL.md)."""

        async def abort(link: ControllerLink) -> None:
            try:
                await link.ok(m.Abort, run=self.number)
            except CellsyncError as exc:
                log.warning("abort failed", robot=link.robot, error=str(exc))

        await asyncio.gather(*(abort(link) for link in links or self.links.values()))

    @contextlib.asynccontextmanager
    async def guarded(
        self, halt: Halt, conclude: Conclude, record: Record | None = None
    ) -> AsyncIterator[Ending]:
        """The run's body, whatever ends it: its outcome set (the body sets a stop or a
        fault it handles itself on the yielded Ending), then, in order: ``halt`` (unless
        done), ``conclude``, ``record`` and the journal row's end, the last event. The
        gateway being stopped (cancellation) ends the run ABORTED and propagates."""
        ending = self.ending
        try:
            yield ending
        except JournalFailed as exc:  # nothing is released that the journal cannot record
            ending.end(Outcome.FAULT, f"{exc}: no robot is released again")
            ending.cause = type(exc).__name__
        except RunFault as exc:
            ending.fault(str(exc), cause=type(exc).__name__)
        except (LinkError, CellsyncError) as exc:
            ending.fault(f"{type(exc).__name__}: {exc}", cause=type(exc).__name__)
        except BaseException:
            ending.end(Outcome.ABORTED, ABORTED_TEXT)
            raise
        finally:
            if not ending.done:
                await halt(ending)
            self.metrics = await conclude(ending)
            self._end_row(record)
            self.emit(
                {
                    "event": RunEvent.ending(ending.outcome),
                    "run": self.jid,
                    "mode": self.mode,
                    "reason": ending.reason,
                    "segment": ending.segment,
                    "cause": ending.cause,
                    **self.metrics,
                }
            )

    def _end_row(self, record: Record | None) -> None:
        """The run kind's last rows and the journal row's end; a journal that fails here
        leaves the robots holding, and the run is not called done."""
        ending = self.ending
        scalars: Metrics = {
            k: v for k, v in self.metrics.items() if not isinstance(v, list | tuple | dict)
        }
        try:
            if record is not None:
                record()
            self.journal.end_run(self.jid, ending.outcome, ending.reason, scalars)
        except JournalFailed as exc:
            log.error("the journal could not record the run's end", run=self.jid, error=str(exc))
            if ending.done:
                ending.end(Outcome.FAULT, f"{exc}: the run's end is not journalled")
            elif str(exc) not in (ending.reason or ""):
                ending.reason = f"{ending.reason}; and {exc}"
