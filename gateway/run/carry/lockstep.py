"""The lockstep segment handshake: every robot starts segment k together and no robot
starts k+1 before every robot has finished k.

Every release an edge on one line (PROTOCOL.md 6.5). Each robot has two go lines: A, the
release pulse, and B, the released unit's parity as a level. Releasing unit k raises A and
sets B to the parity of k, for every robot in ONE write of a contiguous output range, so
every controller sees the change in the same module update; GO_PULSE_S after the module
acknowledged it A is cleared again (a second write, while the robots move), and it stays
off at least as long before the next release. A fast input turns A's rising edge into an
INT.EVENT within 2 ms, and a V+ system connects only one fast input to an interrupt
[REL 12.4, INT.EVENT]: one line per robot carries every release. A controller that
polls reads B's level. Each controller, after its BREAK, sets its done line to the
parity of k and reports DONE over TCP. A restarted gateway reads from the lines where
each robot stands.

A robot's done for segment k is taken from whichever comes first: its done line or its
TCP DONE. TCP is the authority; the line is its cross-check. The engine counts the
line's transitions, so its count can only ever be behind the real one: a line that lags
(the controller publishes its output at its next scan) or aliases (two segments done
within one scan flip it twice in one update, or not at all as the engine reads it)
delays what the line confirms, and TCP confirms instead; it can never confirm a segment
that did not run. Lines are read as transitions, never as bare levels while a robot may
be moving: with two levels, a line that lags behind a TCP DONE for k still shows
parity(k-1), which equals parity(k+1), and a bare level would "confirm" k+1 before it ran.
A change with no segment released is a fault (a wrong-parity line).

Every AUDIT_PERIOD_S the lines are audited. A line whose count has followed its robot's
reports to within one segment is alive: that passes, with no hold. A line further behind
(stuck, or skipping the changes of segments shorter than the scan) is checked as a level
where its level is definite: every robot has reported segment j and stands still, so each
done line must show parity(j) within the line lag (a scan to publish it, and the module).
That audit at rest holds the release until the line shows it (a scan at most), each time
at the other level than the last (a line stuck at either level fails within two), and
runs once more at the end of the run; a line that fails it is stuck (or wired to
something else). Segments shorter than the scan cannot fault it: a robot at rest has
published its level, whatever happened between. With the controllers' scan known, an
audit also faults a line that fell two behind over units each longer than two scans: a
line skips a change only when two dones fall within one scan, so that one is stuck at
whichever level.

A slow link is a pause, not a fault. Nothing is released before every robot's TCP DONE
of the previous segment is in (its pose is checked first): while a link is alive the
engine waits for the report, and the run goes on when it comes (``pauses``). A link
silent past its read timeout ends its session (drivers/link.py), and the engine faults
naming it and the silence. A line ahead of its controller's reports is only a fault on
evidence: the controller answered a PING the engine sent after the line had shown the
segment done for the line lag, and its DONE had not come before that answer (TCP keeps
order, and a controller sends a DONE before its done output can change): its done input
is not that controller's output.

On any fault (a missed deadline, a module error, a FAULT or lost session on a link, a
stale or out-of-order DONE) no robot is released again: the engine raises LockstepFault
naming the robot (when one is to blame) and the segment, and refuses every later step. A
robot that was moving finishes its segment and holds at the boundary, so the robots end
at most one segment apart.

This module computes nothing geometric; it orchestrates I/O and links.
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import contextlib
import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import structlog
from numpy.typing import NDArray

from drivers.errors import IoError, IoTimeout
from drivers.io.base import IoBackend
from drivers.link import ControllerLink, LinkState
from gateway.geometry.frames import pose_error
from gateway.run.clocks import now
from gateway.run.errors import RunFault
from gateway.run.iomap import IoMap, parity
from gateway.run.vocabulary import DoneVia
from protocol import messages as m
from protocol.errors import CellsyncError

log = structlog.get_logger("lockstep")

# Waits with a bound use asyncio.timeout, never asyncio.wait_for: on Python 3.11,
# wait_for loses the task's cancel when the awaited thing completes in the same loop
# iteration (CPython bpo-42130, fixed in 3.12, where wait_for is built on timeout), and a
# run loop that lost its cancel goes on after the daemon asked it to end.
# How long a done line may lag behind its robot's TCP DONE before it counts as stuck:
# two CX scans (16 ms each) of the controller publishing its output, one module update,
# and margin for a loaded PC.
LINE_LAG_S = 0.25
# The lines are audited at rest (every robot still, its level definite) before a release
# about this often, each audit at the other level than the last: a stuck line is found
# within two of these (each ending at the next segment boundary, so each with one
# segment's handshake) and the line lag (tests/gateway/run/test_detection_time.py measures it
# on the virtual clock). An audit costs a scan at most (the done output
# published), some 1 % of the run at this period.
AUDIT_PERIOD_S = 1.0
# A release held longer than this for a robot's TCP DONE (its line already showed it) is
# counted as a pause: a slow link. Shorter waits are the normal race of line and report.
PAUSE_MIN_S = 0.01
# Beyond two scans, what a unit must last for its done line's change to be sure to show:
# the module's update and the engine's polls between them.
ALIAS_MARGIN_S = 0.01
# The go pulse (line A, PROTOCOL.md 6.5): held on this long after the module acknowledged
# the release, and off at least this long before the next release raises it again. A fast
# input answers within 2 ms [SC]; twice that lets it latch the edge, and see the low
# level between two edges. NOT CONFIRMED: the shortest pulse a fast input takes. A unit
# longer than the pulse hides it; a shorter one waits for it (bench carry measures it).
GO_PULSE_S = 0.004
# The done-line reads remembered for the skipping check: some seconds of back-to-back reads,
# more than the units it looks back over.
READS_KEPT = 4096


class LockstepFault(RunFault):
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
    pause_s: float = 0.0  # how long its release waited for the previous segment's reports
    audited: bool = False  # the lines were audited at rest before its release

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
    probe: asyncio.Task[None] | None = None  # a PING asking whether the line is ahead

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
        clock: Callable[[], float] = now,
        planned: Mapping[str, NDArray[np.float64]] | None = None,
        pose_tolerance_mm: float | None = None,
        scan_s: float | None = None,
        go_pulse_s: float = GO_PULSE_S,
    ) -> None:
        self.io = io
        self.go_pulse = go_pulse_s  # the go pulse's width, and its least low time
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
        # called with each unit right after its go write was answered, while the robots
        # move (the journal records what completed before it, off the release's path)
        self.after_release: Callable[[int], None] | None = None
        # the unit a bad report concerns: the fault names it, not the unit being released
        self._problem_unit: int | None = None
        self._current: SegmentRecord | None = None
        self._by_segment: dict[int, SegmentRecord] = {}
        # the line reads whose levels were applied: (sent, answered), for _no_skipping
        # One read at a time, so both times only grow along the list: searched by bisection
        self._reads: collections.deque[tuple[float, float]] = collections.deque(maxlen=READS_KEPT)
        self._undo: list[Callable[[], None]] = []
        self.pauses = 0  # releases held for a slow link's reports (longer than PAUSE_MIN_S)
        self.pause_max_s = 0.0
        self.audits = 0  # audits of the lines, before releases and at the end
        self.audit_holds = 0  # of them, those at rest that held a release
        self._audited_at = -float("inf")
        self._audited_level: bool | None = None
        self._go_low_at = -float("inf")  # when the go pulse was last cleared (acknowledged)
        self.audit_period = AUDIT_PERIOD_S
        # The controllers' slowest I/O scan (None: unknown). A line can skip a change only
        # when two dones fall within one scan: with the scan known, a line that fell two
        # behind over units each longer than two scans did not skip them; it is stuck.
        self.scan = scan_s
        for name, link in self.links.items():
            self._undo.append(link.add_listener(functools.partial(self._on_message, name)))
            self._undo.append(link.add_state_listener(functools.partial(self._on_link, name)))

    def close(self) -> None:
        for st in self._robots.values():
            if st.probe is not None:
                st.probe.cancel()
                st.probe = None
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
            levels = self.map.go_levels(before)
            await self.io.write_outputs(self.map.go_first, levels, self.io_timeout)
        except IoError as exc:
            raise self._stop(first, f"I/O module: {exc}") from None

    async def confirm_ready(self) -> None:
        """After ARM, before START: every done line must show parity(released), which ARM
        set (reaching the module at the controller's next scan: waited for up to the line
        lag). A line that does not is stuck, or wired to something else."""
        first = self.released + 1
        want = parity(self.released)
        wrong = await self._lines_not_showing(want, first)
        if wrong:
            raise self._stop(
                first,
                f"done line shows segment {first}'s parity before it was released "
                "(stuck line, or a controller ahead of the gateway)",
                wrong[0],
            )
        # an audit at rest: every line definite
        self._audited_at, self._audited_level = self.clock(), want

    async def _lines_not_showing(self, want: bool, k: int) -> list[str]:
        """Read the done lines until every one shows ``want`` or the line lag has passed
        (the controllers publish at their next scan): the robots whose line does not."""
        limit = self.clock() + self.line_lag
        while True:
            try:
                levels = await self._read()
            except IoError as exc:
                raise self._stop(k, f"I/O module: {exc}") from None
            wrong = [n for n in self.map.robots if levels[self.map.done_offset[n]] != want]
            if not wrong or self.clock() >= limit:
                return wrong
            if self.poll_interval > 0:
                await asyncio.sleep(self.poll_interval)  # pacing between polls

    # ---------------------------------------------------------------- one segment

    async def step(self, k: int, deadline_s: float) -> SegmentRecord:
        """Release segment k and return once every robot has finished it."""
        self._may_release(k)
        paused = await self._reports_in(k)
        self._check_links(k)  # a report that came in meanwhile, checked
        audited = await self._audit_if_due(k)
        if self.before_release is not None:
            self.before_release(k)  # the journal: released, before the go line changes
        if self.map.pulsed:  # the pulse's low time since the last clear: hardware timing
            low = self._go_low_at + self.go_pulse - self.clock()
            if low > 0:
                await asyncio.sleep(low)
        rec = SegmentRecord(segment=k, pause_s=paused, audited=audited)
        self._current = rec
        self._by_segment[k] = rec
        clock = self.clock
        rec.go_at = clock()
        deadline = rec.go_at + deadline_s
        # Released from the moment the write leaves: a short segment's TCP DONE can
        # arrive before the module's acknowledgement of the write does.
        self.released = k
        try:
            release = self.map.go_levels(k, raised=self.map.pulsed)
            await self.io.write_outputs(self.map.go_first, release, self.io_timeout)
        except IoError as exc:
            raise self._stop(k, f"I/O module: go write failed: {exc}") from None
        rec.go_acked_at = clock()  # (a TCP DONE that beat it is in done_at already: rec is current)
        # the pulse is cleared at this instant, while the robots move (None: no pulse)
        clear_at = rec.go_acked_at + self.go_pulse if self.map.pulsed else None
        if self.after_release is not None:
            self.after_release(k)
        clear_at = await self._dones_in(k, rec, deadline, deadline_s, clear_at)
        if clear_at is not None:  # every robot done within the pulse: clear it, then go on
            self._check_links(k)
            wait = clear_at - clock()
            if wait > 0:
                await asyncio.sleep(wait)  # the pulse's width: hardware timing
            await self._clear_pulse(k, float("inf"))
        self._check_links(k)
        self._current = None
        self.records.append(rec)
        return rec

    def _may_release(self, k: int) -> None:
        """Segment k is the next, every robot is done with the last, no fault is known."""
        if self.fault is not None:
            raise self.fault
        if k != self.released + 1:
            raise self._stop(k, f"segment {k} out of order: {self.released} was the last released")
        for name, st in self._robots.items():
            if st.done < self.released:
                raise self._stop(k, f"not done with segment {self.released}", name)
        self._check_links(k)  # a FAULT or a lost link already seen: release nothing

    async def _audit_if_due(self, k: int) -> bool:
        """The done lines' audit, once per audit period: True if this release is audited."""
        if not (self.links and k > 2 and self.clock() - self._audited_at >= self.audit_period):
            return False
        if all(st.line_seen >= k - 2 for st in self._robots.values()):
            # Every line has followed its reports to within one segment (its count can
            # only lag): it is alive, and that is the audit, with no hold.
            self._audited_at = self.clock()
            self.audits += 1
            return True
        if parity(k - 1) != self._audited_level:
            # A line behind (stuck, or short segments skipping its changes): audit it at
            # rest, at the other level than the last audit at rest (a line stuck at either
            # level fails within two).
            await self.audit(k, k - 1)
            self.audit_holds += 1
            return True
        return False

    async def _dones_in(
        self,
        k: int,
        rec: SegmentRecord,
        deadline: float,
        deadline_s: float,
        clear_at: float | None,
    ) -> float | None:
        """Poll the done lines (a TCP DONE ends a pause early) until every robot is done
        with segment k, clearing the go pulse at ``clear_at`` on the way; a robot not done
        by ``deadline`` is a fault. Returns the pulse's clear time if it is still due."""
        clock = self.clock
        while len(rec.done_at) < len(self._robots):
            self._check_links(k)
            if clear_at is not None and clock() >= clear_at and clock() < deadline:
                if await self._clear_pulse(k, deadline):
                    clear_at = None
                continue  # (a clear cut short by the deadline: the deadline's fault, next)
            now = clock()
            if now >= deadline:
                late = [n for n in self.map.robots if n not in rec.done_at]
                raise self._stop(k, f"no done within {deadline_s * 1000:g} ms", late[0])
            try:
                sent = clock()
                levels = await self._read(min(self.io_timeout, deadline - now))
            except IoTimeout as exc:
                if clock() >= deadline:  # the read was cut short by the segment's deadline
                    continue
                raise self._stop(k, f"I/O module: {exc}") from None
            except IoError as exc:
                raise self._stop(k, f"I/O module: {exc}") from None
            rec.reads += 1
            self._reads.append((sent, clock()))
            self._apply_levels(k, levels, rec)
            if len(rec.done_at) < len(self._robots) and self.poll_interval > 0:
                pause = self.poll_interval
                if clear_at is not None:
                    pause = max(0.0, min(pause, clear_at - clock()))
                self._wake.clear()
                with contextlib.suppress(TimeoutError):
                    # pacing between polls; a TCP DONE ends the pause early
                    async with asyncio.timeout(pause):
                        await self._wake.wait()
        return clear_at

    async def _clear_pulse(self, k: int, deadline: float) -> bool:
        """Go line A off again (B keeps k's parity): the next release is a rising edge.
        False: the write was cut short by the segment's ``deadline`` (not yet cleared)."""
        try:
            timeout = min(self.io_timeout, deadline - self.clock())
            await self.io.write_outputs(self.map.go_first, self.map.go_levels(k), timeout)
        except IoTimeout as exc:
            if self.clock() >= deadline:
                return False
            raise self._stop(k, f"I/O module: go pulse clear failed: {exc}") from None
        except IoError as exc:
            raise self._stop(k, f"I/O module: go pulse clear failed: {exc}") from None
        self._go_low_at = self.clock()
        return True

    async def _reports_in(self, k: int) -> float:
        """Nothing is released before every robot's TCP DONE of the previous segment is
        in: its report (pose, times) is checked before the robots go on. While a link is
        alive its report is waited for, however slow (a pause, counted); a link that falls
        silent ends its session, which faults here. Returns how long it waited."""
        if not self.links:
            return 0.0
        t0 = self.clock()
        while True:
            behind = self._reports_behind(k - 1)
            if not behind:
                break
            self._check_links(k)
            for name in behind:
                self._probe_if_ahead(name, k - 1)
            self._wake.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self.line_lag):  # a report, or look again
                    await self._wake.wait()
        waited = self.clock() - t0
        if waited > PAUSE_MIN_S:
            self.pauses += 1
            self.pause_max_s = max(self.pause_max_s, waited)
            log.info(
                "release paused for a report",
                segment=k,
                ms=round(waited * 1000, 1),
                robots=[n for n in self.links if n in self._robots],
            )
        return waited

    def _probe_if_ahead(self, robot: str, unit: int) -> None:
        """A line that has shown ``unit`` done for the line lag without its controller's
        report: ask the controller (a PING). TCP keeps order and a controller sends its
        DONE before its done output changes, so a PONG that comes back before the DONE is
        evidence that the line is not this controller's (a miswired done input)."""
        st = self._robots[robot]
        link = self.links.get(robot)
        if link is None or st.probe is not None or st.line_seen < unit:
            return
        rec = self._by_segment.get(unit)
        shown = rec.done_at.get(robot) if rec is not None else None
        if shown is None or self.clock() - shown < self.line_lag:
            return
        st.probe = asyncio.get_running_loop().create_task(self._probe(robot, link, unit, shown))

    async def _probe(self, robot: str, link: ControllerLink, unit: int, shown: float) -> None:
        st = self._robots[robot]
        sent = self.clock()
        try:
            await link.ping()
        except CellsyncError:
            return  # no answer: no evidence (a slow link; a silent one ends its session)
        finally:
            st.probe = None
        if st.tcp_done < unit and self._link_problem is None:
            self._link_problem = (
                robot,
                f"done line ahead of the controller: the line showed segment {unit} done "
                f"{1000 * (sent - shown):.0f} ms before a PING that the controller answered "
                f"without reporting it (it last reported segment {st.tcp_done}): the done "
                "input is not this controller's output",
            )
        self._wake.set()

    async def audit(self, k: int, reported: int) -> None:
        """Every robot has reported unit ``reported`` and stands still: each done line must
        show its parity within the line lag (the controller publishes it at its next
        scan). A line that does not is stuck, or wired to something else; the fault names
        unit k. A line that does is definite: its count catches up (it may have missed
        flips of short segments)."""
        want = parity(reported)
        wrong = await self._lines_not_showing(want, k)
        if wrong:
            st = self._robots[wrong[0]]
            raise self._stop(
                k,
                f"done line stuck: the controller reported segment {reported} done "
                f"{1000 * (self.clock() - st.tcp_at):.0f} ms ago and stands still, and its "
                f"done line still shows segment {reported - 1}'s parity after "
                f"{self.line_lag * 1000:g} ms",
                wrong[0],
            )
        if self.scan is not None:
            self._no_skipping(k, reported)
        now = self.clock()
        for name in self.map.robots:
            st = self._robots[name]
            if st.line_level != want:
                st.line_level, st.line_changed_at = want, now
            st.line_seen = max(st.line_seen, reported)
        self._audited_at, self._audited_level = now, want
        self.audits += 1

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

    def _no_skipping(self, k: int, reported: int) -> None:
        """A line whose count is two or more behind, where every unit it missed lasted
        longer than two scans (reported start to end), and a read of the line fell where
        it had to show a changed level: it cannot have skipped them. Without such a read
        (the gateway, or the module's answers, held up meanwhile: a loaded PC) the count
        lagging is no evidence: the line may have changed twice between two reads."""
        assert self.scan is not None
        least = 2.0 * self.scan + ALIAS_MARGIN_S
        for name in self.map.robots:
            st = self._robots[name]
            if st.line_seen >= reported - 1:
                continue
            units = range(st.line_seen + 1, reported + 1)
            spans = [self._unit_span(name, u) for u in units]
            read = any(self._read_while_showing(name, u) for u in units[::2])
            if read and all(sp is not None and sp > least for sp in spans):
                shortest = min(sp for sp in spans if sp is not None)
                raise self._stop(
                    k,
                    f"done line stuck: it has not followed segments {units.start} to "
                    f"{units.stop - 1}, each at least {1000 * shortest:.0f} ms long, more than "
                    f"two scans of {1000 * self.scan:g} ms (a line cannot skip those)",
                    name,
                )

    def _read_while_showing(self, robot: str, unit: int) -> bool:
        """Whether a read whose levels were applied was sent and answered while a line
        that follows had to show ``unit``'s parity: from its TCP DONE plus two scans (the
        controller's output scan, the module's input) until the next unit's release plus
        that unit's own length (its line cannot change before it has run)."""
        assert self.scan is not None
        st = self._robots[robot]
        done_at, nxt = st.tcp_times.get(unit), self._by_segment.get(unit + 1)
        span = self._unit_span(robot, unit + 1)
        if done_at is None or nxt is None or span is None:
            return False
        start, end = done_at + 2.0 * self.scan + ALIAS_MARGIN_S, nxt.go_at + span
        # the first read sent at or after ``start`` is answered first of those (reads are
        # one at a time): whether any fits is whether it does
        reads = self._reads
        i = bisect.bisect_left(reads, start, key=lambda r: r[0])
        return i < len(reads) and reads[i][1] <= end

    def _unit_span(self, robot: str, unit: int) -> float | None:
        """How long a unit lasted on a robot, by its reports (None: not reported)."""
        seen = self.dones[robot]
        first, last = (unit - 1) * self.block + 1, self._unit_end(unit)
        if first not in seen or last not in seen:
            return None
        return seen[last].ended - seen[first].started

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
        confirmed it first), so that every segment's report has been checked, then audit
        the lines at rest. ``timeout_s``: at least the links' read timeout (a slow link's
        report is waited for; a silent one ends its session first)."""
        limit = self.clock() + timeout_s
        last = self.released
        while True:
            self._check_links(last)
            behind = self._reports_behind(last)
            if not behind:
                break
            left = limit - self.clock()
            if left <= 0:
                why = f"no DONE report of segment {last} within {timeout_s * 1000:g} ms"
                raise self._stop(last, why, behind[0])
            for name in behind:
                self._probe_if_ahead(name, last)
            self._wake.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(min(left, self.line_lag)):
                    await self._wake.wait()
        if last > 0 and self.links:
            await self.audit(last, last)

    def _on_link(self, robot: str, state: LinkState) -> None:
        if state is not LinkState.READY and self._link_problem is None:
            why = self.links[robot].last_error if robot in self.links else None
            self._link_problem = (robot, f"link {state.value}" + (f": {why}" if why else ""))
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
