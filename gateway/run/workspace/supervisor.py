"""The shared workspace's supervisor: how far each robot may go, and who yields.

Sans-I/O: reports in (a segment ended; a retreat ended), commands out (Limit, Retreat).
The live run, the virtual-clock bench (gateway/simcell/workspace_bench.py) and the
exhaustive proof (tests/gateway/workspace/test_protocol_proof.py) all drive this one class. The
rules are PROTOCOL.md section 8; in short, on the coordination diagram of the two paths
(gateway/geometry/workspace/coordination.py):

- each robot holds a reservation, segments [lo, hi]: lo is where the gateway last knew it
  to be, hi the last segment it may run (its limit). A robot never leaves its
  reservation, whatever the delays: the controller stops at its limit;
- the two reservations never conflict: every segment of one keeps its clearance from every
  segment of the other (the rectangle of the diagram is free);
- a reservation grows one segment at a time, and only if the corner (new hi, other hi)
  stays viable: both robots can still finish, moving forward. So when both have reached
  their limits, one of them can always be granted a step (no deadlock);
- a reservation grows only LOOKAHEAD ahead of the robot (in time): far enough that a
  moving robot is not stopped by the grant's latency, no further, since reserved space is
  space the other robot cannot have;
- privilege: when both wait on a step, the privileged robot is considered first; a robot
  overtaken while it waits (the other was granted a segment that conflicts with the one
  it waits for) becomes privileged, and the other may then not take that segment's space
  again while it waits (bounded waiting: one overtaking per wait);
- the magnet: where the current cell is not viable (after a resume or an approach, from
  wherever the robots stand), the robot without privilege retreats along its own path to
  the nearest segment from which both can finish, through free cells; it is then granted
  forward again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gateway.geometry.workspace.coordination import viable
from protocol.errors import CellsyncError

ROBOTS = (0, 1)


@dataclass(frozen=True)
class Limit:
    """The robot may run its segments up to and including `last` (PROTOCOL.md: LIMIT)."""

    robot: int
    last: int


@dataclass(frozen=True)
class Retreat:
    """The robot runs its segments back, from where it stands down to the start of `to`."""

    robot: int
    to: int


Command = Limit | Retreat


class SupervisorError(CellsyncError):
    """The robots stand where no schedule lets both finish, even with a retreat."""


@dataclass
class _Robot:
    n: int
    durations: NDArray[np.float64]
    progress: int = 0  # segments completed, as last reported
    upto: int = 0  # segments granted: it may run segments < upto
    retreat_to: int | None = None  # retreating, down to the start of this segment
    retreat_from: int = 0  # ... from the end of this one (the highest it sweeps back)
    waited_overtakes: int = 0

    @property
    def lo(self) -> int:
        """The lowest segment whose volume it may be in. Standing at the start of segment
        p it is inside both p - 1 and p: a robot that may go on is counted in p, one at its
        limit in p - 1 (the last it was granted)."""
        if self.retreat_to is not None:
            return self.retreat_to
        if self.progress < self.upto:
            return self.progress
        return max(0, min(self.upto, self.n) - 1)

    @property
    def hi(self) -> int:
        if self.retreat_to is not None:
            return self.retreat_from
        return max(self.lo, self.upto - 1)

    @property
    def finished(self) -> bool:
        return self.progress >= self.n

    @property
    def waiting(self) -> bool:
        """At its limit, wanting more."""
        return self.retreat_to is None and self.progress >= self.upto and not self.finished


class Supervisor:
    """One instance per workspace run. `tie_break=False` (both robots' steps judged on one
    snapshot) and `safe_retreat=False` (a retreat through the other robot's space) are the
    broken variants the proof must catch; tests only."""

    def __init__(
        self,
        conflict: NDArray[np.bool_],
        durations: tuple[NDArray[np.float64], NDArray[np.float64]],
        lookahead_s: float,
        *,
        tie_break: bool = True,
        safe_retreat: bool = True,
    ) -> None:
        self.conflict = np.asarray(conflict, dtype=bool)
        self.viable = viable(self.conflict)
        self.robots = [_Robot(len(d), np.asarray(d, dtype=float)) for d in durations]
        if self.conflict.shape != (self.robots[0].n, self.robots[1].n):
            raise ValueError(f"conflict map {self.conflict.shape} does not fit the paths")
        self.lookahead_s = lookahead_s
        self.privileged = 0
        self.tie_break = tie_break
        self.safe_retreat = safe_retreat
        self.retreats = [0, 0]
        self.overtakes = [0, 0]

    # --- events ----------------------------------------------------------------------

    def start(self, progress: tuple[int, int] = (0, 0)) -> list[Command]:
        """Begin (or resume) with each robot standing after `progress` segments."""
        for r, p in zip(self.robots, progress, strict=True):
            r.progress = r.upto = p
            r.retreat_to = None
        if (
            not self.conflict[self.robots[0].lo, self.robots[1].lo]
            and self.viable[self.robots[0].lo, self.robots[1].lo]
        ):
            return self._grant()
        return self._magnet()

    def done(self, robot: int, segment: int) -> list[Command]:
        """The robot reports segment `segment` (forward) ended."""
        r = self.robots[robot]
        r.progress = max(r.progress, segment + 1)
        return self._grant()

    def retreated(self, robot: int, segment: int) -> list[Command]:
        """The robot reports its retreat ended at the start of `segment`."""
        r = self.robots[robot]
        r.progress = r.upto = segment
        r.retreat_to = None
        return self._grant()

    # --- queries ---------------------------------------------------------------------

    def reservation(self, robot: int) -> tuple[int, int]:
        r = self.robots[robot]
        return r.lo, r.hi

    def finished(self) -> bool:
        return all(r.finished for r in self.robots)

    def key(self) -> tuple[object, ...]:
        """The supervisor's whole state, hashable (for the exhaustive search)."""
        return (
            tuple(
                (r.progress, r.upto, r.retreat_to, r.retreat_from, r.waited_overtakes)
                for r in self.robots
            ),
            self.privileged,
        )

    def restore(self, key: tuple[object, ...]) -> None:
        """Back to a state `key` returned (the exhaustive search explores from it)."""
        robots, privileged = key
        assert isinstance(robots, tuple)
        assert isinstance(privileged, int)
        for r, (p, u, t, f, w) in zip(self.robots, robots, strict=True):
            r.progress, r.upto, r.retreat_to, r.retreat_from, r.waited_overtakes = p, u, t, f, w
        self.privileged = privileged

    # --- rules -----------------------------------------------------------------------

    def _grant(self) -> list[Command]:
        if any(r.retreat_to is not None for r in self.robots):
            return self._extend_only_free()
        order = (self.privileged, 1 - self.privileged)
        if not self.tie_break:
            # Broken: both judged on the same snapshot, each against the other's old hi.
            snap = [(r.lo, r.hi) for r in self.robots]
            out = []
            for x in order:
                out += self._extend(x, snapshot=snap[1 - x])
            return out
        out = []
        for x in order:
            out += self._extend(x)
        if not out and all(r.waiting or r.finished for r in self.robots) and not self.finished():
            a, b = self.robots
            if not self.viable[a.lo, b.lo]:
                return self._magnet()
        return out

    def _extend_only_free(self) -> list[Command]:
        out: list[Command] = []
        for x in ROBOTS:
            if self.robots[x].retreat_to is None:
                out += self._extend(x)
        return out

    def _extend(self, x: int, snapshot: tuple[int, int] | None = None) -> list[Command]:
        r, o = self.robots[x], self.robots[1 - x]
        olo, ohi = snapshot if snapshot is not None else (o.lo, o.hi)
        granted = False
        while r.upto < r.n and self._ahead_s(r) < self.lookahead_s:
            s = r.upto
            row = self.conflict[s] if x == 0 else self.conflict[:, s]
            if row[olo : ohi + 1].any():
                break
            corner = (s, ohi) if x == 0 else (ohi, s)
            if not self.viable[corner]:
                break
            # The waiting, privileged other robot's next step is protected.
            protected = o.waiting and self.privileged == 1 - x and o.upto < o.n
            if protected and row[o.upto] and self._step_viable(1 - x):
                break
            if o.waiting and o.upto < o.n and row[o.upto]:
                # A new pass through the waiting robot's next step (not the same one going on).
                prev = (self.conflict[s - 1] if x == 0 else self.conflict[:, s - 1]) if s else None
                if prev is None or not prev[o.upto]:
                    o.waited_overtakes += 1
                    self.overtakes[1 - x] += 1
                self.privileged = 1 - x
            r.upto += 1
            granted = True
        if not r.waiting:
            r.waited_overtakes = 0
        return [Limit(x, r.upto - 1)] if granted else []

    def _step_viable(self, x: int) -> bool:
        """Would the waiting robot x's next step be grantable but for the other's growth?"""
        r, o = self.robots[x], self.robots[1 - x]
        s = r.upto
        row = self.conflict[s] if x == 0 else self.conflict[:, s]
        corner = (s, o.hi) if x == 0 else (o.hi, s)
        return not row[o.lo : o.hi + 1].any() and bool(self.viable[corner])

    def _ahead_s(self, r: _Robot) -> float:
        """Motion time granted beyond the segment the robot is known to be on."""
        return float(r.durations[r.progress + 1 : r.upto].sum()) if r.upto > r.progress else 0.0

    def _magnet(self) -> list[Command]:
        """Retreat the robot without privilege (or, if it cannot, the other) to the
        nearest segment of its own path from which both can finish."""
        for x in (1 - self.privileged, self.privileged):
            to = self._retreat_point(x)
            if to is None:
                continue
            r = self.robots[x]
            r.retreat_from = max(r.lo, r.hi)
            r.retreat_to = to
            r.upto = to
            self.retreats[x] += 1
            self.privileged = 1 - x
            return [Retreat(x, to), *self._extend_only_free()]
        a, b = self.robots
        raise SupervisorError(
            f"no schedule from segments ({a.lo}, {b.lo}), even with a retreat: the robots "
            "stand where they cannot both finish; jog one clear and run approach"
        )

    def _retreat_point(self, x: int) -> int | None:
        """The largest t below where robot x stands such that x can run back over its
        segments down to the start of t, all free of the other robot's reservation, and
        stand there (cell t - 1, or 0) with both able to finish."""
        r, o = self.robots[x], self.robots[1 - x]
        grid = self.conflict if x == 0 else self.conflict.T
        ok = self.viable if x == 0 else self.viable.T
        clear = np.asarray(~grid[:, o.lo : o.hi + 1].any(axis=1), dtype=bool)  # free of other
        top = min(r.progress, r.n) - 1  # the last segment it ran: where the way back starts
        for t in range(top, -1, -1):
            # Broken variant: the way back is not checked against where the other stands.
            if not clear[t] and self.safe_retreat:
                return None  # the way back is blocked: not this robot
            if ok[max(0, t - 1), o.lo] and not grid[max(0, t - 1), o.lo]:
                return t
        return None
