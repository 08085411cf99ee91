"""`cellsync jog ROBOT --hold`: hold-to-run jogging from a terminal.

A terminal reports key presses, never releases. So each key event (the first press and
every auto-repeat) sends one hold-to-run jog that lasts gateway.daemon.jog.HOLD_TTL_MS: the arm
moves while the key is held and its controller stops it that long after the last event.
Expect a nudge at the first press, a pause for the terminal's repeat delay, then steady
motion. Space stops at once; x, Esc or Ctrl-C stop and quit.

With --linked the keys move the carried object in the cell frame (yaw: a turn about its
middle), both robots together through the planner; letting go stops the move at its next
segment boundary (gateway.daemon.linkedjog).

Keys (the same places in every frame):
    a / d   -/+ x   (joint frame: joint 1)      left / right arrows too
    s / w   -/+ y   (joint 2)                   down / up arrows too
    f / r   -/+ z   (joint 3, mm)
    q / e   -/+ yaw (joint 4)
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
import termios
import tty
from typing import Any

from gateway.cli.output import ExitCode, fail
from gateway.config.tomlreader import read_text
from gateway.daemon.client import Client, Endpoint
from gateway.daemon.jogcaps import JogCaps, JogMode, velocity_problem
from gateway.errors import ApiCode, ApiError

# key -> (axis index, direction). Arrow keys arrive as escape sequences.
KEYS = {
    "a": (0, -1),
    "d": (0, 1),
    "s": (1, -1),
    "w": (1, 1),
    "f": (2, -1),
    "r": (2, 1),
    "q": (3, -1),
    "e": (3, 1),
}
ARROWS = {
    "\x1b[D": "a",
    "\x1b[C": "d",
    "\x1b[B": "s",
    "\x1b[A": "w",
    "\x1bOD": "a",
    "\x1bOC": "d",
    "\x1bOB": "s",
    "\x1bOA": "w",
}
QUIT = ("x", "\x1b", "\x03", "\x04")
LINKED = "cell"  # a linked hold's frame: the carried object moves in the cell frame
AXES = {
    JogMode.JOINT: ("j1", "j2", "j3", "j4"),
    JogMode.WORLD: ("x", "y", "z", "yaw"),
    JogMode.TOOL: ("tool x", "tool y", "z", "yaw"),
    LINKED: ("x", "y", "z", "turn"),
}


def key_line(robot: str, frame: str, speed: float, yaw_speed: float) -> str:
    """What the keys do, in the units each axis moves in: two lines within 80 columns."""
    names = AXES[frame]
    if frame == JogMode.JOINT:  # joint 3 is the quill: a length
        units = f"{speed:g} deg/s (joint 3: {speed:g} mm/s)"
    else:
        units = f"{speed:g} mm/s, yaw {yaw_speed:g} deg/s"
    return (
        f"{robot}, {frame} frame, {units}\n"
        f"hold a/d {names[0]}, s/w {names[1]}, f/r {names[2]}, q/e {names[3]}; "
        "space stops, x quits"
    )


def keys_in(data: str) -> list[str]:
    """The keys of one read from the terminal, arrow sequences as their letters."""
    for seq, key in ARROWS.items():
        data = data.replace(seq, key)
    return list(data)


def velocity(frame: str, key: str, speed: float, yaw_speed: float) -> list[float]:
    axis, sign = KEYS[key]
    v = [0.0, 0.0, 0.0, 0.0]
    v[axis] = sign * (yaw_speed if axis == 3 and frame != JogMode.JOINT else speed)
    return v


def speed_problem(frame: str, speed: float, yaw_speed: float, caps: JogCaps) -> str | None:
    """Why these speeds cannot be used on this robot, or None: every velocity the keys can
    send, checked by the daemon's own rule (gateway.daemon.jogcaps)."""
    for key in KEYS:
        joint = frame == JogMode.JOINT
        problem = velocity_problem(caps, joint, velocity(frame, key, speed, yaw_speed))
        if problem is not None:
            return problem
    return None


