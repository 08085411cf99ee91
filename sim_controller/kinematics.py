"""The simulated controller's own SCARA kinematics (scalar, one pose at a time).

Deliberately separate from gateway/kinematics: a real controller computes its kinematics
in its own firmware, so the simulator does too. That makes it an independent check of the
gateway's vectorized model: if both agree, neither has a sign error the other shares.

Convention (as V+ reports a Cobra s600): joints in degrees, except joint 3 (the quill) in
mm, positive downwards; tool pose (x, y, z, yaw) in mm and degrees in the robot's base
frame; z = z_top - q3; yaw = q1 + q2 + q4. RIGHTY is q2 < 0 (elbow to the right when seen
from above with the arm pointing away), LEFTY is q2 > 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


class Unreachable(ValueError):
    """The pose is outside the arm's workspace or its joint limits in this configuration."""

    def __init__(self, reason: str, *, joint_limit: bool = False) -> None:
        super().__init__(reason)
        self.joint_limit = joint_limit


@dataclass(frozen=True)
class ArmGeometry:
    a1: float = 325.0  # inner link, J1 to J2 axis, mm
    a2: float = 275.0  # outer link, J2 to J4 axis, mm
    z_top: float = 387.0  # tool flange z at q3 = 0 (RTB DH model d1), mm
    tool_x: float = 0.0  # tool offset in the flange frame, mm
    tool_y: float = 0.0
    q_min: tuple[float, float, float, float] = (-105.0, -150.0, 0.0, -360.0)
    q_max: tuple[float, float, float, float] = (105.0, 150.0, 210.0, 360.0)


def forward(
    g: ArmGeometry, q: tuple[float, float, float, float]
) -> tuple[float, float, float, float]:
    q1, q2, q3, q4 = (math.radians(q[0]), math.radians(q[1]), q[2], q[3])
    ex, ey = g.a1 * math.cos(q1), g.a1 * math.sin(q1)
    wx, wy = ex + g.a2 * math.cos(q1 + q2), ey + g.a2 * math.sin(q1 + q2)
    yaw = q[0] + q[1] + q4
    r = math.radians(yaw)
    x = wx + g.tool_x * math.cos(r) - g.tool_y * math.sin(r)
    y = wy + g.tool_x * math.sin(r) + g.tool_y * math.cos(r)
    return (x, y, g.z_top - q3, yaw)


def inverse(
    g: ArmGeometry, pose: tuple[float, float, float, float], lefty: bool, q4_near: float = 0.0
) -> tuple[float, float, float, float]:
    """Joints for a tool pose; q4 is taken in the turn nearest ``q4_near``."""
    x, y, z, yaw = pose
    r = math.radians(yaw)
    wx = x - (g.tool_x * math.cos(r) - g.tool_y * math.sin(r))
    wy = y - (g.tool_x * math.sin(r) + g.tool_y * math.cos(r))
    c2 = (wx * wx + wy * wy - g.a1 * g.a1 - g.a2 * g.a2) / (2.0 * g.a1 * g.a2)
    if not -1.0 <= c2 <= 1.0:
        raise Unreachable(f"({x:.3f}, {y:.3f}) is outside the reach of the arm")
    s2 = math.sqrt(max(0.0, 1.0 - c2 * c2))
    if not lefty:
        s2 = -s2
    q2 = math.atan2(s2, c2)
    q1 = math.atan2(wy, wx) - math.atan2(g.a2 * s2, g.a1 + g.a2 * c2)
    d1, d2 = math.degrees(q1), math.degrees(q2)
    d1 = (d1 + 180.0) % 360.0 - 180.0
    # Joint 4 turns more than once: of the equivalent angles within its range, take the
    # one nearest q4_near (the current angle), so that a small yaw change is a small move.
    base = yaw - d1 - d2
    turns = [base + 360.0 * k for k in range(-3, 4)]
    inside = [t for t in turns if g.q_min[3] - 1e-9 <= t <= g.q_max[3] + 1e-9]
    q4 = min(inside or turns, key=lambda t: abs(t - q4_near))
    q = (d1, d2, g.z_top - z, q4)
    for i, (lo, hi) in enumerate(zip(g.q_min, g.q_max, strict=True)):
        if not lo - 1e-9 <= q[i] <= hi + 1e-9:
            raise Unreachable(
                f"joint {i + 1} would be {q[i]:.3f}, outside {lo:g}..{hi:g}", joint_limit=True
            )
    return q


def is_lefty(q: tuple[float, float, float, float]) -> bool:
    return q[1] > 0.0
