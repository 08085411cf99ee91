"""The run layer's words: how a carry runs, how it ended, how a robot's done was seen.

Each is a StrEnum: its values are what the journal stores, the API sends and `--json`
prints, so they compare equal to those strings, and each one is spelt in one place.
"""

from __future__ import annotations

from enum import StrEnum


class RunKind(StrEnum):
    """What a journalled run is (the journal's ``kind``): which runner executes and resumes it."""

    CARRY = "carry"  # a cooperative carry of one object (gateway/run/carry/run.py)
    WORKSPACE = "workspace"  # two robots sharing one space (gateway/run/workspace/run.py)


class CarryMode(StrEnum):
    LOCKSTEP = "lockstep"  # every segment released by the go lines; the robots stop at each point
    TIMED = "timed"  # blocks of equal-duration segments back to back, a handshake per block
    WORKSPACE = "workspace"  # a shared-workspace run (kind workspace): LIMIT grants per robot


# The modes a carry runs in (WORKSPACE is a workspace run's, never a carry's).
CARRY_MODES = (CarryMode.LOCKSTEP, CarryMode.TIMED)


class Outcome(StrEnum):
    RUNNING = "running"  # journalled, not ended (or the gateway died during it)
    DONE = "done"  # every segment completed and checked
    FAULT = "fault"  # stopped on a fault: no robot released again
    STOPPED = "stopped"  # stopped on purpose at a segment boundary (resumable)
    ABORTED = "aborted"  # the gateway itself was stopped during the run
    INTERRUPTED = "interrupted"  # the gateway died during it: ended when it came back


class DoneVia(StrEnum):
    """How the engine first learnt that a robot finished a segment."""

    LINE = "io"  # its done line changed
    TCP = "tcp"  # its DONE report arrived first
    FOUND = "found at resume"  # a resume found it standing at the segment's end
    RECONCILED = "reported at restart"  # its controller's count, read when the gateway came back


class RunEvent(StrEnum):
    """The events a run emits (the daemon publishes each as ``run.<event>``)."""

    START = "start"
    SEGMENT = "segment"
    DONE = "done"
    FAULT = "fault"
    STOPPED = "stopped"
    ABORTED = "aborted"
    RETREAT = "retreat"  # a workspace run sent a robot back over its path (the supervisor's)

    @property
    def ends_run(self) -> bool:
        return self not in (RunEvent.START, RunEvent.SEGMENT, RunEvent.RETREAT)

    @classmethod
    def ending(cls, outcome: Outcome) -> RunEvent:
        """The last event of a run that ended so."""
        return {
            Outcome.DONE: cls.DONE,
            Outcome.STOPPED: cls.STOPPED,
            Outcome.ABORTED: cls.ABORTED,
        }.get(outcome, cls.FAULT)


# What run events, metrics and journal rows carry: plain JSON values, no nesting.
Scalar = str | int | float | bool | None
EventData = dict[str, Scalar]  # one run event: {"event": RunEvent, "run": id, ...}
Metrics = dict[str, float | int | None]  # a run's figures (gateway.run.carry.metrics.compute)

# Why a robot at a reduced monitor speed is refused a run (STATE flag SLOW, ERR 38): the
# monitor speed scales every motion and DURATION (V+ Reference Guide, DURATION, SPEED).
SLOW_TEXT = (
    "the monitor (pendant) speed is below 100 %: it would stretch every segment; "
    "set it to 100 on the pendant"
)
