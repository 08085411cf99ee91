"""The lockstep segment handshake: every robot starts segment k together and no robot
starts k+1 before every robot has finished k.

Two-phase and level-based (PROTOCOL.md 6.5). Segment k is released by setting all go
lines to the parity of k (on for odd k), in ONE write of a contiguous output range, so
every controller sees the change in the same module update. Each controller, after its
BREAK, sets its done line to the parity of k and reports DONE over TCP. No pulse can be
missed, and a restarted gateway reads from the lines where each robot stands.

A robot's done for segment k is taken from whichever comes first: its done line or its
TCP DONE. TCP is the authority; the line is its cross-check. The engine counts the
line's transitions, so its count can only ever be behind the real one: a line that lags
(the controller publishes its output at its next scan) or aliases (two segments done
within one scan flip it twice in one update) delays what the line confirms, and TCP
confirms instead; it can never confirm a segment that did not run. A stuck line is one
that has not changed at all for the lag while TCP counted on. Lines are read as
transitions, never as bare levels:
with two levels, a line that lags behind a TCP DONE for k still shows parity(k-1), which
equals parity(k+1), and a bare level would "confirm" k+1 before it ran. So a line
confirms segment j only by changing after it was seen confirming j-1. A change with no
segment released is a fault (a wrong-parity line), and so is a line that does not follow
its robot's TCP DONE within LINE_LAG_S (a stuck line).

On any fault (a missed deadline, a module error, a FAULT or lost session on a link, a
stale or out-of-order DONE) no robot is released again: the engine raises LockstepFault
naming the robot (when one is to blame) and the segment, and refuses every later step. A
robot that was moving finishes its segment and holds at the boundary, so the robots end
at most one segment apart.

This module computes nothing geometric; it orchestrates I/O and links.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import structlog
from numpy.typing import NDArray

from drivers.errors import IoError, IoTimeout
from drivers.io.base import IoBackend
from drivers.link import ControllerLink, LinkState
from gateway.geometry.frames import pose_error
from gateway.run.iomap import IoMap, parity
from gateway.run.vocabulary import DoneVia
from protocol import messages as m
from protocol.errors import CellsyncError

log = structlog.get_logger("lockstep")

# How long a done line may lag behind its robot's TCP DONE before it counts as stuck:
# two CX scans (16 ms each) of the controller publishing its output, one module update,
# and margin for a loaded PC.
LINE_LAG_S = 0.25


class LockstepFault(CellsyncError):
    """The handshake stopped. ``robot`` is None when no single robot is to blame."""

    def __init__(self, segment: int, reason: str, robot: str | None = None) -> None:
        self.segment = segment
        self.robot = robot
        self.reason = reason
        who = f"{robot}: " if robot else ""
        super().__init__(f"segment {segment}: {who}{reason}; no robot will be released again")


@dataclass
class SegmentRecord:
    """What happened in one segment; times in seconds of the engine's clock."""

    segment: int
    go_at: float = 0.0  # just before the go write was sent
    go_acked_at: float = 0.0  # the module confirmed the write
    done_at: dict[str, float] = field(default_factory=dict)  # first confirmation per robot
    done_via: dict[str, DoneVia] = field(default_factory=dict)
    controller_times: dict[str, tuple[float, float]] = field(default_factory=dict)
    reads: int = 0  # done-input reads made while waiting

    @property
    def handshake_s(self) -> float:
        return max(self.done_at.values()) - self.go_at if self.done_at else float("nan")


@dataclass
class _Robot:
    line_seen: int = 0  # last segment this robot's done line has confirmed
    tcp_done: int = 0  # last segment this robot's TCP DONE has confirmed
    tcp_at: float = 0.0  # when that TCP DONE arrived
    tcp_times: dict[int, float] = field(default_factory=dict)  # unit -> its TCP DONE's time
    line_level: bool | None = None  # the line's last level read
    line_changed_at: float = 0.0  # when that level was first read

    @property
    def done(self) -> int:
        return max(self.line_seen, self.tcp_done)


