"""Run metrics on their own, from controller reports built by hand: each figure from its
definition (gateway/run/carry/metrics.py)."""

from __future__ import annotations

import math

import pytest

from gateway.config import BasePose
from gateway.run.carry.metrics import compute
from protocol import messages as m

BASES = {"r1": BasePose(), "r2": BasePose(x=800.0, alpha=180.0)}


def done(seg: int, started: float, ended: float, x: float, y: float = 0.0) -> m.Done:
    return m.Done(run=1, segment=seg, started=started, ended=ended, x=x, y=y, z=100.0, yaw=0.0)


def two_robots(skew_s: float = 0.0, r2_x: float = 550.0) -> dict[str, dict[int, m.Done]]:
    """Three 1 s segments with 0.01 s between them; r2 starts ``skew_s`` late."""
    r1 = {k: done(k, 1.01 * (k - 1), 1.01 * (k - 1) + 1.0, x=250.0) for k in (1, 2, 3)}
    r2 = {
        k: done(k, 1.01 * (k - 1) + skew_s, 1.01 * (k - 1) + 1.0 + skew_s, x=r2_x)
        for k in (1, 2, 3)
    }
    return {"r1": r1, "r2": r2}


def test_skew_is_the_spread_of_start_times_on_the_gateways_clock() -> None:
    dones = two_robots(skew_s=0.003)
    # r2's clock runs 0.5 s ahead of r1's: its offset maps it back
    shifted = {k: done(k, d.started + 0.5, d.ended + 0.5, d.x) for k, d in dones["r2"].items()}
    out = compute(
        {"r1": dones["r1"], "r2": shifted}, {"r1": 0.0, "r2": 0.5}, BASES, {("r1", "r2"): 0.0}, 3.0
    )
    assert out["segments"] == 3
    assert out["skew_ms_p50"] == pytest.approx(3.0, abs=1e-6)
    assert out["skew_ms_max"] == pytest.approx(3.0, abs=1e-6)


def test_gaps_are_per_robot_and_checkpoint_gaps_apart() -> None:
    out = compute(two_robots(), {}, BASES, {("r1", "r2"): 0.0}, 3.0)
    assert out["gap_ms_p50"] == pytest.approx(10.0) and out["gap_ms_p99"] == pytest.approx(10.0)
    assert out["checkpoint_gap_ms_p99"] is None
    held = compute(two_robots(), {}, BASES, {("r1", "r2"): 0.0}, 3.0, checkpoints={2})
    assert held["checkpoint_gap_ms_p99"] == pytest.approx(10.0)  # after 2: a checkpoint
    assert held["gap_ms_p50"] == pytest.approx(10.0)  # after 1: an ordinary gap


def test_total_time_is_first_start_to_last_end() -> None:
    out = compute(two_robots(skew_s=0.002), {}, BASES, {("r1", "r2"): 0.0}, 3.0)
    assert out["total_s"] == pytest.approx(2 * 1.01 + 1.0 + 0.002, abs=1e-4)
    assert out["min_total_s"] == 3.0


def test_grasp_error_is_in_the_cell_frame_against_the_object() -> None:
    # r1 at x=250 in the cell; r2's base at x=800 turned 180: its x=550 is the cell's 250,
    # so r2's tool stands exactly on r1's: distance 0 in the cell frame.
    on_top = compute(two_robots(r2_x=550.0), {}, BASES, {("r1", "r2"): 0.0}, 3.0)
    assert on_top["grasp_error_mm_max"] == pytest.approx(0.0, abs=1e-9)
    # r2 at x=300 in its frame is x=500 in the cell: 250 mm from r1; an object of 249.8
    apart = compute(two_robots(r2_x=300.0), {}, BASES, {("r1", "r2"): 249.8}, 3.0)
    assert apart["grasp_error_mm_max"] == pytest.approx(0.2, abs=1e-6)


def test_only_segments_every_robot_reported_count() -> None:
    dones = two_robots()
    del dones["r2"][3]
    out = compute(dones, {}, BASES, {("r1", "r2"): 0.0}, 3.0)
    assert out["segments"] == 2
    empty = compute({"r1": {}, "r2": {}}, {}, BASES, {("r1", "r2"): 0.0}, 3.0)
    assert empty["segments"] == 0 and empty["skew_ms_p99"] is None and empty["total_s"] is None
    assert not any(isinstance(v, float) and math.isnan(v) for v in empty.values())
