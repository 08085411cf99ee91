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
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from drivers.errors import IoError
from drivers.io.base import IoBackend, IoState
from drivers.link import LinkState
from gateway.config import CellConfig
from gateway.daemon import params as req
from gateway.daemon.api import ControlServer
from gateway.daemon.jog import Jogger
from gateway.daemon.linkedjog import LinkedJogger
from gateway.daemon.notify import Notifier
from gateway.daemon.privilege import Grant, Privilege
from gateway.daemon.runs import Runs
from gateway.daemon.status import cell_status
from gateway.daemon.taught import TaughtPositions
from gateway.errors import ApiCode, ApiError, ConfigError
from gateway.geometry.kinematics import ScaraModel
from gateway.run import clocks, reconcile, stopreset
from gateway.run.cell import Cell
from gateway.run.iomap import IoMap, make_io
from gateway.run.journal import Journal, JournalFailed, default_state_dir
from protocol.errors import CellsyncError

if TYPE_CHECKING:
    pass

log = structlog.get_logger("daemon")

# How long a stopping daemon waits for a run to reach its next boundary (the longest
# segment of a carry is well under this) before it cancels it.
RUN_STOP_S = 10.0
IO_RETRY_S = 1.0  # between attempts to open the I/O module while it is down
# The module's state is looked at this often (no I/O while it is up): a module that went
# down (a missed deadline drops its link; a module restarted) is probed back within it,
# and within the backend's own bounded backoff after that.
IO_CHECK_S = 0.5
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
    token, token_problems = read_token_file(cfg)
    if problems or token_problems:
        raise ConfigError(cfg.source, problems + token_problems)
    return token


