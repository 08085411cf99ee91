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
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import structlog

from drivers.errors import IoError
from drivers.io.base import IoBackend, IoState
from drivers.link import LinkState
from gateway.api import ApiError, ControlServer
from gateway.cell import Cell
from gateway.config import CellConfig
from gateway.journal import default_state_dir
from gateway.lockstep import make_io
from gateway.notify import Notifier
from protocol import messages as m
from protocol.errors import CellsyncError

log = structlog.get_logger("daemon")

IO_RETRY_S = 1.0  # between attempts to open the I/O module while it is down


class Daemon:
    def __init__(
        self,
        cfg: CellConfig,
        runtime_dir: Path,
        notifier: Notifier | None = None,
        state_dir: Path | None = None,
        cell_text: str = "",
    ) -> None:
        self.cfg = cfg
        self.cell = Cell(cfg)
        self.io: IoBackend | None = make_io(cfg) if cfg.io is not None else None
        self.api = ControlServer(runtime_dir)
        self.notify = notifier or Notifier()
        self.started = time.monotonic()
        self.ready = asyncio.Event()
        self._changed = asyncio.Event()  # a link or the module changed state
        self.api.method("ping", self._ping)
        self.api.method("status", self._status)
        self.api.method("stop", self._stop)
        self.api.method("jog", self._jog)
        self.api.method("teach", self._teach)
        self.api.method("reset", self._reset)
        self.api.method("taught", self._taught)
        self.taught_file = (state_dir or default_state_dir()) / "taught.json"
        self.state_dir = state_dir or default_state_dir()
        self.cell_text = cell_text
        self._run_task: asyncio.Task[None] | None = None
        self.api.method("run_carry", self._run_carry)
        self.api.method("run_resume", self._run_resume)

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
        log.info("serving", socket=str(self.api.path), robots=list(self.cell.links))
        try:
            await stop.wait()
        finally:
            self.notify.send(STOPPING=1)
            log.info("stopping")
            if self._run_task is not None and not self._run_task.done():
                self._run_task.cancel()  # the run ends as aborted, robots held at a boundary
                with contextlib.suppress(asyncio.CancelledError):
                    await self._run_task
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            await self._stop({})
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
        self.ready.set()
        self.notify.send(READY=1, STATUS=self._summary())
        self.api.publish({"event": "ready"})
        log.info("ready", seconds=round(time.monotonic() - self.started, 3))

    async def _watchdog(self, interval: float) -> None:
        while True:
            await asyncio.sleep(interval)  # the watchdog period itself
            # The loop is alive (this ran); report health only then.
            self.notify.send(WATCHDOG=1)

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
        return {"ready": self.ready.is_set(), "uptime_s": round(time.monotonic() - self.started, 3)}

    async def _status(self, params: dict[str, Any]) -> dict[str, Any]:
        if params:
            raise ApiError("bad_request", f"status takes no params, got {sorted(params)}")
        robots = []
        for name, link in self.cell.links.items():
            entry: dict[str, Any] = {"name": name, "link": link.state.value}
            if link.state is LinkState.READY:
                try:
                    st = await link.get_state()
                except CellsyncError as exc:
                    entry["error"] = str(exc)
                else:
                    entry.update(
                        joints=list(st.joints), pose=list(st.pose), error=st.error, run=st.run,
                        segment=st.segment,
                        flags=[f.name for f in m.StateFlag if st.state_flags & f],
                    )  # fmt: skip
            robots.append(entry)
        io = None if self.io is None else {"backend": self.io.name, "state": self.io.state.value}
        return {"cell": self.cfg.name, "ready": self.ready.is_set(), "robots": robots, "io": io}

    async def _jog(self, params: dict[str, Any]) -> dict[str, Any]:
        """One jog step: {"robot", "mode": "joint", "axis", "delta", "speed"} or
        {"robot", "mode": "world", "by": [dx, dy, dz, dyaw], "speed"}. Everything is
        checked here first (the controller checks its caps again); nothing is clamped."""
        robot = params.get("robot")
        link = self.cell.links.get(robot) if isinstance(robot, str) else None
        if link is None:
            raise ApiError(
                "bad_request", f"robot: one of {', '.join(self.cell.links)}, got {robot!r}"
            )
        if link.state is not LinkState.READY or link.welcome is None:
            raise ApiError("unavailable", f"{robot}: link {link.state.value}")
        mode, speed = params.get("mode"), _number(params, "speed")
        if not speed > 0:
            raise ApiError("bad_request", f"speed must be positive, got {speed}")
        caps = link.welcome
        try:
            if mode == "joint":
                axis = params.get("axis")
                if axis not in (1, 2, 3, 4):
                    raise ApiError("bad_request", f"axis: 1 to 4, got {axis!r}")
                cap = caps.jog_mmps if axis == 3 else caps.jog_degps
                if speed > cap:
                    raise ApiError(
                        "speed_cap", f"{robot} joint {axis}: {speed:g} is over the jog cap {cap:g}"
                    )
                await link.ok(m.JogJoint, axis=axis, delta=_number(params, "delta"), speed=speed)
            elif mode == "world":
                by = params.get("by")
                if not (isinstance(by, list) and len(by) == 4):
                    raise ApiError("bad_request", "by: [dx, dy, dz, dyaw]")
                vals = [_number({"v": v}, "v") for v in by]
                if speed > caps.jog_mmps:
                    raise ApiError(
                        "speed_cap",
                        f"{robot}: {speed:g} mm/s is over the jog cap {caps.jog_mmps:g}",
                    )
                await link.ok(
                    m.JogWorld, dx=vals[0], dy=vals[1], dz=vals[2], dyaw=vals[3], speed=speed
                )
            else:
                raise ApiError("bad_request", f"mode: joint or world, got {mode!r}")
        except CellsyncError as exc:
            raise ApiError("refused", str(exc)) from None
        return {"robot": robot, "started": True}

    async def _teach(self, params: dict[str, Any]) -> dict[str, Any]:
        """Record where the robots stand under a name: each robot's pose and joints."""
        name = params.get("name")
        if not (isinstance(name, str) and name.replace("-", "").replace("_", "").isalnum()):
            raise ApiError("bad_request", f"name: letters, digits, '-' and '_', got {name!r}")
        robots = params.get("robots") or list(self.cell.links)
        if not isinstance(robots, list) or not set(robots) <= set(self.cell.links):
            raise ApiError("bad_request", f"robots: some of {', '.join(self.cell.links)}")
        record = {}
        for robot in robots:
            link = self.cell.links[robot]
            try:
                st = await link.get_state()
            except CellsyncError as exc:
                raise ApiError("unavailable", f"{robot}: {exc}") from None
            record[robot] = {"pose": list(st.pose), "joints": list(st.joints), "at": time.time()}
        taught = self._load_taught()
        taught[name] = record
        self.taught_file.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.taught_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(taught, indent=1, sort_keys=True))
        tmp.replace(self.taught_file)  # atomic: a crash leaves the old file or the new
        return {"name": name, "robots": record}

    async def _taught(self, params: dict[str, Any]) -> dict[str, Any]:
        return self._load_taught()

    def _load_taught(self) -> dict[str, Any]:
        try:
            data: dict[str, Any] = json.loads(self.taught_file.read_text())
        except FileNotFoundError:
            return {}
        return data

    async def _run_carry(self, params: dict[str, Any]) -> dict[str, Any]:
        move = params.get("move")
        if not isinstance(move, str) or not move:
            raise ApiError("bad_request", "move: the move file's text")
        return await self._start_run(params, lambda carry: carry.run(move, self.cell, self.io))

    async def _run_resume(self, params: dict[str, Any]) -> dict[str, Any]:
        run_id = params.get("run")
        if isinstance(run_id, bool) or not isinstance(run_id, int):
            raise ApiError("bad_request", f"run: a run id, got {run_id!r}")
        return await self._start_run(params, lambda carry: carry.resume(run_id, self.cell, self.io))

    async def _start_run(
        self, params: dict[str, Any], start: Callable[[Any], Any]
    ) -> dict[str, Any]:
        """Start a carry in the background; answer once it runs, or with why it did not."""
        from gateway.carry import Carry, CarryFault, CarryOptions, CarryRefused
        from gateway.journal import Journal

        if self._run_task is not None and not self._run_task.done():
            raise ApiError("busy", "a run is in progress")
        if not self._all_up():
            raise ApiError("unavailable", f"not every link is up: {self._summary()}")
        mode = params.get("mode", "lockstep")
        block = params.get("block", 20)
        if mode not in ("lockstep", "timed") or not isinstance(block, int) or block < 1:
            raise ApiError("bad_request", "mode: lockstep or timed; block: a positive integer")
        started: asyncio.Future[int] = asyncio.get_running_loop().create_future()

        def emit(event: dict[str, Any]) -> None:
            if event.get("event") == "start" and not started.done():
                started.set_result(int(event["run"]))
            self.api.publish({**event, "event": "run." + str(event.get("event"))})

        journal = Journal.in_dir(self.state_dir)
        options = CarryOptions(mode=mode, block=block, expected_skew_ms=self.cfg.expected_skew_ms)
        carry = Carry(self.cfg, journal, cell_text=self.cell_text, options=options, emit=emit)

        async def body() -> None:
            try:
                await start(carry)
            except CarryRefused as exc:
                if not started.done():
                    started.set_exception(ApiError("refused", str(exc)))
            except CarryFault as exc:
                log.error("run stopped on a fault", error=str(exc))
                if not started.done():
                    started.set_exception(ApiError("fault", str(exc)))
            finally:
                journal.close()

        self._run_task = asyncio.create_task(body(), name="run")
        return {"run": await started}

    async def _reset(self, params: dict[str, Any]) -> dict[str, Any]:
        """RESET latched faults (the operator has cleared the cause). Refused by a
        controller whose e-stop is still open; nothing moves."""
        robots = params.get("robots") or list(self.cell.links)
        if not isinstance(robots, list) or not set(robots) <= set(self.cell.links):
            raise ApiError("bad_request", f"robots: some of {', '.join(self.cell.links)}")
        done, refused = [], {}
        for name in robots:
            try:
                await self.cell.links[name].ok(m.Reset)
                done.append(name)
            except CellsyncError as exc:
                refused[name] = str(exc)
        return {"reset": done, "refused": refused}

    async def _stop(self, params: dict[str, Any]) -> dict[str, Any]:
        """Stop all motion now, on every controller that can be reached."""
        stopped, unreachable = [], []
        for name, link in self.cell.links.items():
            if link.state is not LinkState.READY:
                unreachable.append(name)
                continue
            try:
                await link.ok(m.Stop)
                stopped.append(name)
            except CellsyncError:
                unreachable.append(name)
        return {"stopped": stopped, "unreachable": unreachable}


def _number(params: dict[str, Any], key: str) -> float:
    v = params.get(key)
    if (
        isinstance(v, bool)
        or not isinstance(v, int | float)
        or v != v
        or v in (float("inf"), float("-inf"))
    ):
        raise ApiError("bad_request", f"{key} must be a finite number, got {v!r}")
    return float(v)
