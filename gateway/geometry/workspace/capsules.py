"""Each robot as capsules, from its kinematics and body. Pure numpy, vectorized.

A capsule is a segment (its axis) and a radius: every point within the radius of the axis
is the robot's. A Cobra s600 is four of them, in the cell frame (mm):

- LINK1: the inner link, base to elbow, a horizontal axis at `link1_z`;
- LINK2: the outer link, elbow to the quill, at `link2_z`;
- QUILL: the vertical quill at the wrist, from the flange up to `quill_top` above it;
- TOOL: flange to the tool point, `tool_length` below it (tool_x, tool_y offset included):
  the gripper and what it holds.

Sizes come from the cell file's `[robot.body]` (gateway/config/model.py: estimates until
measured). Motion between two joint vectors is taken as joint-linear: V+ MOVE between
precision points, and any straight vertical move (only J3 changes). `motion_bound` is the
most any point of the robot can move over such a motion, the basis of the sampled clearance
(gateway/geometry/workspace/clearance.py).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gateway.config import BasePose, Body
from gateway.geometry.kinematics import ScaraModel

Array = NDArray[np.float64]


class Part(IntEnum):
    LINK1 = 0
    LINK2 = 1
    QUILL = 2
    TOOL = 3


PARTS = len(Part)


def radii(body: Body) -> Array:
    """Radius of each part, indexed by Part (mm)."""
    return np.array([body.link1_radius, body.link2_radius, body.quill_radius, body.tool_radius])


def capsule_axes(model: ScaraModel, body: Body, base: BasePose, q: ArrayLike) -> Array:
    """Axis ends of every part for joints q (..., 4): shape (..., PARTS, 2, 3), cell frame."""
    q = np.asarray(q, dtype=float)
    q1 = np.radians(q[..., 0])
    q12 = q1 + np.radians(q[..., 1])
    yaw = q12 + np.radians(q[..., 3])
    ex, ey = model.a1 * np.cos(q1), model.a1 * np.sin(q1)
    wx, wy = ex + model.a2 * np.cos(q12), ey + model.a2 * np.sin(q12)
    c, s = np.cos(yaw), np.sin(yaw)
    tx = wx + model.tool_x * c - model.tool_y * s
    ty = wy + model.tool_x * s + model.tool_y * c
    zf = model.z_top - q[..., 2]
    zero = np.zeros_like(ex)
    ones = np.ones_like(ex)
    x = np.stack([zero, ex, ex, wx, wx, wx, wx, tx], -1)
    y = np.stack([zero, ey, ey, wy, wy, wy, wy, ty], -1)
    z = np.stack(
        [
            body.link1_z * ones,
            body.link1_z * ones,
            body.link2_z * ones,
            body.link2_z * ones,
            zf,
            zf + body.quill_top,
            zf,
            zf - body.tool_length,
        ],
        -1,
    )
    ca, sa = np.cos(np.radians(base.alpha)), np.sin(np.radians(base.alpha))
    pts = np.stack([base.x + ca * x - sa * y, base.y + sa * x + ca * y, base.z + z], -1)
    return pts.reshape(*q.shape[:-1], PARTS, 2, 3)


def lever_arms(model: ScaraModel, body: Body) -> Array:
    """How far any axis point of each part is from each joint's axis (mm): (PARTS, 4).

    Column j is joint j's lever: a revolute joint turning by dq radians moves no point of
    the part further than dq times it; column 2 (the quill, J3) is 1 for the parts it
    carries: it moves them by dq mm. J1 carries everything, J2 the outer link and what it
    holds, J4 only the tool (the quill's axis is J4's own axis).
    """
    tool = float(np.hypot(model.tool_x, model.tool_y))
    reach = model.a1 + model.a2
    return np.array(
        [
            [model.a1, 0.0, 0.0, 0.0],  # LINK1
            [reach, model.a2, 0.0, 0.0],  # LINK2
            [reach, model.a2, 1.0, 0.0],  # QUILL
            [reach + tool, model.a2 + tool, 1.0, tool],  # TOOL
        ]
    )


def part_motion_bounds(model: ScaraModel, body: Body, dq: ArrayLike) -> Array:
    """The farthest any axis point of each part moves over a joint-linear motion by dq
    (..., 4): shape (..., PARTS), mm.

    A point's velocity is the sum of each joint's contribution: |w_j| times its distance
    from joint j's axis for J1, J2 and J4, and the quill's speed for J3. Integrated over
    the motion this is at most sum_j |dq_j| R_j, whatever the timing law, as long as each
    joint moves monotonically (true of a joint-linear motion).
    """
    step: Array = np.abs(np.asarray(dq, dtype=float))
    scale = np.array([np.pi / 180.0, np.pi / 180.0, 1.0, np.pi / 180.0])
    return np.asarray((step * scale) @ lever_arms(model, body).T)


def motion_bound(model: ScaraModel, body: Body, dq: ArrayLike) -> Array:
    """The farthest any axis point of the robot moves over a motion by dq (..., 4), mm."""
    return np.asarray(part_motion_bounds(model, body, dq).max(axis=-1))
