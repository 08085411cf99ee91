"""Locations as V+ composes them: x, y, z and Z-Y-Z Euler angles (yaw, pitch, roll) [UG p.168]."""

from __future__ import annotations

import math

from sim_controller.vplus.values import Trans

Matrix = tuple[tuple[float, float, float], ...]


def rotation(t: Trans) -> Matrix:
    a, b, c = (math.radians(v) for v in (t.yaw, t.pitch, t.roll))
    ca, sa, cb, sb, cc, sc = (
        math.cos(a),
        math.sin(a),
        math.cos(b),
        math.sin(b),
        math.cos(c),
        math.sin(c),
    )
    return (
        (ca * cb * cc - sa * sc, -ca * cb * sc - sa * cc, ca * sb),
        (sa * cb * cc + ca * sc, -sa * cb * sc + ca * cc, sa * sb),
        (-sb * cc, sb * sc, cb),
    )


def euler(r: Matrix) -> tuple[float, float, float]:
    """Z-Y-Z angles of a rotation; at pitch 0 or 180 (a SCARA's tool) yaw is 0 and the
    whole turn is in roll, as V+ reports a 4-axis arm [UG v17 p.172]."""
    sb = math.hypot(r[0][2], r[1][2])
    pitch = math.atan2(sb, r[2][2])
    if sb > 1e-9:
        yaw = math.atan2(r[1][2], r[0][2])
        roll = math.atan2(r[2][1], -r[2][0])
    elif r[2][2] > 0:
        yaw, roll = 0.0, math.atan2(r[1][0], r[0][0])
    else:
        yaw, roll = 0.0, -math.atan2(-r[1][0], -r[0][0])
    return (math.degrees(yaw), math.degrees(pitch), math.degrees(roll))


def compose(a: Trans, b: Trans) -> Trans:
    """a:b, the location b relative to the frame a."""
    ra, rb = rotation(a), rotation(b)
    o = (a.x, a.y, a.z)
    p = [o[i] + ra[i][0] * b.x + ra[i][1] * b.y + ra[i][2] * b.z for i in range(3)]

    def cell(i: int, j: int) -> float:
        return ra[i][0] * rb[0][j] + ra[i][1] * rb[1][j] + ra[i][2] * rb[2][j]

    r: Matrix = tuple((cell(i, 0), cell(i, 1), cell(i, 2)) for i in range(3))
    y, pt, rl = euler(r)
    return Trans(p[0], p[1], p[2], y, pt, rl)
