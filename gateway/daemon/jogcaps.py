"""The controllers' jog caps, and the one rule that checks a jog against them.

A jog over a cap is refused, never clamped: the daemon checks every jog request with
these functions before a byte goes to a controller, and `cellsync jog --hold` checks
every velocity its keys can send with the same functions before it starts (the
controller checks its caps a third time). Pure: numbers in, the problem's text out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum

from protocol import messages as m


class JogMode(StrEnum):
    """The frame a jog moves in, as the API and the CLI name it (PROTOCOL.md's JOGV knows
    two: a tool jog is sent as a world jog turned by the tool's yaw)."""

    JOINT = "joint"  # each joint on its own (deg/s; joint 3 mm/s)
    WORLD = "world"  # the robot's base frame, as on the pendant
    TOOL = "tool"  # x and y turned with the tool's yaw, z up

    @property
    def wire(self) -> m.JogFrame:
        return m.JogFrame.JOINT if self is JogMode.JOINT else m.JogFrame.WORLD


@dataclass(frozen=True)
class JogCaps:
    mmps: float  # straight-line speed, and joint 3's
    degps: float  # yaw rate, and joints 1, 2 and 4

    @classmethod
    def of(cls, welcome: m.Welcome) -> JogCaps:
        return cls(mmps=welcome.jog_mmps, degps=welcome.jog_degps)

    @classmethod
    def from_json(cls, data: Mapping[str, float]) -> JogCaps:
        return cls(mmps=float(data["mmps"]), degps=float(data["degps"]))

    def as_json(self) -> dict[str, float]:
        return {"mmps": self.mmps, "degps": self.degps}


def joint_problem(caps: JogCaps, axis: int, speed: float) -> str | None:
    """A joint jog's speed against its cap (mm/s for joint 3, else deg/s)."""
    cap, unit = (caps.mmps, "mm/s") if axis == 3 else (caps.degps, "deg/s")
    if speed > cap:
        return f"joint {axis}: {speed:g} {unit} is over the jog cap {cap:g}"
    return None


def cartesian_problem(caps: JogCaps, mmps: float, degps: float) -> str | None:
    """A straight-line jog's speed and yaw rate against the caps."""
    if mmps > caps.mmps:
        return f"{mmps:g} mm/s is over the jog cap {caps.mmps:g}"
    if degps > caps.degps:
        return f"yaw {degps:g} deg/s is over the jog cap {caps.degps:g}"
    return None


def velocity_problem(caps: JogCaps, joint_frame: bool, v: Sequence[float]) -> str | None:
    """A hold-to-run velocity (v1..v4: joints, or x, y, z and yaw) against the caps."""
    if joint_frame:
        for axis, vi in enumerate(v, start=1):
            problem = joint_problem(caps, axis, abs(vi))
            if problem is not None:
                return problem
        return None
    return cartesian_problem(caps, math.hypot(v[0], v[1], v[2]), abs(v[3]))
