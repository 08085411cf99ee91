"""The policies `cellsync bench workspace` compares, behind one interface.

Each sees what a gateway sees: the reports that reached it (DONE k, BACK k), and answers
with commands to the controllers (Limit, Retreat). Besides cellsync's own (the
Supervisor), they are the baselines:

- sequential: one robot moves at a time, a whole job (cycle) each, alternating;
- zone lock: the best-tuned industrial interlock. One box, the smallest around every place
  where the two robots' swept capsules come within their margins; a robot must hold the
  zone to run any segment whose swept capsules reach into the box; request and grant
  through the gateway (a PLC's role), the holder keeps it until its report shows it past
  its last segment in the box; simultaneous requests alternate;
- the paper's magnet as published (section 4): the robot that first enters the shared
  workspace (the box) is privileged until it has done its job there. The other, before
  each segment, checks the eq. 9 test (its elbow and wrist against the privileged robot's
  links, 2l) at the segment's end pose against the privileged robot's last reported pose;
  if it fails, it goes back along its path to the nearest pose that passes, and tries
  again. As published, the test sees poses, not motion, and positions late by a report;
- bound: each robot alone, never held (no interference: an upper bound, not safe).
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from gateway.geometry.workspace.capsules import Part, capsule_axes
from gateway.geometry.workspace.clearance import Sweep
from gateway.geometry.workspace.paperzone import eq9_clear
from gateway.run.workspace.supervisor import Command, Limit, Retreat, Supervisor

Array = NDArray[np.float64]


class Report(StrEnum):
    """What a robot reports to a policy."""

    DONE = "done"  # it finished a segment forward
    BACK = "back"  # it finished a retreat, at the point it was sent back to


class Policy:
    name = "policy"

    def start(self) -> list[Command]:
        raise NotImplementedError

    def report(self, robot: int, kind: Report, segment: int) -> list[Command]:
        raise NotImplementedError

    @property
    def retreats(self) -> int:
        return 0

    # The live runner's interface (gateway/run/workspace/run.py: Arbiter).
    def done(self, robot: int, segment: int) -> list[Command]:
        return self.report(robot, Report.DONE, segment)

    def retreated(self, robot: int, segment: int) -> list[Command]:
        return self.report(robot, Report.BACK, segment)

    @property
    def overtakes(self) -> list[int]:
        return [0, 0]


class Cellsync(Policy):
    name = "cellsync"

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup

    def start(self) -> list[Command]:
        return self.sup.start()

    def report(self, robot: int, kind: Report, segment: int) -> list[Command]:
        if kind is Report.DONE:
            return self.sup.done(robot, segment)
        return self.sup.retreated(robot, segment)

    @property
    def retreats(self) -> int:
        return sum(self.sup.retreats)


class Bound(Policy):
    name = "bound"

    def __init__(self, n: tuple[int, int]) -> None:
        self.n = n

    def start(self) -> list[Command]:
        return [Limit(0, self.n[0] - 1), Limit(1, self.n[1] - 1)]

    def report(self, robot: int, kind: Report, segment: int) -> list[Command]:
        return []


class Sequential(Policy):
    """Jobs alternate: r1's first, r2's first, r1's second, ..."""

    name = "sequential"

    def __init__(self, jobs: tuple[list[int], list[int]]) -> None:
        # jobs[x]: the last segment of each of robot x's jobs, in order
        self.jobs = jobs
        self.next_job = [0, 0]
        self.turn = 0

    def start(self) -> list[Command]:
        return self._give(self.turn)

    def _give(self, x: int) -> list[Command]:
        if self.next_job[x] >= len(self.jobs[x]):
            other = 1 - x
            if self.next_job[other] < len(self.jobs[other]):
                self.turn = other
                return self._give(other)
            return []
        self.turn = x
        return [Limit(x, self.jobs[x][self.next_job[x]])]

    def report(self, robot: int, kind: Report, segment: int) -> list[Command]:
        k = self.next_job[robot]
        if robot == self.turn and k < len(self.jobs[robot]) and segment == self.jobs[robot][k]:
            self.next_job[robot] += 1
            return self._give(1 - robot)
        return []


