"""The gateway's vectorized kinematics: properties, and agreement with the simulator's
independent scalar implementation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gateway.config import Kinematics
from gateway.geometry.kinematics import (
    ScaraModel,
    Unreachable,
    forward,
    inverse,
    limit_margin,
    link_points,
)
from sim_controller import kinematics as simk

MODEL = ScaraModel.from_config(Kinematics(tool_x=30.0, tool_y=-12.0))


def joints(lefty: bool, n: int = 16) -> st.SearchStrategy[np.ndarray]:
    """Rows of joints inside the limits, q2 away from the singularity, in one config."""
    q2 = (0.5, 150.0) if lefty else (-150.0, -0.5)
    lo = np.array([-105.0, q2[0], 0.0, -360.0])
    hi = np.array([105.0, q2[1], 210.0, 360.0])
    unit = arrays(np.float64, (n, 4), elements=st.floats(0.0, 1.0))
    return unit.map(lambda u: lo + u * (hi - lo))


@pytest.mark.parametrize("lefty", [True, False], ids=["lefty", "righty"])
@given(data=st.data())
@settings(max_examples=200)
def test_inverse_of_forward_is_the_identity(lefty: bool, data: st.DataObject) -> None:
    q = data.draw(joints(lefty))
    back = inverse(MODEL, forward(MODEL, q), lefty, q4_near=q[:, 3])
    np.testing.assert_allclose(back, q, rtol=0, atol=1e-9)


@pytest.mark.parametrize("lefty", [True, False], ids=["lefty", "righty"])
@given(data=st.data())
@settings(max_examples=200)
def test_forward_of_inverse_is_the_identity(lefty: bool, data: st.DataObject) -> None:
    p = forward(MODEL, data.draw(joints(lefty)))
    back = forward(MODEL, inverse(MODEL, p, lefty))
    np.testing.assert_allclose(back[:, :3], p[:, :3], rtol=0, atol=1e-9)
    turn = (back[:, 3] - p[:, 3] + 180.0) % 360.0 - 180.0  # yaw is equal modulo a turn
    np.testing.assert_allclose(turn, 0.0, atol=1e-9)


@given(q=joints(True, 8))
def test_it_agrees_with_the_simulators_own_kinematics(q: np.ndarray) -> None:
    geometry = simk.ArmGeometry(tool_x=30.0, tool_y=-12.0)
    for row in q:
        want = simk.forward(geometry, tuple(row))
        np.testing.assert_allclose(forward(MODEL, row), want, atol=1e-9)


def test_link_points_are_base_elbow_and_wrist() -> None:
    q = np.array([[0.0, 90.0, 0.0, 0.0], [90.0, -90.0, 0.0, 0.0]])
    pts = link_points(MODEL, q)
    np.testing.assert_allclose(pts[0], [[0, 0], [325, 0], [325, 275]], atol=1e-9)
    np.testing.assert_allclose(pts[1], [[0, 0], [0, 325], [275, 325]], atol=1e-9)


def test_an_unreachable_pose_is_an_error_that_names_it_never_a_clamp() -> None:
    p = forward(MODEL, np.array([[0.0, 60.0, 10.0, 0.0]] * 3))
    p[1, 0] += 400.0
    with pytest.raises(Unreachable, match=r"pose 1 \(.*\): outside the reach"):
        inverse(MODEL, p, lefty=True)
    p = forward(MODEL, np.array([[0.0, 60.0, 10.0, 0.0]]))
    p[0, 2] = MODEL.z_top + 5.0  # above the top of the quill stroke
    with pytest.raises(Unreachable, match=r"joint 3 would be -5\.000"):
        inverse(MODEL, p, lefty=True)


def test_the_closest_approach_to_a_limit_is_found() -> None:
    q = np.array([[0.0, 90.0, 50.0, 0.0], [100.0, 20.0, 100.0, 10.0]])
    assert limit_margin(MODEL, q) == (5.0, 1, 0)