def read_token_file(cfg: CellConfig) -> tuple[str, list[str]]:
    """The [daemon] token file's token and what is wrong with it (`serve` and `config check`
    refuse the same file): readable, a regular file, unreadable to others, long enough."""
    problems: list[str] = []
    d = cfg.daemon
    token = ""
    if d.token_file is not None:
        try:
            st = os.stat(d.token_file)
            token = Path(d.token_file).read_text(encoding="utf-8").strip()
        except OSError as exc:
            problems.append(f"daemon.token_file: cannot read {d.token_file}: {exc.strerror}")
        else:
            if st.st_mode & 0o007:
                problems.append(
                    f"daemon.token_file: {d.token_file} is readable by others "
                    f"(mode {st.st_mode & 0o777:o}): chmod o-rwx it"
                )
            if len(token) < MIN_TOKEN_CHARS:
                problems.append(
                    f"daemon.token_file: the token must have at least "
                    f"{MIN_TOKEN_CHARS} characters, it has {len(token)}"
                )
    return token, problems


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
        self._token = token
        self.cfg = cfg
        self.cell = Cell(cfg)
        self.io: IoBackend | None = make_io(cfg) if cfg.io is not None else None
        self.iomap = IoMap.from_config(cfg) if cfg.io is not None else None
        self.api = ControlServer(
            runtime_dir, group=cfg.daemon.group, tcp=cfg.daemon.listen, token=token
        )
        self.privilege = Privilege()
        # Nothing moves while no motion privilege is held: the links' heartbeats idle then,
        # and are back at their full pace before a run or a jog sends its first command.
        self.privilege.listeners.append(self._pace_links)
        self._pace_links(None)
        models = {r.name: ScaraModel.from_config(r.kinematics) for r in cfg.robots}
        self.jogger = Jogger(self.cell.links, self.privilege, self.api.publish, models)
        self.notify = notifier or Notifier()
        self.started = clocks.now()
        self.ready = asyncio.Event()
        self._lag_max = 0.0  # the loop's longest lag since the last ping
        self._prober: asyncio.Task[None] | None = None
        self._changed = asyncio.Event()  # a link or the module changed state
        self.metrics: Any = None  # the Prometheus endpoint, if the cell file asks for one
        self.opcua: Any = None  # the OPC UA server, if the cell file asks for one
        self.metrics_port: int | None = None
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
        self.runs = Runs(
            cfg,
            cell_text,
            self.cell,
            self.io,
            self.privilege,
            self.api.publish,
            self.state_dir,
            self._not_ready,
            self._probe_lag,
        )
        self.api.method("run_carry", self.runs.carry)
        self.api.method("run_resume", self.runs.resume)
        self.api.method("run_workspace", self.runs.workspace)
        self.api.method("run_approach", self.runs.approach)
        self.api.method("run_stop", self.runs.stop)
        self.api.method("jog_hold", self.jogger.hold)
        self.linked = LinkedJogger(
            cfg, self.cell.links, self.state_dir, self.runs.start_linked, self.runs
        )
        self.api.method("jog_linked", self.linked.step)
        self.api.method("jog_linked_hold", self.linked.hold)

    async def run(self, stop: asyncio.Event) -> None:
        await self.api.start()
        self._start_metrics()
        await self._start_opcua()
        for name, link in self.cell.links.items():
            link.add_state_listener(functools.partial(self._link_changed, name))
            link.start()
        tasks = [
            asyncio.create_task(self._supervise_io(), name="io"),
            asyncio.create_task(self._await_ready(), name="ready"),
        ]
        interval = self.notify.watchdog_interval()
        if interval is not None:
            tasks.append(asyncio.create_task(self._watchdog(interval), name="watchdog"))
        log.info(
            "serving",
            socket=str(self.api.path),
            tcp=self.api.tcp_port,
            robots=list(self.cell.links),
        )
        try:
            await stop.wait()
        finally:
            self.notify.send(STOPPING=1)
            log.info("stopping")
            task = self.runs.task
            if task is not None and not task.done():
                # Graceful: the segment in progress ends on both robots, then the run
                # ends "stopped" (resumable). Cancelling is the fallback if it hangs.
                self.runs.stop_run("the daemon was stopped")
                try:
                    await asyncio.wait_for(asyncio.shield(task), RUN_STOP_S)
                except TimeoutError:
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await task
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
            await stopreset.stop_all(self.cell.links, EXIT_STOP_S)
            if self.opcua is not None:
                await self.opcua.close()
            if self.metrics is not None:  # its thread ends within its server's poll (0.5 s)
                await asyncio.to_thread(self.metrics.close)
            await self.api.close()
            await self.cell.close()
            if self.io is not None:
                await self.io.close()

    # ---------------------------------------------------------------- background tasks

    async def _supervise_io(self) -> None:
        """The I/O module, supervised as a link is: opened, and whenever it is down (a
        missed deadline drops its link, as a restarted module does) probed until it
        answers again, while no run uses it. Every change is logged, published, in
        `status` with its cause, and counted in readiness (a run is refused, naming it)."""
        io = self.io
        if io is None:
            return
        seen: IoState | None = None
        while True:
            if io.state is IoState.CLOSED:
                with contextlib.suppress(IoError):  # the backend notes why (last_error)
                    await io.open()
            elif io.state is not IoState.READY and not self.runs.running():
                await self._probe_io(io)
            if io.state is not seen:
                self._io_changed(io, seen)
                seen = io.state
            # pacing: the state is looked at, not polled (no I/O while the module is up)
            await asyncio.sleep(IO_CHECK_S if io.state is IoState.READY else IO_RETRY_S)

    async def _probe_io(self, io: IoBackend) -> None:
        """One read of the done lines: the backend reopens its link for it (within its own
        bounded backoff), and the read says whether the module answers again."""
        assert self.iomap is not None
        assert self.cfg.io is not None
        # the module's own deadline: one slower than that is not up, whatever it answers
        with contextlib.suppress(IoError):  # the backend notes why (last_error)
            await io.read_inputs(self.iomap.done_first, 1, self.cfg.io.timeout_s)

    def _io_changed(self, io: IoBackend, was: IoState | None) -> None:
        error = None if io.state is IoState.READY else io.last_error
        if error is None:
            log.info("I/O module up", backend=io.name, was=was.value if was else None)
        else:
            log.warning("I/O module down", backend=io.name, state=io.state.value, error=error)
        self._changed.set()
        self.api.publish({"event": "io", "state": io.state.value, "error": error})
        if self.ready.is_set():
            self.notify.send(STATUS=self._summary())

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
        log.info("ready", seconds=round(clocks.now() - self.started, 3))

    async def _reconcile(self) -> None:
        """Runs left running by a gateway that died get their end, from the controllers'
        own counts, before the daemon says it is ready (gateway.run.reconcile.reconcile)."""
        try:
            journal = Journal.in_dir(self.state_dir)
        except JournalFailed as exc:
            log.error("journal not reconciled", error=str(exc))
            return
        try:
            with journal:
                for line in await reconcile.reconcile(journal, self.cell.links):
                    log.warning("interrupted run ended", detail=line)
        except JournalFailed as exc:
            log.error("journal not reconciled", error=str(exc))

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
        return {
            "ready": self.ready.is_set(),
            "uptime_s": round(clocks.now() - self.started, 3),
            "loop_lag_ms_max": round(lag * 1000.0, 3),
        }

    def _probe_lag(self) -> None:
        """Probe the loop's lag while a run is being started or runs (the daemon's long
        work); idle, the probe would cost more CPU than everything else. Its first timer is
        armed here, before this call returns: work that holds the loop right after (a run's
        start) is measured, not only what comes once the probe's task first runs."""
        if self._prober is None or self._prober.done():
            loop = asyncio.get_running_loop()
            first: asyncio.Future[float] = loop.create_future()
            due = loop.time() + LAG_PROBE_S
            loop.call_at(due, _wake_at, first, due)
            self._prober = asyncio.create_task(self._lag_probe(first), name="lag")

    def _busy(self) -> bool:
        return self.runs.busy()

    def _not_ready(self) -> str | None:
        return None if self._all_up() else f"not every link is up: {self._summary()}"

    async def _lag_probe(self, first: asyncio.Future[float]) -> None:
        """How late a short timer fires: the longest stretch anything held the loop."""
        loop = asyncio.get_running_loop()
        due = await first
        self._lag_max = max(self._lag_max, loop.time() - due)
        while self._busy():
            t0 = loop.time()
            await asyncio.sleep(LAG_PROBE_S)  # the probe's period: its overshoot is the lag
            self._lag_max = max(self._lag_max, loop.time() - t0 - LAG_PROBE_S)

    def _start_metrics(self) -> None:
        """The Prometheus endpoint, where the cell file names one (prometheus.py)."""
        where = self.cfg.daemon.metrics
        if where is None:
            return
        try:  # prometheus_client, an extra: imported only when the cell file asks for it
            from gateway.daemon.prometheus import Telemetry
        except ImportError as exc:
            raise ConfigError(
                self.cfg.source,
                [
                    f"daemon.metrics needs prometheus-client ({exc}): "
                    "pip install 'cellsync[metrics]'"
                ],
            ) from None

        self.metrics = Telemetry(asyncio.get_running_loop(), lambda: self._status({}), self._lag)
        self.metrics_port = self.metrics.start(*where)
        self.api.listeners.append(self.metrics.on_event)
        self.runs.on_segment = self.metrics.on_segment
        log.info("metrics", address=f"{where[0]}:{self.metrics_port}")

    async def _start_opcua(self) -> None:
        """The OPC UA server, where the cell file names one (opcua.py)."""
        where = self.cfg.daemon.opcua
        if where is None:
            return
        try:  # asyncua, an extra: imported only when the cell file asks for it
            from gateway.daemon.opcua import OpcUaServer
        except ImportError as exc:
            raise ConfigError(
                self.cfg.source,
                [f"daemon.opcua needs asyncua ({exc}): pip install 'cellsync[opcua]'"],
            ) from None
        robots = [r.name for r in self.cfg.robots]
        self.opcua = OpcUaServer(
            self.cfg.name,
            robots,
            lambda: self._status({}),
            self._last_runs,
            stop=self._stop_by if self.cfg.daemon.opcua_stop else None,
            token=self._token,
            cert_dir=self.state_dir / "opcua",
        )
        await self.opcua.start(*where)
        self.api.listeners.append(self.opcua.on_event)
        log.info("opcua", address=f"opc.tcp://{where[0]}:{where[1]}/cellsync/")

    def _pace_links(self, grant: Grant | None) -> None:
        for link in self.cell.links.values():
            link.set_idle(grant is None)

    def _last_runs(self) -> list[str]:
        """The journal's last runs, a line each (the OPC UA Journal node)."""
        try:
            with Journal.in_dir(self.state_dir) as journal:
                rows = journal.runs(limit=10)
        except JournalFailed as exc:
            return [f"the journal cannot be read: {exc}"]
        return [
            f"{r.id} {r.kind} {r.outcome} {r.segments} segments, by {r.started_by}" for r in rows
        ]

    def _lag(self) -> float:
        return self._lag_max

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
            ready=self.ready.is_set() and self._all_up(),  # now: not only once at start-up
            privilege=privilege,
            run=self.runs.status,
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

    async def _reset(self, params: dict[str, Any]) -> dict[str, Any]:
        """RESET latched faults (the operator has cleared the cause). Refused by a
        controller whose e-stop is still open; nothing moves."""
        return dict(await stopreset.reset(self.cell.links, req.robots(params, self.cell.links)))

    async def _stop(self, params: dict[str, Any]) -> dict[str, Any]:
        """Stop all motion now (STOP: the arm brakes, a run ends), on every controller that
        can be reached, or on the ones named; a run still being validated or planned ends
        there too, before anything is sent."""
        robots = req.robots(params, self.cell.links)
        return dict(await self._brake(robots, "stopped (all motion) by the operator"))

    async def _brake(self, robots: list[str], reason: str) -> dict[str, list[str]]:
        """The run in progress ends for ``reason``, and every named robot brakes."""
        self.runs.brake_run(reason)
        return await stopreset.stop(self.cell.links, robots)

    async def _stop_by(self, user: str) -> str:
        """Stop all motion for an OPC UA operator (opcua.py): as `cellsync stop`, the
        journal naming who; one line saying which robots confirmed it."""
        reason = f"stopped (all motion) by the operator {user!r} over OPC UA"
        done = await self._brake(list(self.cell.links), reason)
        line = "stopped: " + (", ".join(done["stopped"]) or "none")
        if done["unreachable"]:
            line += "; not reached: " + ", ".join(done["unreachable"])
        return line


def _wake_at(fut: asyncio.Future[float], due: float) -> None:
    """The lag probe's first timer: wakes the probe with the instant it was due."""
    if not fut.done():
        fut.set_result(due)