class _Lookahead(Policy):
    """Limits grow through a robot's path no more than `lookahead_s` of motion ahead of
    its last report, as the Supervisor's do: the baselines get the same latency budget."""

    def __init__(self, durations: tuple[Array, Array], lookahead_s: float) -> None:
        self.durations = durations
        self.lookahead_s = lookahead_s
        self.progress = [0, 0]
        self.upto = [0, 0]

    def _n(self, x: int) -> int:
        return len(self.durations[x])

    def _room(self, x: int) -> bool:
        p, u = self.progress[x], self.upto[x]
        ahead = float(self.durations[x][p + 1 : u].sum()) if u > p else 0.0
        return u < self._n(x) and ahead < self.lookahead_s


class ZoneLock(_Lookahead):
    name = "zone lock"

    def __init__(
        self,
        needs: tuple[NDArray[np.bool_], NDArray[np.bool_]],
        durations: tuple[Array, Array],
        lookahead_s: float,
    ) -> None:
        super().__init__(durations, lookahead_s)
        self.needs = needs
        self.holder: int | None = None
        self.waiting = [False, False]
        self.last_grant = 1

    def _grow(self, x: int) -> list[Command]:
        before = self.upto[x]
        other = 1 - x
        while self._room(x):
            s = self.upto[x]
            if self.needs[x][s]:
                entering = s == 0 or not self.needs[x][s - 1]
                if self.holder == x and entering and self.waiting[other]:
                    break  # a new visit while the other waits: release first (alternate)
                if self.holder is None and not (self.waiting[other] and self.last_grant == x):
                    self.holder = x
                    self.last_grant = x
                elif self.holder != x:
                    self.waiting[x] = True
                    break
            self.upto[x] += 1
        if self.upto[x] > before and self.holder == x:
            self.waiting[x] = False
        return [Limit(x, self.upto[x] - 1)] if self.upto[x] > before else []

    def start(self) -> list[Command]:
        return self._grow(0) + self._grow(1)

    def report(self, robot: int, kind: Report, segment: int) -> list[Command]:
        x = robot
        self.progress[x] = p = segment + 1
        done = p >= self._n(x)
        if (
            self.holder == x
            and (done or not self.needs[x][p - 1])
            and not self.needs[x][p : self.upto[x]].any()
        ):
            self.holder = None  # clear of the zone: its report says so
        out: list[Command] = []
        for y in (1 - x, x):  # the waiting robot first
            out += self._grow(y)
        return out


def zone_box(a: Sweep, b: Sweep, conflict: NDArray[np.bool_]) -> Array | None:
    """The interference box: where both robots can be. Each robot's axis-aligned box
    around its capsules (radius plus the segment's margin) over every segment that
    conflicts with any of the other's; the zone is their intersection: (2, 3) [min, max],
    or None. A robot outside it cannot meet the other's conflicting segments."""
    boxes = []
    for s, idx in (
        (a, np.flatnonzero(conflict.any(axis=1))),
        (b, np.flatnonzero(conflict.any(axis=0))),
    ):
        if idx.size == 0:
            return None
        lo, hi = _extent(s, idx)
        boxes.append((lo.min(axis=0), hi.max(axis=0)))
    lo = np.maximum(boxes[0][0], boxes[1][0])
    hi = np.minimum(boxes[0][1], boxes[1][1])
    return np.stack([lo, hi]) if np.all(lo <= hi) else None


def _extent(s: Sweep, idx: NDArray[np.intp]) -> tuple[Array, Array]:
    """Per segment in idx: the min and max corner of its capsules, sampled at five points
    of the segment, radius and margin included: two (k, 3) arrays."""
    from gateway.geometry.workspace.capsules import radii

    pad = radii(s.mover.body)[None, :, None] + s.margin[idx][:, None, None]
    lo = np.full((idx.size, 3), np.inf)
    hi = np.full((idx.size, 3), -np.inf)
    for f in (0.0, 0.25, 0.5, 0.75, 1.0):
        ax = s.axes(idx, np.full(idx.size, f))  # (k, PARTS, 2, 3)
        lo = np.minimum(lo, (ax.min(axis=2) - pad).min(axis=1))
        hi = np.maximum(hi, (ax.max(axis=2) + pad).max(axis=1))
    return lo, hi


