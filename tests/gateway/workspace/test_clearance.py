"""Capsules from the kinematics, the sampled swept clearance, the clearance formula, and
the paper's eq. 9 test beside cellsync's (gateway/geometry/workspace/capsules.py, clearance.py,
paperzone.py). The independent checker is coal, on capsules built from the same axes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.config import BasePose, Body, Kinematics
from gateway.geometry.frames import points_to_cell, to_cell
from gateway.geometry.kinematics import ScaraModel, forward, link_points
from gateway.geometry.workspace.capsules import PARTS, Part, capsule_axes, motion_bound, radii
from gateway.geometry.workspace.clearance import (
    SAMPLE_BOUND_MM,
    Mover,
    clearance_summary,
    conflict_map,
    stop_margins,
    sweep,
)
from gateway.geometry.workspace.paperzone import eq9_clear
from gateway.geometry.workspace.segdist import segment_distance

MODEL = ScaraModel.from_config(Kinematics(tool_x=30.0, tool_y=-10.0))
BODY = Body()
R1 = Mover(MODEL, BODY, BasePose())
R2 = Mover(MODEL, BODY, BasePose(x=900.0, alpha=180.0))


def test_capsule_axes_follow_the_kinematics() -> None:
    rng = np.random.default_rng(1)
    q = rng.uniform([-100, -140, 0, -180], [100, 140, 200, 180], (50, 4))
    base = BasePose(x=900.0, y=40.0, z=12.0, alpha=170.0)
    axes = capsule_axes(MODEL, BODY, base, q)
    assert axes.shape == (50, PARTS, 2, 3)
    pts = points_to_cell(base, link_points(MODEL, q))  # base, elbow, wrist
    tool = to_cell(base, forward(MODEL, q))
    np.testing.assert_allclose(axes[:, Part.LINK1, 0, :2], pts[:, 0], atol=1e-9)
    np.testing.assert_allclose(axes[:, Part.LINK1, 1, :2], pts[:, 1], atol=1e-9)
    np.testing.assert_allclose(axes[:, Part.LINK2, 1, :2], pts[:, 2], atol=1e-9)
    np.testing.assert_allclose(axes[:, Part.QUILL, 0, :2], pts[:, 2], atol=1e-9)
    np.testing.assert_allclose(axes[:, Part.TOOL, 1, :2], tool[:, :2], atol=1e-9)
    np.testing.assert_allclose(axes[:, Part.QUILL, 0, 2], tool[:, 2], atol=1e-9)
    np.testing.assert_allclose(axes[:, Part.TOOL, 1, 2], tool[:, 2] - BODY.tool_length)
    np.testing.assert_allclose(axes[:, Part.LINK2, :, 2], base.z + BODY.link2_z)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-80, 80), min_size=4, max_size=4),
    st.lists(st.floats(-60, 60), min_size=4, max_size=4),
)
def test_motion_bound_covers_every_point_of_a_joint_linear_motion(
    q0: list[float], dq: list[float]
) -> None:
    start = np.array(q0) + np.array([0.0, 0.0, 100.0, 0.0])
    frac = np.linspace(0, 1, 400)[:, None]
    axes = capsule_axes(MODEL, BODY, BasePose(), start + frac * np.array(dq))
    # every axis point: the ends and the middles of all parts
    pts = np.concatenate([axes, axes.mean(axis=-2, keepdims=True)], axis=-2)
    moved = np.linalg.norm(pts - pts[:1], axis=-1).max()
    assert moved <= float(motion_bound(MODEL, BODY, np.array(dq))) + 1e-9


def _coal_gap(axes_a: np.ndarray, axes_b: np.ndarray) -> float:
    """Surface gap of two robots at one instant, by coal (independent of segdist)."""
    import coal

    from gateway.simcell.geobench import _capsule

    req, res = coal.DistanceRequest(), coal.DistanceResult()
    best = np.inf
    for i in range(PARTS):
        ca, ta = _capsule(coal, axes_a[i, 0], axes_a[i, 1])
        for j in range(PARTS):
            cb, tb = _capsule(coal, axes_b[j, 0], axes_b[j, 1])
            res.clear()
            axis = coal.distance(ca, ta, cb, tb, req, res) + 2.0  # its capsules' radius is 1
            best = min(best, axis - radii(BODY)[i] - radii(BODY)[j])
    return float(best)


def _dense_gap(qa: np.ndarray, qb: np.ndarray, n: int = 40) -> float:
    """The two segments' least gap over n x n instants, each robot anywhere on its own."""
    frac = np.linspace(0, 1, n)[:, None]
    aa = capsule_axes(MODEL, BODY, R1.base, qa[0] + frac * (qa[1] - qa[0]))
    bb = capsule_axes(MODEL, BODY, R2.base, qb[0] + frac * (qb[1] - qb[0]))
    ea = np.broadcast_to(aa[:, None, :, None], (n, n, PARTS, PARTS, 2, 3))
    eb = np.broadcast_to(bb[None, :, None, :], (n, n, PARTS, PARTS, 2, 3))
    d = segment_distance(ea[..., 0, :], ea[..., 1, :], eb[..., 0, :], eb[..., 1, :])
    return float((d - radii(BODY)[:, None] - radii(BODY)[None, :]).min())


