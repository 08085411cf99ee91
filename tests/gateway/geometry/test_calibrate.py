"""Calibration of robot 2's base from points touched by both robots."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gateway.geometry.calibrate import CalibrationRefused, fit


def touched(
    alpha: float, t: tuple[float, float, float], n: int = 5, noise: float = 0.0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    p2 = np.column_stack(
        [rng.uniform(-300, 300, n), rng.uniform(-300, 300, n), rng.uniform(200, 350, n)]
    )
    a = math.radians(alpha)
    r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    p1 = np.column_stack([p2[:, :2] @ r.T + t[:2], p2[:, 2] + t[2]]) + rng.normal(0, noise, (n, 3))
    return p1, p2


@given(
    alpha=st.floats(-179.0, 179.0),
    x=st.floats(-1500, 1500),
    y=st.floats(-1500, 1500),
    z=st.floats(-50, 50),
)
def test_the_base_pose_is_recovered_exactly_from_exact_points(
    alpha: float, x: float, y: float, z: float
) -> None:
    p1, p2 = touched(alpha, (x, y, z))
    cal = fit(p1, p2)
    assert (cal.x, cal.y, cal.z) == pytest.approx((x, y, z), abs=1e-6)
    assert cal.alpha == pytest.approx(alpha, abs=1e-7)
    assert max(cal.residuals) < 1e-6


def test_noisy_points_give_residuals_per_point() -> None:
    p1, p2 = touched(180.0, (900.0, 0.0, 0.0), n=6, noise=0.05, seed=3)
    cal = fit(p1, p2)
    assert len(cal.residuals) == 6
    assert 0 < max(cal.residuals) < 0.5
    assert cal.alpha == pytest.approx(180.0, abs=0.05) or cal.alpha == pytest.approx(
        -180.0, abs=0.05
    )


def test_a_bad_point_is_refused_and_named() -> None:
    p1, p2 = touched(30.0, (800.0, 100.0, 0.0))
    p1[2, 0] += 3.0  # one point touched 3 mm off
    with pytest.raises(CalibrationRefused, match=r"point 2 is .* mm off the fit") as info:
        fit(p1, p2)
    assert info.value.result is not None


def test_too_few_collinear_or_close_points_are_refused() -> None:
    p1, p2 = touched(0.0, (500.0, 0.0, 0.0), n=2)
    with pytest.raises(CalibrationRefused, match="at least 3 points"):
        fit(p1, p2)
    line = np.array([[0.0, 0.0, 0.0], [100.0, 0.5, 0.0], [200.0, 0.0, 0.0], [300.0, -0.5, 0.0]])
    with pytest.raises(CalibrationRefused, match="collinear"):
        fit(line + np.array([500.0, 0.0, 0.0]), line)
    tight = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    with pytest.raises(CalibrationRefused, match=r"within 14\.1 mm"):
        fit(tight, tight)