async def hold(args: argparse.Namespace, ep: Endpoint) -> int:
    robot, frame, speed = args.robot, args.frame, args.speed
    yaw_speed = args.yaw_speed
    if args.linked:
        robot, frame = "", LINKED
    if not (sys.stdin.isatty() and sys.stdout.isatty()):
        return fail(
            args,
            ApiCode.BAD_REQUEST,
            "--hold needs a terminal: the arm moves only "
            "while a key is held (use --joint, --world or --tool steps otherwise)",
        )
    async with Client(ep) as client:
        st = await client.call("status")
        names = [r["name"] for r in st["robots"]]
        # a linked jog moves every robot: each one's caps apply
        entries = [r for r in st["robots"] if r["name"] == robot or args.linked]
        if not entries:
            return fail(
                args, ApiCode.BAD_REQUEST, f"robot: one of {', '.join(names)}, got {robot!r}"
            )
        for entry in entries:
            if not entry.get("jog_caps"):
                fail(args, ApiCode.UNAVAILABLE, f"{entry['name']}: not connected")
                return ExitCode.BAD_INPUT
            caps = JogCaps.from_json(entry["jog_caps"])
            problem = speed_problem(frame, speed, yaw_speed, caps)
            if problem is not None:
                return fail(args, ApiCode.SPEED_CAP, f"{entry['name']}: {problem}")
        sender = _Linked(client, args.object) if args.linked else _Robot(client, robot, frame)
        return await _keys(sender, robot or "the carried object", frame, speed, yaw_speed)


class _Robot:
    """Key events to one robot's hold-to-run jog (JOGV with a TTL, via the daemon)."""

    def __init__(self, client: Client, robot: str, frame: str) -> None:
        self.client, self.robot, self.frame = client, robot, frame

    async def move(self, v: list[float]) -> None:
        await self.client.call("jog_hold", {"robot": self.robot, "frame": self.frame, "v": v})

    async def stop(self) -> None:
        await self.client.call("stop", {"robots": [self.robot]})


class _Linked:
    """Key events to the carried object's hold-to-run move (a run with a lease)."""

    def __init__(self, client: Client, object_file: str | None) -> None:
        self.client = client
        self.params: dict[str, Any] = {}
        if object_file:
            self.params["object"] = read_text(object_file)

    async def move(self, v: list[float]) -> None:
        await self.client.call("jog_linked_hold", {**self.params, "v": v}, timeout=30)
        self.params.pop("object", None)  # the run now in the journal carries it

    async def stop(self) -> None:
        try:  # at the next segment boundary, both robots together
            await self.client.call("run_stop", {"reason": "stopped from the keyboard"})
        except ApiError as exc:
            if exc.code != ApiCode.NO_RUN:  # nothing is moving
                raise


async def _keys(
    sender: _Robot | _Linked, robot: str, frame: str, speed: float, yaw_speed: float
) -> int:
    loop = asyncio.get_running_loop()
    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    reads: asyncio.Queue[str] = asyncio.Queue()
    names = AXES[frame]
    print(key_line(robot, frame, speed, yaw_speed), flush=True)
    tty.setcbreak(fd)  # keys one by one, no echo; Ctrl-C still signals
    loop.add_reader(fd, lambda: reads.put_nowait(os.read(fd, 64).decode("ascii", "replace")))
    loop.add_signal_handler(signal.SIGINT, lambda: reads.put_nowait("\x03"))
    showing = ""
    try:
        while True:
            data = await reads.get()
            while not reads.empty():  # keys that piled up: only the latest counts
                data += reads.get_nowait()
            keys = keys_in(data)
            if any(k in QUIT for k in keys):
                await sender.stop()
                print("\r\x1b[Kstopped", flush=True)
                return ExitCode.OK
            if " " in keys:
                await sender.stop()
                showing = _show("stopped", showing)
                continue
            moves = [k for k in keys if k in KEYS]
            if not moves:
                continue
            key = moves[-1]
            axis, sign = KEYS[key]
            try:
                await sender.move(velocity(frame, key, speed, yaw_speed))
            except ApiError as exc:  # a limit reached, an e-stop: say so, keep listening
                showing = _show(f"{exc.code}: {exc}", showing)
                continue
            showing = _show(f"moving {'+' if sign > 0 else '-'}{names[axis]}", showing)
    finally:
        loop.remove_reader(fd)
        loop.remove_signal_handler(signal.SIGINT)
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def _show(text: str, showing: str) -> str:
    if text != showing:
        sys.stdout.write(f"\r\x1b[K{text}")
        sys.stdout.flush()
    return text
