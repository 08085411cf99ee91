"""The segment-to-segment distance (gateway/geometry/workspace/segdist.py) against exact rational
arithmetic and against coal, an independent collision library, on random and adversarial
pairs; and the cases named one by one."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gateway.geometry.workspace.segdist import segment_distance, segment_distance_soa
from gateway.simcell.geobench import (
    AGREE_MM,
    adversarial_pairs,
    coal_distances,
    exact_distance,
    soa,
)


def _dist(pairs: np.ndarray) -> np.ndarray:
    return segment_distance_soa(*soa(pairs))


def test_agrees_with_exact_arithmetic_on_every_kind_of_pair() -> None:
    pairs = adversarial_pairs(1500, seed=11)
    got = _dist(pairs)
    exact = np.array([exact_distance(*p) for p in pairs])
    assert np.abs(got - exact).max() <= AGREE_MM


def test_agrees_with_coal_where_coal_is_right() -> None:
    pairs = adversarial_pairs(3000, seed=12)
    got = _dist(pairs)
    ref, _ = coal_distances(pairs)
    split = np.flatnonzero(np.abs(got - ref) > AGREE_MM)
    # Every disagreement is coal's: exact arithmetic sides with cellsync on each one.
    for i in split:
        assert abs(got[i] - exact_distance(*pairs[i])) <= AGREE_MM, pairs[i]
    assert split.size < len(pairs) // 100  # coal errs only on nearly parallel pairs


def test_nearly_parallel_pairs_keep_full_precision() -> None:
    # The textbook formula loses 1e-4 mm here: 1e-7 rad over a metre.
    p0, p1 = np.array([0.0, 0.0, 0.0]), np.array([1000.0, 0.0, 0.0])
    q0 = np.array([-300.0, 50.0, 0.0])
    q1 = q0 + (p1 - p0) * 1.3 + np.array([0.0, 1e-4, 0.0])
    want = exact_distance(p0, p1, q0, q1)
    assert segment_distance(p0, p1, q0, q1) == pytest.approx(want, abs=1e-12)


@pytest.mark.parametrize(
    ("p0", "p1", "q0", "q1", "want"),
    [
        # parallel, overlapping: the lines' distance
        ((0, 0, 0), (10, 0, 0), (5, 3, 0), (20, 3, 0), 3.0),
        # parallel, disjoint: end to end
        ((0, 0, 0), (10, 0, 0), (13, 4, 0), (20, 4, 0), 5.0),
        # anti-parallel, overlapping
        ((0, 0, 0), (10, 0, 0), (8, 0, 2), (-4, 0, 2), 2.0),
        # collinear, disjoint
        ((0, 0, 0), (10, 0, 0), (12, 0, 0), (30, 0, 0), 2.0),
        # collinear, overlapping
        ((0, 0, 0), (10, 0, 0), (5, 0, 0), (30, 0, 0), 0.0),
        # crossing
        ((-5, 0, 0), (5, 0, 0), (0, -5, 0), (0, 5, 0), 0.0),
        # T: one end on the other segment
        ((-5, 0, 0), (5, 0, 0), (2, 0, 0), (2, 7, 0), 0.0),
        # skew, perpendicular, one above the other
        ((-5, 0, 0), (5, 0, 0), (0, -5, 4), (0, 5, 4), 4.0),
        # a point and a segment, the point projecting inside
        ((3, 4, 0), (3, 4, 0), (0, 0, 0), (10, 0, 0), 4.0),
        # a point and a segment, the point beyond its end
        ((13, 4, 0), (13, 4, 0), (0, 0, 0), (10, 0, 0), 5.0),
        # two points
        ((1, 2, 3), (1, 2, 3), (4, 6, 3), (4, 6, 3), 5.0),
        # the same segment
        ((1, 2, 3), (4, 5, 6), (1, 2, 3), (4, 5, 6), 0.0),
    ],
)
def test_named_cases(p0: tuple, p1: tuple, q0: tuple, q1: tuple, want: float) -> None:
    assert segment_distance(p0, p1, q0, q1) == pytest.approx(want, abs=1e-12)
    # The distance is the same whichever segment comes first, and whichever way each runs.
    assert segment_distance(q1, q0, p1, p0) == pytest.approx(want, abs=1e-12)


coords = arrays(np.float64, (4, 3), elements=st.floats(-1000, 1000, allow_nan=False))


@settings(max_examples=200, deadline=None)
@given(coords, st.lists(st.floats(0, 1), min_size=2, max_size=2))
def test_never_above_any_pair_of_points(seg: np.ndarray, st_: list[float]) -> None:
    d = float(segment_distance(seg[0], seg[1], seg[2], seg[3]))
    s, t = st_
    p = seg[0] + s * (seg[1] - seg[0])
    q = seg[2] + t * (seg[3] - seg[2])
    assert d <= math.dist(p, q) + 1e-9
    assert d == pytest.approx(exact_distance(*seg), abs=1e-9)


def test_broadcasts_and_refuses_bad_shapes() -> None:
    pairs = adversarial_pairs(24, seed=3).reshape(4, 6, 4, 3)
    got = segment_distance(pairs[..., 0, :], pairs[..., 1, :], pairs[..., 2, :], pairs[..., 3, :])
    assert got.shape == (4, 6)
    assert got.ravel() == pytest.approx(_dist(pairs.reshape(-1, 4, 3)), abs=1e-12)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        segment_distance(np.zeros((5, 2)), np.zeros((5, 2)), np.zeros((5, 2)), np.zeros((5, 2)))
