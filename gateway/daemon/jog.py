"""Jogging through the daemon: steps, hold-to-run, and the privilege each jog holds.

Step jogs (JOGJ, JOGW) move a robot by a given amount. Hold-to-run jogs (JOGV) move it at
a velocity for HOLD_TTL_MS at most: the CLI sends one at every key event while a key is
held, so the controller itself stops the arm HOLD_TTL_MS after the last one, whatever
happens to the terminal, the CLI, the daemon or the network in between.

Frames: joint (deg/s, mm/s for joint 3), world (the robot's own base frame, as on the
pendant), tool (x and y turned with the tool's yaw, z up: gateway.frames.tool_to_base).
Every request is validated completely here before a byte goes to a controller, and the
controller checks its caps again; a speed over a cap is refused, never clamped.

A jog holds the cell's motion privilege for its robot until the robot stands still again
(a watcher polls its state); another robot's jog or a run is refused meanwhile.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import structlog

from drivers.link import ControllerLink, LinkState
from gateway.daemon.jogcaps import (
    JogCaps,
    JogMode,
    cartesian_problem,
    joint_problem,
    velocity_problem,
)
from gateway.daemon.params import number, positive, vector
from gateway.daemon.privilege import Grant, Holder, Privilege, PrivilegeBusy
from gateway.errors import ApiCode, ApiError
from gateway.geometry.frames import tool_to_base
from gateway.geometry.kinematics import ScaraModel, joint_step_problem, pose_step_problem
from gateway.run import clocks
from protocol import messages as m
from protocol.errors import CellsyncError, ProtocolError

log = structlog.get_logger("jog")

# How long a hold-to-run jog runs on after the last key event: twice the slowest common
# key-repeat period (the Linux console's 10.9/s, 92 ms), with room for an SSH session's
# jitter. At a 20 mm/s jog the arm coasts at most 4 mm past the key's release.
HOLD_TTL_MS = 200
# The watcher's poll of a jogged robot's state: how soon its privilege is given back.
JOG_WATCH_S = 0.05

FRAMES = tuple(JogMode)


class Jogger:
    def __init__(
        self,
        links: dict[str, ControllerLink],
        privilege: Privilege,
        publish: Callable[[dict[str, Any]], None],
        models: Mapping[str, ScaraModel],
    ) -> None:
        self.links = links
        self.privilege = privilege
        self.publish = publish
        self.models = dict(models)  # each robot's kinematics: a step's end is checked
        self._watchers: dict[str, asyncio.Task[None]] = {}
        self._last_command: dict[str, float] = {}

    async def step(self, params: dict[str, Any]) -> dict[str, Any]:
        """{"robot", "mode": "joint", "axis", "delta", "speed"} or {"robot", "mode":
        "world" | "tool", "by": [dx, dy, dz, dyaw], "speed"}."""
        robot, link, caps = self._robot(params)
        mode, speed = params.get("mode"), positive(params, "speed")
        if mode not in FRAMES:
            raise ApiError(ApiCode.BAD_REQUEST, f"mode: one of {', '.join(FRAMES)}, got {mode!r}")
        mode = JogMode(mode)
        model = self.models[robot]
        if mode is JogMode.JOINT:
            axis = params.get("axis")
            if isinstance(axis, bool) or axis not in (1, 2, 3, 4):
                raise ApiError(ApiCode.BAD_REQUEST, f"axis: 1 to 4, got {axis!r}")
            delta = number(params, "delta")
            _check(robot, joint_problem(caps, axis, speed))
            st = await self._state(robot, link)
            _out_of_range(robot, joint_step_problem(model, np.array(st.joints), axis, delta))
            msg: tuple[type[m.Message], dict[str, Any]] = (
                m.JogJoint,
                {"axis": axis, "delta": delta, "speed": speed},
            )
        else:
            by = vector(params, "by", 4)
            _check(robot, cartesian_problem(caps, speed, 0.0))  # the yaw turns at most degps
            st = await self._state(robot, link)
            if mode is JogMode.TOOL:
                by = tuple(float(v) for v in tool_to_base(st.pose[3], by))
            lefty = bool(st.state_flags & m.StateFlag.LEFTY)
            _out_of_range(
                robot, pose_step_problem(model, np.array(st.pose), np.array(by), lefty, st.j4)
            )
            msg = (
                m.JogWorld,
                {"dx": by[0], "dy": by[1], "dz": by[2], "dyaw": by[3], "speed": speed},
            )
        replaced = await self._send(robot, link, f"jog {robot} {mode} step", *msg)
        answer: dict[str, Any] = {"robot": robot, "started": True}
        if replaced is not None:  # said, not hidden: the step before ends where it was
            answer["replaced"] = replaced
        return answer

    async def hold(self, params: dict[str, Any]) -> dict[str, Any]:
        """{"robot", "frame", "v": [v1, v2, v3, v4]}: move at v for HOLD_TTL_MS; all zero
        stops the robot. The CLI sends one at every key event while a key is held."""
        robot, link, caps = self._robot(params)
        frame = params.get("frame")
        if frame not in FRAMES:
            raise ApiError(ApiCode.BAD_REQUEST, f"frame: one of {', '.join(FRAMES)}, got {frame!r}")
        frame = JogMode(frame)
        v = vector(params, "v", 4)
        _check(robot, velocity_problem(caps, frame is JogMode.JOINT, v))
        if frame is JogMode.TOOL:
            yaw = (await self._state(robot, link)).pose[3]
            v = tuple(float(x) for x in tool_to_base(yaw, v))
        fields = {
            "frame": frame.wire,
            "v1": v[0],
            "v2": v[1],
            "v3": v[2],
            "v4": v[3],
            "ttl_ms": HOLD_TTL_MS,
        }
        await self._send(robot, link, f"jog {robot} {frame} hold", m.JogVelocity, fields)
        return {"robot": robot, "ttl_ms": HOLD_TTL_MS}

    async def close(self) -> None:
        for task in self._watchers.values():
            task.cancel()
        for task in list(self._watchers.values()):
            with contextlib.suppress(asyncio.CancelledError):
                await task

    # ---------------------------------------------------------------- internals

    def _robot(self, params: dict[str, Any]) -> tuple[str, ControllerLink, JogCaps]:
        robot = params.get("robot")
        link = self.links.get(robot) if isinstance(robot, str) else None
        if link is None or not isinstance(robot, str):
            raise ApiError(
                ApiCode.BAD_REQUEST, f"robot: one of {', '.join(self.links)}, got {robot!r}"
            )
        if link.state is not LinkState.READY or link.welcome is None:
            raise ApiError(ApiCode.UNAVAILABLE, f"{robot}: link {link.state.value}")
        return robot, link, JogCaps.of(link.welcome)

    async def _state(self, robot: str, link: ControllerLink) -> m.State:
        try:
            return await link.get_state()
        except CellsyncError as exc:
            raise ApiError(ApiCode.REFUSED, f"{robot}: {exc}") from None

    async def _send(
        self,
        robot: str,
        link: ControllerLink,
        detail: str,
        cls: type[m.Message],
        fields: dict[str, Any],
    ) -> str | None:
        """Send the jog under the privilege; the detail of the jog of this robot it replaced
        (a new jog replaces the one in progress, as on the controller), or None."""
        try:  # built here first: a value the wire cannot carry is bad input, nothing sent
            build: Callable[..., m.Message] = cls  # every request class takes a seq
            build(seq=0, **fields)
        except ProtocolError as exc:
            raise ApiError(ApiCode.BAD_REQUEST, f"{robot}: {exc}") from None
        held = self.privilege.grant
        try:
            grant = self.privilege.acquire(Holder.JOG, (robot,), detail)
        except PrivilegeBusy as exc:
            raise ApiError(ApiCode.BUSY, str(exc)) from None
        replaced = held.detail if held is not None else None
        self._last_command[robot] = clocks.now()
        try:
            await link.ok(cls, **fields)
        except CellsyncError as exc:
            self.privilege.release(grant)
            raise ApiError(ApiCode.REFUSED, str(exc)) from None
        self._watch(robot, link, grant)
        return replaced

    def _watch(self, robot: str, link: ControllerLink, grant: Grant) -> None:
        task = self._watchers.get(robot)
        if task is not None and not task.done():
            return  # the running watcher gives back whichever grant is current
        self.publish({"event": "jog", "robot": robot, "state": "moving", "detail": grant.detail})
        self._watchers[robot] = asyncio.create_task(self._watcher(robot, link), name="jog-watch")

    async def _watcher(self, robot: str, link: ControllerLink) -> None:
        """Give the privilege back once the robot stands still and no hold is pending."""
        ttl = HOLD_TTL_MS / 1000.0
        while True:
            await asyncio.sleep(JOG_WATCH_S)  # the poll period of a jogged robot
            recent = clocks.now() - self._last_command.get(robot, -math.inf) < ttl
            try:
                moving = bool((await link.get_state()).state_flags & m.StateFlag.MOVING)
            except CellsyncError:
                moving = False  # link gone: its controller stops the arm on the read timeout
            if not moving and not recent:
                break
        grant = self.privilege.grant
        if grant is not None and grant.holder is Holder.JOG and grant.robots == (robot,):
            self.privilege.release(grant)
        self.publish({"event": "jog", "robot": robot, "state": "stopped"})


def _out_of_range(robot: str, problem: str | None) -> None:
    """A step whose end the robot cannot reach: bad input, refused before anything moves."""
    if problem is not None:
        raise ApiError(ApiCode.BAD_REQUEST, f"{robot}: {problem}")


def _check(robot: str, problem: str | None) -> None:
    if problem is not None:
        raise ApiError(ApiCode.SPEED_CAP, f"{robot}: {problem}")
