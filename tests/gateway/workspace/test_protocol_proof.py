"""Proof by exhaustive search (issue 13, item 4): the shared-workspace protocol, modelled
with its delays (tests/gateway/workspace/protocol_model.py), over conflict maps from the geometry
of the bench's variants A and B and two maps built to stress it: a crossing (both robots
want the same space at once) and a resume from where no forward schedule exists (only the
magnet's retreat gets both home). Every reachable state is checked: no collision, no
deadlock, no livelock, at most one overtaking per wait. Two deliberately broken variants
must each yield a counterexample trace: no tie-break (both robots' steps judged on one
snapshot) and a retreat through the other robot's space."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from gateway.config import load_cell
from gateway.simcell.workspace import bench as wsbench
from tests.gateway.workspace.conftest import PROOF_LINES
from tests.gateway.workspace.protocol_model import Model, Result

LOOKAHEAD_S = 0.1
# Paths cut in 38 degree segments keep the state space near 1e5: the protocol's logic is the
# same at any cut, the geometry's conflicts are coarser.
PROOF_SEGMENT_DEG = 38.0


def _geometric(variant: str) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    cell = wsbench.bench_cell(load_cell(None)[0])
    task = wsbench.variant_task(variant, 1)
    task = dataclasses.replace(
        task, settings=dataclasses.replace(task.settings, max_segment_deg=PROOF_SEGMENT_DEG)
    )
    pl = wsbench.plan_variant(cell, task, wsbench.Timing())
    return pl.conflict, (pl.paths[0].duration, pl.paths[1].duration)


def _crossing() -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    c = np.zeros((6, 6), dtype=bool)
    c[2:4, 2:4] = True
    return c, (np.full(6, 0.05), np.full(6, 0.05))


def _parked() -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    # r1 stands after 2 segments, r2 after 3: neither may step forward (2 x 2 and 1 x 3
    # conflict), r2's way back is blocked (its segment 1 meets r1 where it stands); only
    # r1 going back to the start of segment 1 lets both finish.
    c = np.zeros((5, 5), dtype=bool)
    c[1, 1] = c[2, 1] = c[2, 2] = c[1, 3] = True
    return c, (np.full(5, 0.05), np.full(5, 0.05))


def _run(
    name: str,
    conflict: np.ndarray,
    durations: tuple[np.ndarray, np.ndarray],
    start: tuple[int, int] = (0, 0),
    **broken: bool,
) -> Result:
    t0 = time.perf_counter()
    model = Model(conflict, durations, LOOKAHEAD_S, start, **broken)
    res = model.explore(stop_at_first=bool(broken))
    what = "ok" if res.ok else "COUNTEREXAMPLE"
    PROOF_LINES.append(
        f"{name}: {res.states} states, {res.transitions} transitions, "
        f"{time.perf_counter() - t0:.1f} s: {what}"
    )
    return res


def _assert_proved(res: Result) -> None:
    assert res.collision is None, res.collision
    assert res.deadlock is None, res.deadlock
    assert res.livelock is None, res.livelock
    assert res.unbounded_wait is None, res.unbounded_wait


@pytest.mark.parametrize("variant", ["A", "B"])
def test_no_collision_deadlock_or_starvation_on_the_bench_geometry(variant: str) -> None:
    conflict, durations = _geometric(variant)
    assert conflict.any()  # the robots do share space
    res = _run(
        f"variant {variant} ({conflict.shape[0]} x {conflict.shape[1]} segments)",
        conflict,
        durations,
    )
    _assert_proved(res)
    assert res.states > 1000


def test_a_crossing_is_arbitrated() -> None:
    res = _run("crossing (6 x 6)", *_crossing())
    _assert_proved(res)
    assert res.states > 1000


def test_the_magnet_gets_both_home_from_where_forward_cannot() -> None:
    res = _run("parked, resumed at (2, 3)", *_parked(), start=(2, 3))
    _assert_proved(res)
    model = Model(*_parked(), LOOKAHEAD_S, (2, 3))
    model.initial()
    assert model.sup.retreats == [1, 0]  # r1 went back, as the only way out


def test_broken_no_tie_break_yields_a_collision_trace() -> None:
    res = _run("broken: no tie-break, crossing", *_crossing(), tie_break=False)
    assert res.collision is not None
    # both robots are granted the contested space from one snapshot
    assert any("r1 gets LIMIT" in s for s in res.collision)
    assert any("r2 gets LIMIT" in s for s in res.collision)
    PROOF_LINES.append("  trace: " + "; ".join(res.collision))


def test_broken_retreat_into_the_other_robots_reach_yields_a_collision_trace() -> None:
    res = _run(
        "broken: retreat through the other, parked", *_parked(), start=(2, 3), safe_retreat=False
    )
    assert res.collision is not None
    assert any("RETREAT" in s for s in res.collision)
    PROOF_LINES.append("  trace: " + "; ".join(res.collision))


def test_without_the_viability_check_the_concave_corner_deadlocks() -> None:
    """Break only the corner check: grants against the other's reservation alone walk
    both robots into the corner of an L (each one's next step conflicts with where the
    other stands), and they wait there for ever."""
    c = np.zeros((5, 5), dtype=bool)
    c[2, 1] = c[1, 2] = c[2, 2] = True
    durations = (np.full(5, 0.05), np.full(5, 0.05))
    short = 0.04  # under one segment of lookahead: each robot reserves two segments
    res = Model(c, durations, short).explore()
    _assert_proved(res)
    PROOF_LINES.append(f"L corner (5 x 5): {res.states} states, {res.transitions} transitions: ok")
    model = Model(c, durations, short)
    model.sup.viable[:] = True  # every cell "viable": the corner check can never refuse
    res = model.explore(stop_at_first=True)
    assert res.deadlock is not None
    assert res.deadlock[-1].startswith("gateway reads")  # the last report, then nothing
    PROOF_LINES.append("broken: no viability check, L corner: COUNTEREXAMPLE (deadlock)")
    PROOF_LINES.append("  trace: " + "; ".join(res.deadlock))
