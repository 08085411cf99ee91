"""Frames of the cell: each robot's base pose in the cell frame, and poses between them.

The cell frame is robot 1's base frame (the paper's "server robot"). A robot's base is
(x, y, z, alpha): its origin in the cell frame and its rotation alpha about Z. A tool
pose (x, y, z, yaw) in the cell frame is, in that robot's own frame,

    p_robot = R(-alpha) (p_cell - base),   yaw_robot = yaw_cell - alpha

so a cell displacement d appears to the robot as R(-alpha) d. The paper's equation 1 is
this for d = (dx, 0); its equation 2 as printed has the sign of dx' wrong (it is
+dy sin(alpha)): see tests/gateway/geometry/test_paper_equations.py. Pure numpy, degrees.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gateway.config import BasePose

Array = NDArray[np.float64]


def rot(deg: Array | float) -> Array:
    """2x2 rotation matrices (..., 2, 2) for angles in degrees."""
    r = np.radians(np.asarray(deg, dtype=float))
    c, s = np.cos(r), np.sin(r)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def to_robot(base: BasePose, p: Array) -> Array:
    """Cell-frame tool poses (..., 4) into the robot's own frame."""
    p = np.asarray(p, dtype=float)
    r = np.radians(base.alpha)
    c, s = np.cos(r), np.sin(r)
    dx, dy = p[..., 0] - base.x, p[..., 1] - base.y
    return np.stack(
        [c * dx + s * dy, -s * dx + c * dy, p[..., 2] - base.z, p[..., 3] - base.alpha], -1
    )


def to_cell(base: BasePose, p: Array) -> Array:
    """Robot-frame tool poses (..., 4) into the cell frame."""
    p = np.asarray(p, dtype=float)
    r = np.radians(base.alpha)
    c, s = np.cos(r), np.sin(r)
    x, y = p[..., 0], p[..., 1]
    return np.stack(
        [
            c * x - s * y + base.x,
            s * x + c * y + base.y,
            p[..., 2] + base.z,
            p[..., 3] + base.alpha,
        ],
        -1,
    )


def points_to_cell(base: BasePose, xy: Array) -> Array:
    """Points (..., 2) of a robot's frame into the cell frame (for link positions)."""
    xy = np.asarray(xy, dtype=float)
    out: Array = xy @ rot(base.alpha).T + np.array([base.x, base.y])
    return out


def tool_to_base(yaw: ArrayLike, d: ArrayLike) -> Array:
    """Displacements or velocities (..., 4) in the tool frame into the robot's base frame.

    The tool frame's x and y turn with the tool's yaw (x at ``yaw`` from the base x axis,
    as the tool offset in gateway.geometry.kinematics); its z is the base z, upwards, so that +dz
    lifts in every jog frame (V+'s own tool z points down the quill: this frame does not
    follow it, on purpose). (dx, dy, dz, dyaw) -> (R(yaw) (dx, dy), dz, dyaw).
    """
    v = np.asarray(d, dtype=float)
    r = rot(np.asarray(yaw, dtype=float))
    x = r[..., 0, 0] * v[..., 0] + r[..., 0, 1] * v[..., 1]
    y = r[..., 1, 0] * v[..., 0] + r[..., 1, 1] * v[..., 1]
    return np.concatenate([np.stack([x, y], axis=-1), v[..., 2:]], axis=-1)


def pose_error(a: ArrayLike, b: ArrayLike) -> tuple[float, float]:
    """How far pose a (x, y, z, yaw) is from pose b: (mm, degrees of yaw the short way)."""
    pa, pb = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    turn = abs((float(pa[3]) - float(pb[3]) + 180.0) % 360.0 - 180.0)
    return float(np.linalg.norm(pa[:3] - pb[:3])), turn
