"""A model of the shared-workspace protocol (PROTOCOL.md section 8), explored exhaustively.

What is modelled, as the real parts behave:

- the gateway: the real Supervisor (gateway/run/workspace/supervisor.py), fed the reports in the
  order they arrive, its commands queued to each controller;
- each controller (the V+ segment loop with a limit, protocol/vplus/cs_motion.v2): it
  starts segment k only if k is within the last LIMIT it received and it sees its PRIV
  line on; it runs a RETREAT backwards segment by segment; it reports each segment's end;
- the links: one FIFO each way per controller, any number of messages in flight, each
  delivered whenever (TCP: in order, late by any amount);
- the PRIV lines: the gateway's level reaches the controller after a scan, i.e. at any
  later step (each line's seen level is state of its own);
- a gateway crash, once, at any step: it stops reading and deciding; the I/O module's
  watchdog drops both PRIV lines (seen late, like any level); what was sent still arrives.

Every interleaving of those steps is explored (breadth first, so a counterexample is a
shortest trace). Checked in every state: the two robots' swept volumes never conflict
(collision), and no robot is overtaken twice while it waits (bounded waiting). Checked
over the graph: no reachable state without a step unless both robots are done or the
gateway is gone (deadlock), and from every state without a crash both can still finish
(no livelock).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from gateway.run.workspace.supervisor import Command, Limit, Retreat, Supervisor, SupervisorError

# Controller state: (pos, motion, limit_seen, retreat_to, priv_seen), motion 0 / +1 / -1.
Ctrl = tuple[int, int, int, int | None, bool]


class State(NamedTuple):  # a tuple: built and hashed in C (millions of each per proof)
    sup: tuple[object, ...]
    ctrl: tuple[Ctrl, Ctrl]
    to_ctrl: tuple[tuple[Command, ...], tuple[Command, ...]]
    to_gw: tuple[tuple[tuple[str, int], ...], tuple[tuple[str, int], ...]]
    priv_set: tuple[bool, bool]
    crashed: bool


@dataclass
class Result:
    states: int
    transitions: int
    collision: list[str] | None = None
    deadlock: list[str] | None = None
    livelock: list[str] | None = None
    unbounded_wait: list[str] | None = None
    max_overtakes: int = 0
    retreats: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.collision or self.deadlock or self.livelock or self.unbounded_wait)


class Model:
    def __init__(
        self,
        conflict: NDArray[np.bool_],
        durations: tuple[NDArray[np.float64], NDArray[np.float64]],
        lookahead_s: float,
        start: tuple[int, int] = (0, 0),
        *,
        crash: bool = True,
        **broken: bool,
    ) -> None:
        self.conflict = np.asarray(conflict, dtype=bool)
        self._conflict_rows: list[list[bool]] = self.conflict.tolist()
        self.n = (len(durations[0]), len(durations[1]))
        self.sup = Supervisor(conflict, durations, lookahead_s, **broken)
        self.start = start
        self.crash = crash

    # --- the steps ------------------------------------------------------------------

    def initial(self) -> State:
        cmds = self.sup.start(self.start)
        to: list[tuple[Command, ...]] = [(), ()]
        for c in cmds:
            to[c.robot] += (c,)
        ctrl = tuple((p, 0, p - 1, None, True) for p in self.start)
        return State(
            self.sup.key(), (ctrl[0], ctrl[1]), (to[0], to[1]), ((), ()), (True, True), False
        )

    def occupancy(self, s: State, x: int) -> tuple[int, ...]:
        """The swept volumes the robot is inside: one while it moves; standing at the start
        of segment p, both p - 1 and p (its point is in each)."""
        c = s.ctrl[x]
        pos, motion = c[0], c[1]
        if motion > 0:
            return (pos,)
        if motion < 0:
            return (pos - 1,)
        if pos == 0:
            return (0,) if self.n[x] > 0 else ()
        return (pos - 1, pos) if pos < self.n[x] else (pos - 1,)

    def collides(self, s: State) -> bool:
        """A collision is possible only if every volume one robot is inside conflicts with
        every volume the other is inside (a point inside two volumes is in each)."""
        a, b = self.occupancy(s, 0), self.occupancy(s, 1)
        rows = self._conflict_rows  # lists: a numpy scalar lookup costs 20 times more
        return all(rows[i][j] for i in a for j in b)

    def finished(self, s: State) -> bool:
        return all(c[0] == self.n[x] and c[1] == 0 and not s.to_gw[x] for x, c in enumerate(s.ctrl))

    def steps(self, s: State) -> list[tuple[str, State]]:
        out: list[tuple[str, State]] = []
        for x in (0, 1):
            out += self._controller(s, x)
            if s.ctrl[x][4] != s.priv_set[x]:
                out.append(
                    (
                        f"r{x + 1} sees PRIV {'on' if s.priv_set[x] else 'off'}",
                        _with_ctrl(s, x, (*s.ctrl[x][:4], s.priv_set[x])),
                    )
                )
            if not s.crashed and s.to_gw[x]:
                out.append(self._gateway(s, x))
        if self.crash and not s.crashed:
            out.append(
                (
                    "gateway crashes; the module drops PRIV",
                    State(s.sup, s.ctrl, s.to_ctrl, s.to_gw, (False, False), True),
                )
            )
        return out

    def _controller(self, s: State, x: int) -> list[tuple[str, State]]:
        pos, motion, limit, back, priv = s.ctrl[x]
        out: list[tuple[str, State]] = []
        name = f"r{x + 1}"
        if s.to_ctrl[x]:
            cmd, rest = s.to_ctrl[x][0], s.to_ctrl[x][1:]
            if isinstance(cmd, Limit):
                c: Ctrl = (pos, motion, cmd.last, back, priv)
                what = f"{name} gets LIMIT {cmd.last}"
            else:
                c = (pos, motion, limit, cmd.to, priv)
                what = f"{name} gets RETREAT {cmd.to}"
            t = _with_ctrl(s, x, c)
            to = list(t.to_ctrl)
            to[x] = rest
            out.append((what, State(t.sup, t.ctrl, (to[0], to[1]), t.to_gw, t.priv_set, t.crashed)))
        if motion == 0 and priv:
            if back is not None and pos > back:
                out.append(
                    (
                        f"{name} starts back over segment {pos - 1}",
                        _with_ctrl(s, x, (pos, -1, limit, back, priv)),
                    )
                )
            elif back is None and pos < self.n[x] and pos <= limit:
                out.append(
                    (f"{name} starts segment {pos}", _with_ctrl(s, x, (pos, 1, limit, back, priv)))
                )
        if motion > 0:
            t = _with_ctrl(s, x, (pos + 1, 0, limit, back, priv))
            out.append((f"{name} ends segment {pos}", _report(t, x, ("done", pos))))
        if motion < 0:
            p = pos - 1
            if back is not None and p == back:
                t = _with_ctrl(s, x, (p, 0, p - 1, None, priv))
                out.append((f"{name} is back at segment {p}", _report(t, x, ("back", p))))
            else:
                out.append(
                    (f"{name} is back at segment {p}", _with_ctrl(s, x, (p, 0, limit, back, priv)))
                )
        return out

    def _gateway(self, s: State, x: int) -> tuple[str, State]:
        (kind, seg), rest = s.to_gw[x][0], s.to_gw[x][1:]
        self.sup.restore(s.sup)
        try:
            cmds = self.sup.done(x, seg) if kind == "done" else self.sup.retreated(x, seg)
        except SupervisorError:
            cmds = []
        to = list(s.to_ctrl)
        for c in cmds:
            to[c.robot] += (c,)
        gw = list(s.to_gw)
        gw[x] = rest
        said = ", ".join(_say(c) for c in cmds) or "nothing"
        return (
            f"gateway reads r{x + 1} {kind.upper()} {seg}: {said}",
            State(self.sup.key(), s.ctrl, (to[0], to[1]), (gw[0], gw[1]), s.priv_set, s.crashed),
        )

    # --- the search -----------------------------------------------------------------

    def explore(self, limit: int = 2_000_000, stop_at_first: bool = False) -> Result:
        init = self.initial()
        parent: dict[State, tuple[State, str] | None] = {init: None}
        edges: dict[State, list[State]] = {}
        todo = deque([init])
        res = Result(states=0, transitions=0)
        while todo:
            s = todo.popleft()
            res.states += 1
            if res.states > limit:
                raise RuntimeError(f"more than {limit} states")
            self.sup.restore(s.sup)
            over = max(r.waited_overtakes for r in self.sup.robots)
            res.max_overtakes = max(res.max_overtakes, over)
            if self.collides(s) and res.collision is None:
                res.collision = _trace(parent, s)
            if over > 1 and res.unbounded_wait is None:
                res.unbounded_wait = _trace(parent, s)
            if stop_at_first and not res.ok:
                return res
            nxt = self.steps(s)
            res.transitions += len(nxt)
            # A crash is always possible; a state where nothing else is, is stuck.
            moves = [t for what, t in nxt if not what.startswith("gateway crashes")]
            if not moves and not s.crashed and not self.finished(s) and res.deadlock is None:
                res.deadlock = _trace(parent, s)
                if stop_at_first:
                    return res
            edges[s] = [t for _, t in nxt]
            for what, t in nxt:
                if t not in parent:
                    parent[t] = (s, what)
                    todo.append(t)
        # Livelock: every crash-free state can still reach a finished state.
        back: dict[State, list[State]] = {}
        for s, ts in edges.items():
            for t in ts:
                back.setdefault(t, []).append(s)
        good = {s for s in edges if self.finished(s)}
        frontier = deque(good)
        while frontier:
            t = frontier.popleft()
            for s in back.get(t, []):
                if s not in good:
                    good.add(s)
                    frontier.append(s)
        stuck = [s for s in edges if not s.crashed and s not in good]
        if stuck and res.deadlock is None:
            res.livelock = _trace(parent, min(stuck, key=lambda s: len(_trace(parent, s))))
        return res


def _with_ctrl(s: State, x: int, c: Ctrl) -> State:
    ctrl = list(s.ctrl)
    ctrl[x] = c
    return State(s.sup, (ctrl[0], ctrl[1]), s.to_ctrl, s.to_gw, s.priv_set, s.crashed)


def _report(s: State, x: int, msg: tuple[str, int]) -> State:
    gw = list(s.to_gw)
    gw[x] = gw[x] + (msg,)
    return State(s.sup, s.ctrl, s.to_ctrl, (gw[0], gw[1]), s.priv_set, s.crashed)


def _say(c: Command) -> str:
    if isinstance(c, Limit):
        return f"LIMIT {c.last} to r{c.robot + 1}"
    assert isinstance(c, Retreat)
    return f"RETREAT {c.to} to r{c.robot + 1}"


def _trace(parent: dict[State, tuple[State, str] | None], s: State) -> list[str]:
    out: list[str] = []
    cur: State | None = s
    while cur is not None and (p := parent[cur]) is not None:
        out.append(p[1])
        cur = p[0]
    return out[::-1]
