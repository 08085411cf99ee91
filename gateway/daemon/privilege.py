"""Motion privilege: who may move which robots, one holder at a time.

Outside a run the daemon is the only way the ops tools move a robot, and it grants motion
to one holder at a time: a run (both robots, until it ends), or a jog of one robot (until
that robot stands still again). A second holder is refused with who holds it, so two
operators at two terminals cannot jog the two arms into each other, and nobody jogs an arm
that a run is about to start. The shared workspace (the paper's section 4) refines this
with a privileged robot per zone; this is the cell-wide grant that it will sit under.

Not a safety function: the controllers' own checks and the cell's hardware interlocks are.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

from protocol.errors import CellsyncError


class Holder(Enum):
    RUN = "run"  # a carry (or a linked jog, which is one): every robot of the plan
    JOG = "jog"  # one robot jogged from the ops CLI


@dataclass(frozen=True)
class Grant:
    holder: Holder
    robots: tuple[str, ...]
    detail: str  # "run 12", "jog r1 world": what status shows
    since: float = field(default_factory=time.time)

    def as_json(self) -> dict[str, object]:
        return {
            "holder": self.holder.value,
            "robots": list(self.robots),
            "detail": self.detail,
            "since": round(self.since, 3),
        }


class PrivilegeBusy(CellsyncError):
    def __init__(self, held: Grant) -> None:
        self.held = held
        super().__init__(f"the cell's motion privilege is held by {held.detail}")


class Privilege:
    def __init__(self) -> None:
        self.grant: Grant | None = None
        # told the grant (None: free) whenever it changes hands: the daemon paces the
        # links' heartbeats by it (drivers/link.py, ControllerLink.set_idle)
        self.listeners: list[Callable[[Grant | None], None]] = []

    def _changed(self) -> None:
        for listener in list(self.listeners):
            listener(self.grant)

    def acquire(self, holder: Holder, robots: tuple[str, ...], detail: str) -> Grant:
        """Grant motion, or raise PrivilegeBusy. A jog of the robot already being jogged
        replaces that jog (as a new jog replaces the old on the controller)."""
        held = self.grant
        if held is not None:
            same_jog = holder is Holder.JOG and held.holder is Holder.JOG and held.robots == robots
            if not same_jog:
                raise PrivilegeBusy(held)
        self.grant = Grant(holder, robots, detail)
        self._changed()
        return self.grant

    def relabel(self, grant: Grant, detail: str) -> Grant:
        """The same grant under a new detail (a run learns its id once it starts)."""
        if self.grant is not grant:
            return grant
        self.grant = Grant(grant.holder, grant.robots, detail, grant.since)
        return self.grant

    def release(self, grant: Grant) -> None:
        """Give a grant back; a grant already replaced is left alone."""
        if self.grant is grant:
            self.grant = None
            self._changed()
