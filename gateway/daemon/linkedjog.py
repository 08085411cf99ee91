"""Jogging the carried object through the daemon: steps, and hold-to-run.

Both are carries of one move planned from where the robots stand
(gateway.geometry.carry.linkedmove), run by the daemon like any run: checked, journalled,
in lockstep, holding the motion privilege.

Hold-to-run plans a few seconds of motion ahead (less near the edge of the workspace) and
starts it at the first key event; every further key event renews a lease of
HOLD_TTL_MS. When the lease runs out (the key was let go, the CLI or its connection died)
the run is stopped at its next segment boundary: both robots finish the short segment in
progress together and hold. If the daemon itself dies, no further segment is released,
so the robots stop at the end of the segment they are in: lockstep is its own deadman.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Awaitable, Callable
from dataclasses import replace
from pathlib import Path
from typing import Any, Protocol

import structlog

from drivers.link import ControllerLink
from gateway.config import CellConfig
from gateway.daemon.jog import HOLD_TTL_MS, JOG_WATCH_S
from gateway.daemon.jogcaps import JogCaps, cartesian_problem
from gateway.daemon.params import number, positive, vector
from gateway.errors import ApiCode, ApiError, ConfigError
from gateway.geometry.carry.linkedmove import HOLD_AHEAD_S, linked_move, object_of
from gateway.geometry.carry.planner import CarryRequest, PlanError, plan
from gateway.run import clocks
from protocol.errors import CellsyncError

log = structlog.get_logger("linkedjog")

StartRun = Callable[[str, str], Awaitable[dict[str, Any]]]  # (move text, started by)


class RunControl(Protocol):
    """What the object jogger needs of the daemon: start a carry, stop the one running."""

    def run_in_progress(self) -> int | None: ...

    def stop_run(self, reason: str) -> bool: ...


class LinkedJogger:
    def __init__(
        self,
        cfg: CellConfig,
        links: dict[str, ControllerLink],
        state_dir: Path,
        start_run: StartRun,
        runs: RunControl,
    ) -> None:
        self.cfg = cfg
        self.links = links
        self.state_dir = state_dir
        self.start_run = start_run
        self.runs = runs
        self._hold: tuple[tuple[float, ...], int] | None = None  # (key velocity, run id)
        self._lease = 0.0
        self._watcher: asyncio.Task[None] | None = None

    async def step(self, params: dict[str, Any]) -> dict[str, Any]:
        """{"by": [dx, dy, dz], "angle": deg, "speed": mm/s, "object": move file text
        (optional: default, the object of the latest run)}: move the carried object."""
        by = vector(params, "by", 3) if "by" in params else (0.0, 0.0, 0.0)
        angle = number(params, "angle") if "angle" in params else 0.0
        speed = positive(params, "speed")
        self._check_caps(speed, 0.0)
        if not any(by) and angle == 0.0:
            raise ApiError(ApiCode.BAD_REQUEST, "a linked jog needs by or angle")
        obj, poses, q4 = await self._here(params)
        move = linked_move(obj, poses, q4, by, angle, speed)
        return await self.start_run(move, "linked jog")

    async def hold(self, params: dict[str, Any]) -> dict[str, Any]:
        """{"v": [vx, vy, vz, w]} (mm/s in the cell frame, deg/s about the object's middle),
        "object" optional: start or renew a hold-to-run move of the carried object."""
        v = vector(params, "v", 4)
        if not any(v):
            raise ApiError(ApiCode.BAD_REQUEST, "v: a velocity, not all zero")
        self._check_caps(math.hypot(v[0], v[1], v[2]), abs(v[3]))
        now = clocks.now()
        running = self.runs.run_in_progress()
        if self._hold is not None and running == self._hold[1]:
            if v == self._hold[0]:
                self._lease = now + HOLD_TTL_MS / 1000.0  # the key is still held
                return {"run": running, "renewed": True}
            self.runs.stop_run("the key changed")
            raise ApiError(ApiCode.BUSY, "changing direction: the last move stops at its boundary")
        obj, poses, q4 = await self._here(params)
        move = self._plan_ahead(obj, poses, q4, v)
        result = await self.start_run(move, "linked jog (hold)")
        self._lease = clocks.now() + HOLD_TTL_MS / 1000.0  # from the start, not the ask
        self._hold = (v, int(result["run"]))
        if self._watcher is None or self._watcher.done():
            self._watcher = asyncio.create_task(self._watch(), name="linked-hold")
        return {**result, "renewed": False}

    async def close(self) -> None:
        if self._watcher is not None:
            self._watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._watcher

    # ---------------------------------------------------------------- internals

    def _check_caps(self, mmps: float, degps: float) -> None:
        """A jog of the object is a jog of every robot: each one's jog caps apply."""
        for name, link in self.links.items():
            if link.welcome is None:
                raise ApiError(ApiCode.UNAVAILABLE, f"{name}: not connected")
            problem = cartesian_problem(JogCaps.of(link.welcome), mmps, degps)
            if problem is not None:
                raise ApiError(ApiCode.SPEED_CAP, f"{name}: {problem}")

    async def _watch(self) -> None:
        """Stop the held move at its next boundary once the lease runs out."""
        while self._hold is not None:
            await asyncio.sleep(JOG_WATCH_S)  # the lease's resolution
            run = self.runs.run_in_progress()
            if run != self._hold[1]:
                break  # it ended by itself (its end, a fault, a stop)
            if clocks.now() > self._lease:
                self.runs.stop_run("the key was let go")
                break
        self._hold = None

    def _plan_ahead(
        self,
        obj: CarryRequest,
        poses: dict[str, Any],
        q4: dict[str, float],
        v: tuple[float, ...],
    ) -> str:
        """The longest look-ahead (of HOLD_AHEAD_S) that plans: moves end at the
        workspace's edge, not inside a refusal."""
        linear = math.hypot(v[0], v[1], v[2])
        speed = linear if linear > 0 else obj.settings.speed_mmps
        angular = abs(v[3]) if v[3] else None
        last: Exception | None = None
        for ahead in HOLD_AHEAD_S:
            by = [x * ahead for x in v[:3]]
            move = linked_move(obj, poses, q4, by, v[3] * ahead, speed, angular)
            req = object_of(move, "<hold>")
            grasps = tuple(replace(g, q4=q4[g.robot]) for g in req.grasps)
            try:
                plan(self.cfg, replace(req, grasps=grasps))
            except PlanError as exc:
                last = exc
                continue
            return move
        raise ApiError(ApiCode.REFUSED, f"the object cannot move that way from here: {last}")

    async def _here(
        self, params: dict[str, Any]
    ) -> tuple[CarryRequest, dict[str, Any], dict[str, float]]:
        """The carried object, and its robots' live poses and joint 4."""
        text, source = params.get("object"), "<object>"
        if text is None:
            text, source = self._latest_object()
        if not isinstance(text, str):
            raise ApiError(ApiCode.BAD_REQUEST, "object: a move file's text")
        try:
            obj = object_of(text, source)
        except ConfigError as exc:
            raise ApiError(ApiCode.BAD_REQUEST, str(exc)) from None
        poses, q4 = {}, {}
        for g in obj.grasps:
            link = self.links.get(g.robot)
            if link is None:
                raise ApiError(
                    ApiCode.REFUSED, f"the object is held by {g.robot}, not in this cell"
                )
            try:
                st = await link.get_state()
            except CellsyncError as exc:
                raise ApiError(ApiCode.UNAVAILABLE, f"{g.robot}: {exc}") from None
            poses[g.robot], q4[g.robot] = st.pose, st.joints[3]
        return obj, poses, q4

    def _latest_object(self) -> tuple[str, str]:
        from gateway.run.journal import Journal, JournalFailed
        from gateway.run.vocabulary import RunKind

        try:
            journal = Journal.in_dir(self.state_dir)
        except JournalFailed as exc:
            raise ApiError(ApiCode.UNAVAILABLE, str(exc)) from None
        with journal:
            # the latest carry's object: a workspace run's task file carries none
            carry = journal.latest(RunKind.CARRY)
            if carry is None:
                raise ApiError(
                    ApiCode.REFUSED,
                    "no run has carried an object yet: give the object (its move file)",
                )
            return carry.move_file, carry.source or f"the object of run {carry.id}"
