"""Metrics of a synchronized run, from the controllers' own timestamps. Pure numpy.

- start skew per segment: the spread of the robots' start times, each controller's clock
  mapped onto the gateway's by its estimated offset (clocks.py);
- idle gap per robot: a segment's start minus the previous segment's end on that robot's
  own clock (no offset needed);
- total time (first start to last end) against the plan's minimum (the sum of durations);
- the grasp-distance error from the reported positions: every pair of robots' reported
  tool positions, in the cell frame, against the object's distance for that pair (at
  segment ends, where the robots stand still);
- the strain: the same error during motion (``strain``).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

import numpy as np

from gateway.config import BasePose
from gateway.geometry.frames import to_cell
from gateway.run.vocabulary import Metrics
from protocol import messages as m


def strain(per_segment: Mapping[int, float]) -> Metrics:
    """The object's strain over a run: per segment the worst grasp-distance error during
    its motion (gateway/geometry/carry/strain.py), from each robot's reported start."""
    values = list(per_segment.values())
    return {
        "strain_mm_p50": _pct(values, 50, 4),
        "strain_mm_p99": _pct(values, 99, 4),
        "strain_mm_max": round(max(values), 4) if values else None,
    }


def _pct(values: Sequence[float], q: float, digits: int = 3) -> float | None:
    return round(float(np.percentile(values, q)), digits) if len(values) else None


def compute(
    dones: Mapping[str, Mapping[int, m.Done]],
    offsets: Mapping[str, float],
    bases: Mapping[str, BasePose],
    pair_lengths: Mapping[tuple[str, str], float],
    min_total_s: float,
    pose_segments: set[int] | None = None,
    checkpoints: set[int] | None = None,
) -> Metrics:
    """``checkpoints``: segments after which the robots hold for a handshake (TIMED block
    ends); the gaps after them are reported apart, as checkpoint gaps."""
    robots = list(dones)
    common = sorted(set.intersection(*(set(d) for d in dones.values()))) if robots else []
    skews = []
    for s in common:
        starts = [dones[r][s].started - offsets.get(r, 0.0) for r in robots]
        skews.append((max(starts) - min(starts)) * 1000.0)
    gaps: list[float] = []
    held: list[float] = []
    for r in robots:
        segs = sorted(dones[r])
        for prev, nxt in itertools.pairwise(segs):
            if nxt == prev + 1:
                gap = (dones[r][nxt].started - dones[r][prev].ended) * 1000.0
                (held if checkpoints and prev in checkpoints else gaps).append(gap)
    errors = []
    for s in common:
        if pose_segments is not None and s not in pose_segments:
            continue
        at = {
            r: to_cell(bases[r], np.array([dones[r][s].x, dones[r][s].y, dones[r][s].z, 0.0]))
            for r in robots
        }
        for (ra, rb), length in pair_lengths.items():
            apart = at[ra][:2] - at[rb][:2]
            errors.append(abs(float(np.hypot(apart[0], apart[1])) - length))
    total = None
    if common:
        first = min(dones[r][common[0]].started - offsets.get(r, 0.0) for r in robots)
        last = max(dones[r][common[-1]].ended - offsets.get(r, 0.0) for r in robots)
        total = round(last - first, 4)
    return {
        "segments": len(common),
        "skew_ms_p50": _pct(skews, 50),
        "skew_ms_p99": _pct(skews, 99),
        "skew_ms_max": round(max(skews), 3) if skews else None,
        "gap_ms_p50": _pct(gaps, 50),
        "gap_ms_p99": _pct(gaps, 99),
        "checkpoint_gap_ms_p99": _pct(held, 99),
        "total_s": total,
        "min_total_s": round(min_total_s, 4),
        "grasp_error_mm_max": round(max(errors), 4) if errors else None,
    }