class Lockstep:
    def __init__(
        self,
        io: IoBackend,
        iomap: IoMap,
        *,
        run_id: int,
        links: Mapping[str, ControllerLink] | None = None,
        io_timeout_s: float,
        poll_interval_s: float = 0.0,
        line_lag_s: float = LINE_LAG_S,
        block: int = 1,
        clock: Callable[[], float] = time.perf_counter,
        planned: Mapping[str, NDArray[np.float64]] | None = None,
        pose_tolerance_mm: float | None = None,
    ) -> None:
        self.io = io
        self.map = iomap
        self.run_id = run_id
        self.links = dict(links or {})
        self.io_timeout = io_timeout_s
        self.poll_interval = poll_interval_s
        self.line_lag = line_lag_s
        # With the TIMED trigger the lines count blocks of ``block`` segments: every
        # "segment" of this engine (step, released, records) is then a block, and a
        # robot's TCP DONE confirms block j with the DONE of j's last segment.
        self.block = block
        # Each robot's planned pose at the end of each segment (row k: after segment k, in
        # its own frame): every DONE that ends a unit is checked against it, so a run that
        # ends done went where it was planned to (None: no check, a measurement's run).
        self.planned = dict(planned) if planned is not None else None
        if planned is not None and pose_tolerance_mm is None:
            raise ValueError("a plan to check the reports against needs its pose tolerance")
        self.pose_tolerance = pose_tolerance_mm if pose_tolerance_mm is not None else 0.0
        self.last_segment: int | None = None  # the run's last segment (its last block may be short)
        self.dones: dict[str, dict[int, m.Done]] = {name: {} for name in iomap.robots}
        self.clock = clock
        self.released = 0  # last segment released
        self.fault: LockstepFault | None = None
        self.records: list[SegmentRecord] = []
        self._robots = {name: _Robot() for name in iomap.robots}
        self._wake = asyncio.Event()
        self._link_problem: tuple[str, str] | None = None
        # called with each unit just before its go write (the journal records the release)
        self.before_release: Callable[[int], None] | None = None
        # the unit a bad report concerns: the fault names it, not the unit being released
        self._problem_unit: int | None = None
        self._current: SegmentRecord | None = None
        self._by_segment: dict[int, SegmentRecord] = {}
        self._undo: list[Callable[[], None]] = []
        for name, link in self.links.items():
            self._undo.append(link.add_listener(functools.partial(self._on_message, name)))
            self._undo.append(link.add_state_listener(functools.partial(self._on_link, name)))

    def close(self) -> None:
        for undo in self._undo:
            with contextlib.suppress(ValueError):
                undo()
        self._undo.clear()

    # ---------------------------------------------------------------- set-up

    async def prepare(self, first: int) -> None:
        """Before the controllers are armed: go lines to parity(first-1). A controller whose
        go input showed parity(first) when started would start at once, so this comes
        first. The done lines may still show the previous run's last level here: ARM
        resets them (see confirm_ready)."""
        before = first - 1
        self.released = before
        for st in self._robots.values():
            st.line_seen = st.tcp_done = before
            st.tcp_times.clear()
            st.line_level, st.line_changed_at = None, self.clock()
        for seen in self.dones.values():
            seen.clear()
        try:
            await self.io.write_outputs(self.map.go_first, self.map.go_levels(before), self.io_timeout)
        except IoError as exc:
            raise self._stop(first, f"I/O module: {exc}") from None

    async def confirm_ready(self) -> None:
        """After ARM, before START: every done line must show parity(released), which ARM
        set (reaching the module at the controller's next scan: waited for up to the line
        lag). A line that does not is stuck, or wired to something else."""
        first = self.released + 1
        want = parity(self.released)
        limit = self.clock() + self.line_lag
        while True:
            try:
                levels = await self._read()
            except IoError as exc:
                raise self._stop(first, f"I/O module: {exc}") from None
            wrong = [n for n in self.map.robots if levels[self.map.done_offset[n]] != want]
            if not wrong:
                return
            if self.clock() >= limit:
                raise self._stop(
                    first,
                    f"done line shows segment {first}'s parity before it was released "
                    "(stuck line, or a controller ahead of the gateway)",
                    wrong[0],
                )
            if self.poll_interval > 0:
                await asyncio.sleep(self.poll_interval)  # pacing between polls

    # ---------------------------------------------------------------- one segment

    async def step(self, k: int, deadline_s: float) -> SegmentRecord:
        """Release segment k and return once every robot has finished it."""
        if self.fault is not None:
            raise self.fault
        if k != self.released + 1:
            raise self._stop(k, f"segment {k} out of order: {self.released} was the last released")
        for name, st in self._robots.items():
            if st.done < self.released:
                raise self._stop(k, f"not done with segment {self.released}", name)
        self._check_links(k)  # a FAULT or a lost link already seen: release nothing
        await self._tcp_within_one(k)
        self._check_links(k)  # a report that came in meanwhile, checked
        if self.before_release is not None:
            self.before_release(k)  # the journal: released, before the go line changes
        rec = SegmentRecord(segment=k)
        self._current = rec
        self._by_segment[k] = rec
        clock = self.clock
        rec.go_at = clock()
        deadline = rec.go_at + deadline_s
        # Released from the moment the write leaves: a short segment's TCP DONE can
        # arrive before the module's acknowledgement of the write does.
        self.released = k
        try:
            await self.io.write_outputs(self.map.go_first, self.map.go_levels(k), self.io_timeout)
        except IoError as exc:
            raise self._stop(k, f"I/O module: go write failed: {exc}") from None
        rec.go_acked_at = clock()  # (a TCP DONE that beat it is in done_at already: rec is current)
        while len(rec.done_at) < len(self._robots):
            self._check_links(k)
            now = clock()
            if now >= deadline:
                late = [n for n in self.map.robots if n not in rec.done_at]
                raise self._stop(k, f"no done within {deadline_s * 1000:g} ms", late[0])
            try:
                levels = await self._read(min(self.io_timeout, deadline - now))
            except IoTimeout as exc:
                if clock() >= deadline:  # the read was cut short by the segment's deadline
                    continue
                raise self._stop(k, f"I/O module: {exc}") from None
            except IoError as exc:
                raise self._stop(k, f"I/O module: {exc}") from None
            rec.reads += 1
            self._apply_levels(k, levels, rec)
            if len(rec.done_at) < len(self._robots) and self.poll_interval > 0:
                self._wake.clear()
                with contextlib.suppress(TimeoutError):
                    # pacing between polls; a TCP DONE ends the pause early
                    await asyncio.wait_for(self._wake.wait(), self.poll_interval)
        self._check_links(k)
        self._current = None
        self.records.append(rec)
        return rec

    async def _tcp_within_one(self, k: int) -> None:
        """Nothing is released before every robot's TCP DONE of the previous segment is in:
        its report (pose, times) is checked before the robots go on, and a line ahead of
        its controller's reports is miswired (wrong input, a go output read back) and must
        not release anything else. Wait up to the line lag for them."""
        if not self.links:
            return
        limit = self.clock() + self.line_lag
        while True:
            behind = self._reports_behind(k - 1)
            if not behind:
                return
            self._check_links(k)
            left = limit - self.clock()
            if left <= 0:
                st = self._robots[behind[0]]
                raise self._stop(
                    k,
                    f"done line ahead of the controller: the line shows segment {st.line_seen}, "
                    f"the controller reported {st.tcp_done} (miswired done input?)",
                    behind[0],
                )
            self._wake.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), left)

    # ---------------------------------------------------------------- evidence

    async def _read(self, timeout: float | None = None) -> tuple[bool, ...]:
        return await self.io.read_inputs(
            self.map.done_first, self.map.done_count, timeout or self.io_timeout
        )

    def _apply_levels(self, k: int, levels: tuple[bool, ...], rec: SegmentRecord) -> None:
        now = self.clock()
        for name in self.map.robots:
            st = self._robots[name]
            level = levels[self.map.done_offset[name]]
            if level != st.line_level:
                st.line_level, st.line_changed_at = level, now
            if level != parity(st.line_seen):  # the line changed: it confirms line_seen + 1
                nxt = st.line_seen + 1
                if nxt > self.released:
                    raise self._stop(
                        k,
                        f"done line changed to segment {nxt}'s parity, which was not released",
                        name,
                    )
                st.line_seen = nxt
                if nxt == k and name not in rec.done_at:
                    rec.done_at[name], rec.done_via[name] = now, DoneVia.LINE
            # Stuck: the line owes a change (its count trails TCP's), and it has neither
            # changed nor followed the first report it owes for the line lag. Both clocks
            # matter: the first owed report's age alone would call a line stuck whose count
            # fell behind for good (two flips inside one scan show as none) although it
            # moves; the time since its last change alone would call a slow but healthy line
            # stuck (an input filter) before it could show the first report it owes.
            still = now - st.line_changed_at > self.line_lag
            first = st.tcp_times.get(st.line_seen + 1, now)
            behind = st.tcp_done > st.line_seen and now - first > self.line_lag
            if still and behind:
                raise self._stop(
                    k,
                    f"done line stuck: unchanged for {1000 * (now - st.line_changed_at):.0f} ms "
                    f"while the controller reported segment {st.tcp_done} done over TCP; the "
                    f"line still shows segment {st.line_seen}",
                    name,
                )

    def _unit_end(self, unit: int) -> int:
        """The last segment of a unit (a segment, or a TIMED block)."""
        end = unit * self.block
        return end if self.last_segment is None else min(end, self.last_segment)

    def _on_message(self, robot: str, msg: m.Message) -> None:
        if isinstance(msg, m.Done):
            st = self._robots.get(robot)
            if st is None:
                return
            seen = self.dones[robot]
            expected = max(seen, default=self._unit_end(st.tcp_done)) + 1
            if (
                msg.run != self.run_id
                or msg.segment != expected
                or msg.segment > self._unit_end(self.released)
            ):
                self._link_problem = (
                    robot,
                    f"DONE run {msg.run} segment {msg.segment} out of order "
                    f"(expected run {self.run_id} segment {expected}, released {self.released})",
                )
            else:
                seen[msg.segment] = msg
                unit = -(-msg.segment // self.block)
                if msg.segment == self._unit_end(unit):  # the unit is complete
                    self._check_pose(robot, msg)
                    st.tcp_done, st.tcp_at = unit, self.clock()
                    st.tcp_times[unit] = st.tcp_at
                    rec = self._by_segment.get(unit)
                    if rec is not None:
                        rec.controller_times[robot] = (msg.started, msg.ended)
                        if rec is self._current and robot not in rec.done_at:
                            rec.done_at[robot], rec.done_via[robot] = st.tcp_at, DoneVia.TCP
        elif isinstance(msg, m.Fault):
            self._link_problem = (robot, f"controller FAULT {msg.code}: {msg.text}")
        elif isinstance(msg, m.Closing):
            self._link_problem = (robot, f"controller closing the session: {msg.code} {msg.text}")
        self._wake.set()

    def _reports_behind(self, unit: int) -> list[str]:
        """The robots whose TCP DONE of ``unit`` has not arrived."""
        return [n for n in self.links if n in self._robots and self._robots[n].tcp_done < unit]

    def _check_pose(self, robot: str, msg: m.Done) -> None:
        """A unit's last DONE against the plan (inside a TIMED block the arm does not stop
        at segment ends, so only block ends are points it stands at)."""
        if self.planned is None or self._link_problem is not None:
            return
        mm, deg = pose_error((msg.x, msg.y, msg.z, msg.yaw), self.planned[robot][msg.segment])
        if mm > self.pose_tolerance or deg > self.pose_tolerance:
            self._problem_unit = -(-msg.segment // self.block)
            self._link_problem = (
                robot,
                f"reported pose at the end of segment {msg.segment} is {mm:.3f} mm and "
                f"{deg:.3f} deg from the planned point (tolerance {self.pose_tolerance:g})",
            )

    async def settle(self, timeout_s: float) -> None:
        """After the last unit: wait for every robot's DONE of it (its line may have
        confirmed it first), so that every segment's report has been checked."""
        limit = self.clock() + timeout_s
        last = self.released
        while True:
            self._check_links(last)
            behind = self._reports_behind(last)
            if not behind:
                return
            left = limit - self.clock()
            if left <= 0:
                why = f"no DONE report of segment {last} within {timeout_s * 1000:g} ms"
                raise self._stop(last, why, behind[0])
            self._wake.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), left)

    def _on_link(self, robot: str, state: LinkState) -> None:
        if state is not LinkState.READY and self._link_problem is None:
            self._link_problem = (robot, f"link {state.value}")
        self._wake.set()

    def _check_links(self, k: int) -> None:
        if self._link_problem is not None:
            robot, reason = self._link_problem
            unit = k if self._problem_unit is None else min(k, self._problem_unit)
            raise self._stop(unit, reason, robot)

    def _stop(self, k: int, reason: str, robot: str | None = None) -> LockstepFault:
        if self.fault is None:
            self.fault = LockstepFault(k, reason, robot)
            log.error("lockstep stopped", segment=k, robot=robot, reason=reason)
        self._current = None
        return self.fault
