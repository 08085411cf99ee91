"""The simulated arm: its own kinematics and motions under real limits (manual clock)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim_controller.arm import ArmSpec, SimArm
from sim_controller.kinematics import ArmGeometry, Unreachable, forward, inverse, is_lefty

G = ArmGeometry(tool_x=20.0, tool_y=-5.0)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


joints = st.tuples(
    st.floats(-105, 105),
    st.floats(-150, 150).filter(lambda v: abs(v) > 1.0),
    st.floats(0, 210),
    st.floats(-360, 360),
)


@given(q=joints)
def test_inverse_of_forward_is_the_identity(q: tuple[float, float, float, float]) -> None:
    back = inverse(G, forward(G, q), lefty=is_lefty(q), q4_near=q[3])
    assert back == pytest.approx(q, abs=1e-7)


@given(q=joints)
def test_forward_of_inverse_is_the_identity(q: tuple[float, float, float, float]) -> None:
    pose = forward(G, q)
    assert forward(G, inverse(G, pose, lefty=is_lefty(q), q4_near=q[3])) == pytest.approx(
        pose, abs=1e-7
    )


def test_out_of_reach_is_an_error_never_a_clamp() -> None:
    with pytest.raises(Unreachable, match="outside the reach"):
        inverse(ArmGeometry(), (700.0, 0.0, 300.0, 0.0), lefty=True)
    with pytest.raises(Unreachable, match="joint 3") as info:
        inverse(ArmGeometry(), (400.0, 0.0, 500.0, 0.0), lefty=True)
    assert info.value.joint_limit


def test_a_linear_move_takes_real_time_and_respects_every_joint_speed() -> None:
    clock = Clock()
    spec = ArmSpec()
    arm = SimArm(spec, clock)
    p0 = arm.pose()
    target = (p0[0] - 200.0, p0[1] - 150.0, p0[2] - 30.0, p0[3] + 40.0)
    motion = arm.move_linear(target, speed=500.0)
    dist = math.dist(p0[:3], target[:3])
    assert motion.profile.total >= dist / 500.0
    dt = motion.profile.total / 2000
    prev = arm.joints()
    for i in range(1, 2001):
        clock.t = motion.t0 + i * dt
        q = arm.joints()
        for j in range(4):
            assert abs(q[j] - prev[j]) / dt <= spec.joint_speed[j] * 1.02
        prev = q
    clock.t = motion.t_end + 1e-6
    assert not arm.moving()
    assert arm.pose() == pytest.approx(target, abs=1e-6)


def test_a_fast_move_near_the_elbow_singularity_is_stretched_by_joint_limits() -> None:
    clock = Clock()
    arm = SimArm(ArmSpec(), clock)
    arm.move_joints((0.0, 10.0, 50.0, 0.0))
    clock.t += 10
    p0 = arm.pose()
    motion = arm.move_linear((p0[0] - 100.0, p0[1] + 40.0, p0[2], p0[3]), speed=5000.0)
    assert motion.profile.total > 100.0 / 5000.0 * 2  # the joints, not the speed, set it


def test_a_line_that_leaves_the_workspace_is_refused_before_moving() -> None:
    clock = Clock()
    arm = SimArm(ArmSpec(), clock)
    start = arm.joints()
    p0 = arm.pose()
    with pytest.raises(Unreachable):
        arm.move_linear((p0[0] + 400.0, p0[1], p0[2], p0[3]), speed=100.0)
    assert arm.joints() == start and not arm.moving()


def test_duration_sets_a_minimum_time_and_stop_freezes_the_arm() -> None:
    clock = Clock()
    arm = SimArm(ArmSpec(), clock)
    p0 = arm.pose()
    motion = arm.move_linear((p0[0] + 10.0, p0[1], p0[2], p0[3]), speed=100.0, min_duration=2.0)
    assert motion.profile.total == pytest.approx(2.0)
    clock.t = motion.t0 + 1.0
    mid = arm.pose()
    assert p0[0] < mid[0] < p0[0] + 10.0
    arm.stop()
    clock.t += 5.0
    assert arm.pose() == pytest.approx(mid) and not arm.moving()
