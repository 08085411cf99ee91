"""`cellsync serve`: the daemon. asyncio, never forks, logs JSON lines on stdout.

systemd Type=notify: READY=1 once every controller link and the I/O module are up,
STATUS= whenever a link changes, WATCHDOG=1 from a task that checks the daemon's health
(only when the watchdog is ours), STOPPING=1 on SIGTERM. On stop, motion is stopped at
once (STOP), then the links close with BYE.

This module orchestrates; the control API's framing is in api.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import grp
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from drivers.errors import IoError
from drivers.io.base import IoBackend, IoState
from drivers.link import LinkState
from gateway.config import CellConfig
from gateway.daemon import params as req
from gateway.daemon.api import PEER, ControlServer
from gateway.daemon.jog import Jogger
from gateway.daemon.linkedjog import LinkedJogger
from gateway.daemon.notify import Notifier
from gateway.daemon.privilege import Holder, Privilege, PrivilegeBusy
from gateway.daemon.status import cell_status
from gateway.daemon.taught import TaughtPositions
from gateway.errors import ApiCode, ApiError, ConfigError
from gateway.geometry.kinematics import ScaraModel
from gateway.run import recovery
from gateway.run.cell import Cell
from gateway.run.iomap import IoMap, make_io
from gateway.run.journal import Journal, JournalFailed, default_state_dir
from gateway.run.vocabulary import CarryMode, Outcome
from protocol import codec
from protocol import messages as m
from protocol.errors import CellsyncError

if TYPE_CHECKING:
    from gateway.run.carry import Carry

log = structlog.get_logger("daemon")

# How long a stopping daemon waits for a run to reach its next boundary (the longest
# segment of a carry is well under this) before it cancels it.
RUN_STOP_S = 10.0
IO_RETRY_S = 1.0  # between attempts to open the I/O module while it is down
MIN_TOKEN_CHARS = 16  # a TCP token shorter than this is guessable: refused at start-up
# STOP on the way out: a controller on the cell's LAN answers in milliseconds, and one that
# does not still stops its arm when the session closes right after, so exit never waits
# longer than this for a silent controller.
EXIT_STOP_S = 0.25
# The loop's lag is probed this often: a sleep that wakes late by more than this is work
# that held the loop (planning on it would show as seconds; a healthy loop, under a ms).
LAG_PROBE_S = 0.01


def check_state_dir(state_dir: Path) -> None:
    """The state directory can be written and its journal opens: checked before READY=1,
    so that a daemon never announces a cell it cannot journal a run of."""
    problems = []
    try:
        state_dir.mkdir(parents=True, exist_ok=True)
        probe = state_dir / ".cellsync-write-probe"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        problems.append(f"state directory {state_dir}: cannot be written: {exc.strerror or exc}")
    else:
        try:
            Journal.in_dir(state_dir).close()
        except JournalFailed as exc:
            problems.append(str(exc))
    if problems:
        raise ConfigError(str(state_dir), problems)


def check_daemon_config(cfg: CellConfig) -> str:
    """What only the daemon needs, checked before it starts: the [daemon] group exists,
    the token file is readable, long enough and unreadable to others. Returns the token."""
    problems: list[str] = []
    d = cfg.daemon
    if d.group is not None:
        try:
            grp.getgrnam(d.group)
        except KeyError:
            problems.append(f"daemon.group: no group {d.group!r} on this machine")
    token = ""
    if d.token_file is not None:
        try:
            st = os.stat(d.token_file)
            token = Path(d.token_file).read_text(encoding="utf-8").strip()
        except OSError as exc:
            problems.append(f"daemon.token_file: cannot read {d.token_file}: {exc.strerror}")
        else:
            if st.st_mode & 0o007:
                problems.append(f"daemon.token_file: {d.token_file} is readable by others "
                                f"(mode {st.st_mode & 0o777:o}): chmod o-rwx it")  # fmt: skip
            if len(token) < MIN_TOKEN_CHARS:
                problems.append(f"daemon.token_file: the token must have at least "
                                f"{MIN_TOKEN_CHARS} characters, it has {len(token)}")  # fmt: skip
    if problems:
        raise ConfigError(cfg.source, problems)
    return token


class Daemon:
    def __init__(
        self,
        cfg: CellConfig,
        runtime_dir: Path,
        notifier: Notifier | None = None,
        state_dir: Path | None = None,
        cell_text: str = "",
    ) -> None:
        token = check_daemon_config(cfg)
        check_state_dir(state_dir or default_state_dir())
        self.cfg = cfg
        self.cell = Cell(cfg)
        self.io: IoBackend | None = make_io(cfg) if cfg.io is not None else None
        self.iomap = IoMap.from_config(cfg) if cfg.io is not None else None
        self.api = ControlServer(
            runtime_dir, group=cfg.daemon.group, tcp=cfg.daemon.listen, token=token
        )
        self.privilege = Privilege()
        models = {r.name: ScaraModel.from_config(r.kinematics) for r in cfg.robots}
        self.jogger = Jogger(self.cell.links, self.privilege, self.api.publish, models)
        self._run: dict[str, Any] | None = None  # the run in progress, as status shows it
        self._carry: Carry | None = None  # its Carry, for a stop at the next boundary
        self.notify = notifier or Notifier()
        self.started = time.monotonic()
        self.ready = asyncio.Event()
        self._lag_max = 0.0  # the loop's longest lag since the last ping
        self._prober: asyncio.Task[None] | None = None
        self._starting = 0  # run requests being handled now
        self._changed = asyncio.Event()  # a link or the module changed state
        self.api.method("ping", self._ping)
        self.api.method("status", self._status)
        self.api.method("stop", self._stop)
        self.api.method("jog", self._jog)
        self.api.method("teach", self._teach)
        self.api.method("reset", self._reset)
        self.api.method("taught", self._taught)
        self.state_dir = state_dir or default_state_dir()
        self.taught = TaughtPositions(self.state_dir / "taught.json")
        self.cell_text = cell_text
        self._run_task: asyncio.Task[None] | None = None
        self.api.method("run_carry", self._run_carry)
        self.api.method("run_resume", self._run_resume)
        self.api.method("run_stop", self._run_stop)
        self.api.method("jog_hold", self.jogger.hold)
        self.linked = LinkedJogger(cfg, self.cell.links, self.state_dir, self._start_linked, self)
        self.api.method("jog_linked", self.linked.step)
        self.api.method("jog_linked_hold", self.linked.hold)

    async def run(self, stop: asyncio.Event) -> None:
        await self.api.start()
        for name, link in self.cell.links.items():
            link.add_state_listener(functools.partial(self._link_changed, name))
            link.start()
        tasks = [asyncio.create_task(self._open_io(), name="io"),
                 asyncio.create_task(self._await_ready(), name="ready")]  # fmt: skip
        interval = self.notify.watchdog_interval()
        if interval is not None:
            tasks.append(asyncio.create_task(self._watchdog(interval), name="watchdog"))
        log.info("serving", socket=str(self.api.path), tcp=self.api.tcp_port,
                 robots=list(self.cell.links))  # fmt: skip
        try:
            await stop.wait()
        finally:
            self.notify.send(STOPPING=1)
            log.info("stopping")
            if self._run_task is not None and not self._run_task.done():
                # Graceful: the segment in progress ends on both robots, then the run
                # ends "stopped" (resumable). Cancelling is the fallback if it hangs.
                self.stop_run("the daemon was stopped")
                try:
                    await asyncio.wait_for(asyncio.shield(self._run_task), RUN_STOP_S)
                except TimeoutError:
                    self._run_task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await self._run_task
            await self.jogger.close()
            await self.linked.close()
            if self._prober is not None:
                self._prober.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await self._prober
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            await recovery.stop_all(self.cell.links, EXIT_STOP_S)
            await self.api.close()
            await self.cell.close()
            if self.io is not None:
                await self.io.close()

    # ---------------------------------------------------------------- background tasks

    async def _open_io(self) -> None:
        if self.io is None:
            return
        while True:
            try:
                await self.io.open()
            except IoError as exc:
                log.warning("I/O module not reachable", error=str(exc))
                await asyncio.sleep(IO_RETRY_S)  # retry pacing while the module is down
            else:
                log.info("I/O module open", backend=self.io.name)
                self._changed.set()
                return

    def _all_up(self) -> bool:
        links = all(link.state is LinkState.READY for link in self.cell.links.values())
        return links and (self.io is None or self.io.state is IoState.READY)

    async def _await_ready(self) -> None:
        while not self._all_up():
            self._changed.clear()
            await self._changed.wait()
        await self._reconcile()
        self.ready.set()
        self.notify.send(READY=1, STATUS=self._summary())
        self.api.publish({"event": "ready"})
        log.info("ready", seconds=round(time.monotonic() - self.started, 3))

    async def _reconcile(self) -> None:
        """Runs left running by a gateway that died get their end, from the controllers'
        own counts, before the daemon says it is ready (gateway.run.recovery.reconcile)."""
        try:
            journal = Journal.in_dir(self.state_dir)
        except JournalFailed as exc:
            log.error("journal not reconciled", error=str(exc))
            return
        try:
            for line in await recovery.reconcile(journal, self.cell.links):
                log.warning("interrupted run ended", detail=line)
        except JournalFailed as exc:
            log.error("journal not reconciled", error=str(exc))
        finally:
            journal.close()

    async def _watchdog(self, interval: float) -> None:
        while True:
            await asyncio.sleep(interval)  # the watchdog period itself
            problem = self.health()
            if problem is None:
                self.notify.send(WATCHDOG=1)
            else:  # no ping: systemd restarts the daemon (Restart=on-failure)
                log.error("unhealthy: no watchdog ping", problem=problem)

    def health(self) -> str | None:
        """What is broken inside the daemon, or None. The loop is alive (this runs); the
        API must be serving and every link supervised. A controller that is unreachable
        is not a daemon fault: its link keeps trying, and status says so."""
        if not self.api.serving:
            return "the control API is not serving"
        dead = [name for name, link in self.cell.links.items() if not link.supervised]
        if dead:
            return f"the link supervisor of {', '.join(dead)} ended"
        return None

    def _link_changed(self, robot: str, state: LinkState) -> None:
        log.info("link", robot=robot, state=state.value)
        self._changed.set()
        self.api.publish({"event": "link", "robot": robot, "state": state.value})
        if self.ready.is_set():
            self.notify.send(STATUS=self._summary())

    def _summary(self) -> str:
        parts = [f"{n} {link.state.value}" for n, link in self.cell.links.items()]
        if self.io is not None:
            parts.append(f"io {self.io.state.value}")
        return ", ".join(parts)

    # ---------------------------------------------------------------- API methods

    async def _ping(self, params: dict[str, Any]) -> dict[str, Any]:
        """Alive; and the longest the event loop was held since the previous ping."""
        lag, self._lag_max = self._lag_max, 0.0
        return {"ready": self.ready.is_set(), "uptime_s": round(time.monotonic() - self.started, 3),
                "loop_lag_ms_max": round(lag * 1000.0, 3)}  # fmt: skip

    def _probe_lag(self) -> None:
        """Probe the loop's lag while a run is being started or runs (the daemon's long
        work); idle, the probe would cost more CPU than everything else."""
        if self._prober is None or self._prober.done():
            self._prober = asyncio.create_task(self._lag_probe(), name="lag")

    def _busy(self) -> bool:
        return self._starting > 0 or (self._run_task is not None and not self._run_task.done())

    async def _lag_probe(self) -> None:
        """How late a short sleep wakes: the longest stretch anything held the loop."""
        loop = asyncio.get_running_loop()
        while self._busy():
            t0 = loop.time()
            await asyncio.sleep(LAG_PROBE_S)  # the probe's period: its overshoot is the lag
            self._lag_max = max(self._lag_max, loop.time() - t0 - LAG_PROBE_S)

    async def _status(self, params: dict[str, Any]) -> dict[str, Any]:
        if params:
            raise ApiError(ApiCode.BAD_REQUEST, f"status takes no params, got {sorted(params)}")
        grant = self.privilege.grant
        privilege = None if grant is None else grant.as_json()
        return await cell_status(
            self.cfg,
            self.cell.links,
            self.io,
            self.iomap,
            ready=self.ready.is_set(),
            privilege=privilege,
            run=self._run,
        )

    async def _jog(self, params: dict[str, Any]) -> dict[str, Any]:
        return await self.jogger.step(params)

    async def _teach(self, params: dict[str, Any]) -> dict[str, Any]:
        """Record where the robots stand under a name: each robot's pose and joints."""
        name = TaughtPositions.check_name(params.get("name"))
        robots = req.robots(params, self.cell.links)
        record = {}
        for robot in robots:
            link = self.cell.links[robot]
            try:
                st = await link.get_state()
            except CellsyncError as exc:
                raise ApiError(ApiCode.UNAVAILABLE, f"{robot}: {exc}") from None
            record[robot] = {"pose": list(st.pose), "joints": list(st.joints), "at": time.time()}
        self.taught.record(name, record)
        return {"name": name, "robots": record}

    async def _taught(self, params: dict[str, Any]) -> dict[str, Any]:
        return self.taught.all()

    async def _run_carry(self, params: dict[str, Any]) -> dict[str, Any]:
        move = params.get("move")
        if not isinstance(move, str) or not move:
            raise ApiError(ApiCode.BAD_REQUEST, "move: the move file's text")
        from gateway.geometry import movefile

        try:
            movefile.loads(move, "<move file>")  # every problem named, before anything else
        except ConfigError as exc:
            raise ApiError(ApiCode.BAD_REQUEST, str(exc)) from None
        return await self._start_run(params, lambda carry: carry.run(move, self.cell, self.io))

    async def _run_resume(self, params: dict[str, Any]) -> dict[str, Any]:
        run_id = req.identifier(params, "run")
        return await self._start_run(params, lambda carry: carry.resume(run_id, self.cell, self.io))

    async def _run_stop(self, params: dict[str, Any]) -> dict[str, Any]:
        """Stop the run at its next segment boundary (both robots finish the segment in
        progress); it ends "stopped" and can be resumed. `stop` is the one that brakes."""
        run = self.run_in_progress()
        if run is None or not self.stop_run(str(params.get("reason") or "stopped by the operator")):
            raise ApiError(ApiCode.NO_RUN, "no run is in progress")
        return {"run": run, "stopping": True}

    # RunControl, for the object jogger
    def run_in_progress(self) -> int | None:
        return None if self._run is None else int(self._run["run"])

    def stop_run(self, reason: str) -> bool:
        if self._run_task is None or self._run_task.done() or self._carry is None:
            return False
        self._carry.stop(reason)
        return True

    async def _start_linked(self, move: str, started_by: str) -> dict[str, Any]:
        return await self._start_run(
            {"mode": CarryMode.LOCKSTEP},
            lambda carry: carry.run(move, self.cell, self.io),
            started_by,
        )

    async def _start_run(
        self, params: dict[str, Any], start: Callable[[Any], Any], started_by: str = "run"
    ) -> dict[str, Any]:
        """Start a carry in the background; answer once it runs, or with why it did not.
        The loop's lag is probed from here until the run ends."""
        self._starting += 1
        self._probe_lag()
        try:
            return await self._begin_run(params, start, started_by)
        finally:
            self._starting -= 1

    async def _begin_run(
        self, params: dict[str, Any], start: Callable[[Any], Any], started_by: str
    ) -> dict[str, Any]:
        from gateway.run.carry import Carry, CarryOptions
        from gateway.run.errors import CarryFault, CarryRefused

        if not self._all_up():
            raise ApiError(ApiCode.UNAVAILABLE, f"not every link is up: {self._summary()}")
        mode = params.get("mode", CarryMode.LOCKSTEP)
        block = params.get("block", 20)
        most = codec.field_kinds(m.Arm)["block"].hi  # type: ignore[attr-defined]
        if (
            mode not in tuple(CarryMode)
            or isinstance(block, bool)
            or not isinstance(block, int)
            or not 1 <= block <= most
        ):
            raise ApiError(
                ApiCode.BAD_REQUEST, f"mode: lockstep or timed; block: an integer 1..{most}"
            )
        try:
            grant = self.privilege.acquire(Holder.RUN, tuple(self.cell.links), f"a {started_by}")
        except PrivilegeBusy as exc:
            raise ApiError(ApiCode.BUSY, str(exc)) from None
        started: asyncio.Future[int] = asyncio.get_running_loop().create_future()

        def emit(event: dict[str, Any]) -> None:
            nonlocal grant
            kind = event.get("event")
            if kind == "start" and not started.done():
                started.set_result(int(event["run"]))
                grant = self.privilege.relabel(grant, f"run {event['run']} ({started_by})")
                self._run = {"run": event["run"], "mode": event["mode"], "by": started_by,
                             "segment": event["first"] - 1, "of": event["of"]}  # fmt: skip
            elif kind == "segment" and self._run is not None:
                self._run["segment"] = event["segment"]
            self.api.publish({**event, "event": "run." + str(kind)})

        try:  # the grant is the body's from here; until it runs, it is given back on failure
            journal = Journal.in_dir(self.state_dir)
        except JournalFailed as exc:
            self.privilege.release(grant)
            raise ApiError(ApiCode.UNAVAILABLE, f"no run can start: {exc}") from None
        try:
            options = CarryOptions(mode=CarryMode(mode), block=block)
            who = PEER.get() or "the daemon"
            who = who if started_by == "run" else f"{who}, {started_by}"
            carry = Carry(self.cfg, journal, cell_text=self.cell_text, options=options,
                          emit=emit, started_by=who)  # fmt: skip
        except BaseException:
            journal.close()
            self.privilege.release(grant)
            raise
        self._carry = carry

        async def body() -> None:
            try:
                await start(carry)
            except CarryRefused as exc:
                if not started.done():
                    started.set_exception(ApiError(ApiCode.REFUSED, str(exc)))
            except CarryFault as exc:
                report = log.info if exc.outcome is Outcome.STOPPED else log.error
                report("run ended early", outcome=exc.outcome, error=str(exc))
                if not started.done():
                    started.set_exception(ApiError(ApiCode.FAULT, str(exc)))
            except ConfigError as exc:
                if not started.done():
                    started.set_exception(ApiError(ApiCode.BAD_REQUEST, str(exc)))
            except CellsyncError as exc:  # a link lost before the run started
                if not started.done():
                    started.set_exception(ApiError(ApiCode.UNAVAILABLE, str(exc)))
            except Exception as exc:  # a bug must not take the daemon down: log, answer
                log.exception("run failed")
                if not started.done():
                    started.set_exception(ApiError(ApiCode.FAILED, f"{type(exc).__name__}: {exc}"))
            finally:
                journal.close()
                self._run = None
                self.privilege.release(grant)
                if not started.done():
                    started.set_exception(ApiError(ApiCode.FAILED, "the run did not start"))

        self._run_task = asyncio.create_task(body(), name="run")
        return {"run": await started}

    async def _reset(self, params: dict[str, Any]) -> dict[str, Any]:
        """RESET latched faults (the operator has cleared the cause). Refused by a
        controller whose e-stop is still open; nothing moves."""
        return dict(await recovery.reset(self.cell.links, req.robots(params, self.cell.links)))

    async def _stop(self, params: dict[str, Any]) -> dict[str, Any]:
        """Stop all motion now (STOP: the arm brakes, a run ends), on every controller that
        can be reached, or on the ones named."""
        return dict(await recovery.stop(self.cell.links, req.robots(params, self.cell.links)))