def test_conflict_map_is_sound_and_not_much_more_cautious() -> None:
    rng = np.random.default_rng(7)
    clearance = 40.0
    checked_clear = checked_conflict = 0
    for _ in range(60):
        qa = rng.uniform([-90, 20, 0, -90], [60, 140, 150, 90], 4)
        qb = rng.uniform([-60, -140, 0, -90], [90, -20, 150, 90], 4)
        qa = np.stack([qa, qa + rng.uniform(-15, 15, 4)])
        qb = np.stack([qb, qb + rng.uniform(-15, 15, 4)])
        hit = bool(conflict_map(sweep(R1, qa), sweep(R2, qb), clearance)[0, 0])
        dense = _dense_gap(qa, qb)
        if dense < clearance:
            assert hit, (qa, qb, dense)  # sound: a real approach is never called clear
            checked_conflict += 1
        elif dense > clearance + 2 * SAMPLE_BOUND_MM + 0.5:
            assert not hit, (qa, qb, dense)  # and no more cautious than its slack
            checked_clear += 1
    assert checked_clear > 5 and checked_conflict > 5  # both sides were exercised


def test_the_sampled_gap_agrees_with_coal_at_the_samples() -> None:
    rng = np.random.default_rng(5)
    for _ in range(10):
        qa = rng.uniform([-90, 20, 0, -90], [60, 140, 150, 90])
        qb = rng.uniform([-60, -140, 0, -90], [90, -20, 150, 90])
        a = capsule_axes(MODEL, BODY, R1.base, qa)
        b = capsule_axes(MODEL, BODY, R2.base, qb)
        mine = _dense_gap(np.stack([qa, qa]), np.stack([qb, qb]), n=1)
        assert mine == pytest.approx(_coal_gap(a, b), abs=1e-6)


def test_eq9_passes_crossing_links_that_cellsync_refuses() -> None:
    """r1's outer link and r2's outer link cross at their middles; each robot's elbow and
    wrist is 137.5 mm from the other's links. The paper's test (eq. 9, 2l = 100 mm) lets
    r2 move; the capsule gap is negative (the links intersect)."""
    e1, w1 = np.array([229.81, 229.81]), np.array([424.26, 35.36])  # r1: q = (45, -90)
    mid = 0.5 * (e1 + w1)
    along = np.array([1.0, 1.0]) / np.sqrt(2.0) * 137.5
    e2, w2 = mid + along, mid - along  # r2's outer link, perpendicular through the middle
    r1_links = np.array([[[0.0, 0.0], e1], [e1, w1]])
    r2_links_base = e2 + np.array([305.0, -111.0])  # 324.6 mm from e2: a1 of an s600
    r2_links = np.array([[r2_links_base, e2], [e2, w2]])
    assert eq9_clear(np.array([e2, w2]), r1_links, two_l=100.0)
    assert eq9_clear(np.array([e1, w1]), r2_links, two_l=100.0)  # either way round
    z = np.full((2, 2, 1), 400.0)
    a = np.concatenate([r1_links, z], axis=-1)
    b = np.concatenate([r2_links, z], axis=-1)
    gap = segment_distance(a[1, 0], a[1, 1], b[1, 0], b[1, 1]) - 2 * BODY.link2_radius
    assert gap < 0  # cellsync: the links intersect, refused at any clearance
    # And the same test refuses when it should: r2's wrist on r1's outer link.
    assert not eq9_clear(np.array([e2, mid]), r1_links, two_l=100.0)


def test_the_stopping_margin_is_tracking_plus_reaction_plus_braking() -> None:
    """J1 alone turning 6 deg in 0.05 s (120 deg/s) with the tool 30 mm off the flange:
    the farthest point is a1 + a2 + 31.6 mm from J1."""
    mover = Mover(
        MODEL,
        Body(tracking_mm=1.5, reaction_s=0.02),
        BasePose(),
        joint_accel=(2000.0, 4000.0, 4000.0, 6000.0),
    )
    dq = np.array([[6.0, 0.0, 0.0, 0.0]])
    lever = 325.0 + 275.0 + float(np.hypot(30.0, -10.0))
    speed = np.radians(120.0) * lever  # mm/s
    braking = np.radians(120.0**2 / (2 * 2000.0)) * lever
    want = 1.5 + speed * 0.02 + braking
    assert stop_margins(mover, dq, np.array([0.05]), 0.02)[0] == pytest.approx(want)
    c = clearance_summary("r1", mover, dq, np.array([0.05]), 0.02)
    assert (c.speed_mmps, c.braking_mm, c.margin_mm) == pytest.approx((speed, braking, want))
    # standing still, only the tracking margin is left; a zero-time segment does not move
    assert stop_margins(mover, np.zeros((1, 4)), np.array([0.0]), 0.02)[0] == 1.5