def in_box(s: Sweep, box: Array) -> NDArray[np.bool_]:
    """Segments whose capsules (radius and margin included) reach into the box."""
    from gateway.geometry.workspace.capsules import radii

    n = s.segments
    idx = np.arange(n)
    pad = radii(s.mover.body)[None, :, None] + s.margin[:, None, None]
    out = np.zeros(n, dtype=bool)
    for f in (0.0, 0.25, 0.5, 0.75, 1.0):
        ax = s.axes(idx, np.full(n, f))
        lo = ax.min(axis=2) - pad
        hi = ax.max(axis=2) + pad
        out |= np.all((hi >= box[0]) & (lo <= box[1]), axis=-1).any(axis=-1)
    return out


class PaperMagnet(_Lookahead):
    """Section 4 as published (module docstring)."""

    name = "paper magnet"

    def __init__(
        self,
        sweeps: tuple[Sweep, Sweep],
        q: tuple[Array, Array],
        shared: tuple[NDArray[np.bool_], NDArray[np.bool_]],
        two_l: float,
        durations: tuple[Array, Array],
        lookahead_s: float,
    ) -> None:
        super().__init__(durations, lookahead_s)
        self.sweeps = sweeps
        self.q = q
        self.shared = shared
        self.two_l = two_l
        self.backing: list[int | None] = [None, None]
        self.privileged: int | None = None
        self._retreats = 0

    @property
    def retreats(self) -> int:
        return self._retreats

    def _points_links(self, x: int, k: int) -> tuple[Array, Array]:
        """Robot x at waypoint k: its (elbow, wrist), and its two links, top view."""
        m = self.sweeps[x].mover
        ax = capsule_axes(m.model, m.body, m.base, self.q[x][k])
        base, elbow = ax[Part.LINK1, 0, :2], ax[Part.LINK1, 1, :2]
        wrist = ax[Part.LINK2, 1, :2]
        return np.array([elbow, wrist]), np.array([[base, elbow], [elbow, wrist]])

    def _clear(self, x: int, k: int) -> bool:
        """Eq. 9: robot x at its waypoint k against the other's last reported one."""
        o = 1 - x
        pts, _ = self._points_links(x, k)
        _, links = self._points_links(o, min(self.progress[o], len(self.q[o]) - 1))
        return eq9_clear(pts, links, self.two_l)

    def _inside(self, x: int) -> bool:
        p, u = self.progress[x], self.upto[x]
        return bool(self.shared[x][max(0, p - 1) : max(u, p + 1)].any())

    def _grow(self, x: int) -> list[Command]:
        if self.backing[x] is not None:
            return []
        before = self.upto[x]
        out: list[Command] = []
        while self._room(x):
            s = self.upto[x]
            if self.shared[x][s] and self.privileged is None:
                self.privileged = x
            if self.privileged is not None and self.privileged != x:
                if not self._clear(x, s + 1):
                    if self.progress[x] >= self.upto[x]:
                        out += self._back(x, x)  # standing and blocked: clear the way
                    break
            elif self.privileged == x and not self._clear(x, s + 1):
                out += self._back(1 - x, x)  # "R2 will be informed and will clear the path"
                break
            self.upto[x] += 1
        if self.upto[x] > before:
            out.insert(0, Limit(x, self.upto[x] - 1))
        return out

    def _back(self, x: int, checker: int) -> list[Command]:
        """The magnet: x goes back along its path to the nearest waypoint that passes."""
        if self.backing[x] is not None or self.progress[x] < self.upto[x]:
            return []
        for k in range(self.progress[x] - 1, -1, -1):
            ok = self._clear(x, k) if checker == x else self._clear_for(checker, x, k)
            if ok:
                self.backing[x] = k
                self.upto[x] = k
                self._retreats += 1
                return [Retreat(x, k)]
        return []

    def _clear_for(self, p: int, x: int, k: int) -> bool:
        """Would the privileged robot p's next pose pass with x at its waypoint k?"""
        pts, _ = self._points_links(p, min(self.upto[p] + 1, len(self.q[p]) - 1))
        _, links = self._points_links(x, k)
        return eq9_clear(pts, links, self.two_l)

    def start(self) -> list[Command]:
        return self._grow(0) + self._grow(1)

    def report(self, robot: int, kind: Report, segment: int) -> list[Command]:
        x = robot
        if kind is Report.DONE:
            self.progress[x] = segment + 1
        else:
            self.progress[x] = self.upto[x] = segment
            self.backing[x] = None
        if self.privileged == x and not self._inside(x):
            self.privileged = None  # it has done its job in the shared workspace
        return self._grow(x) + self._grow(1 - x)
