"""The object's strain: how far the grasps' distance strays from the object's during
motion. Pure numpy.

A rigid object held at two grasps is strained by the difference between the grasps'
distance and its own. At segment ends both robots stand still where the plan put them;
during a segment each grasp follows its own straight line with the shared profile
(gateway/geometry/profile.py) from its own start instant, so a start skew dt moves one
grasp ahead of the other by about v * dt along its path (1.6 mm at 100 mm/s and 16 ms).

``tracks`` gives where each grasp is at any instant from its segments' start times and
durations; ``segment_strain`` samples each segment's window (from the first robot's start
to the last one's end) and takes the worst pair of grasps there. The same function
measures a run (start times from the controllers' DONE reports, on the gateway's clock)
and predicts a plan (start times offset by the cell's expected skew).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gateway.geometry.profile import progress

Array = NDArray[np.float64]

# Samples in each segment's window: a segment's strain is smooth in time (it follows the
# profile), so 64 samples put the worst one within (1/64)^2 of its peak, far below the
# resolution of the start times it comes from.
SAMPLES_PER_SEGMENT = 64
CHUNK = 8192  # segments sampled at once (64 samples each: some 50 MB for two robots)


def tracks(points: Array, starts: Array, durations: Array, times: Array) -> Array:
    """Each robot's grasp (x, y) at ``times``.

    points: (robots, n + 1, 2) the plan's points in the cell frame; starts: (robots, n) each
    robot's start of each segment; durations: (n,); times: any shape. Returns
    (robots, *times.shape, 2). A robot rests at point 0 before its first start and at
    each segment's end until its next start."""
    r, n1, _ = points.shape
    flat = times.reshape(-1)
    out = np.empty((r, flat.size, 2))
    for i in range(r):
        j = np.searchsorted(starts[i], flat, side="right") - 1  # the latest segment started
        before = j < 0
        j = np.clip(j, 0, n1 - 2)
        tau = (flat - starts[i][j]) / durations[j]
        s = progress(tau)
        s[before] = 0.0
        a, b = points[i, j], points[i, j + 1]
        out[i] = a + s[:, None] * (b - a)
    return out.reshape(r, *times.shape, 2)


def segment_strain(
    points: Array, starts: Array, durations: Array, pair_lengths: dict[tuple[int, int], float]
) -> Array:
    """(n,) the worst | |g_a - g_b| - L_ab | over each segment's window and every pair."""
    n = durations.shape[0]
    if n > CHUNK:  # bounded memory: a chunk's samples, not the run's
        parts = []
        for k in range(0, n, CHUNK):
            sl = slice(k, min(k + CHUNK, n))
            pts = points[:, k : sl.stop + 1]
            parts.append(segment_strain(pts, starts[:, sl], durations[sl], pair_lengths))
        return np.concatenate(parts)
    if n == 0:
        return np.zeros(0)
    lo = starts.min(axis=0)
    hi = (starts + durations[None, :]).max(axis=0)
    frac = np.linspace(0.0, 1.0, SAMPLES_PER_SEGMENT)
    times = lo[:, None] + frac[None, :] * (hi - lo)[:, None]  # (n, samples)
    at = tracks(points, starts, durations, times)  # (robots, n, samples, 2)
    worst = np.zeros(n)
    for (a, b), length in pair_lengths.items():
        gap = np.linalg.norm(at[a] - at[b], axis=-1)
        worst = np.maximum(worst, np.abs(gap - length).max(axis=1))
    return worst


def lockstep_starts(durations: Array, skews: Array) -> Array:
    """(robots, n) start times of a lockstep run: every robot starts segment k once every
    robot has ended k-1, robot i ``skews[i]`` s after the first."""
    skews = np.asarray(skews, dtype=float)
    lag = skews - skews.min()
    step = durations + lag.max()  # a segment ends when its last robot does
    first = np.concatenate(([0.0], np.cumsum(step)[:-1]))
    out: Array = first[None, :] + lag[:, None]
    return out


def lockstep_strain(
    points: Array, durations: Array, pair_lengths: dict[tuple[int, int], float], skews: Array
) -> Array:
    """(n,) what segment_strain gives for ``lockstep_starts(durations, skews)``, without the
    search for each sample's segment (what a plan's prediction costs: bench plan).

    In a lockstep run robot i starts segment k ``lag_i`` after the segment's first start
    and every robot has ended k-1 by then, so inside k's window (its first start to its
    last end, ``lag_max + d_k`` long) each robot is on segment k: at its start point until
    it starts, at its end point once it has ended. At the window's fraction f robot i is
    at the fraction ``tau = (f (lag_max + d_k) - lag_i) / d_k`` of its segment (clipped to
    0..1 by the profile): the same samples as segment_strain, no absolute time needed.
    With no skew every robot is at the profile of f itself, the same in every segment.

    A pair's gap there, g0 + s_a da - s_b db, has the squared length
    |g0|^2 + 2 s_a g0.da - 2 s_b g0.db + s_a^2 |da|^2 - 2 s_a s_b da.db + s_b^2 |db|^2, each
    coefficient a segment's own: no positions and no hypot per sample."""
    n = durations.shape[0]
    if n == 0:
        return np.zeros(0)
    lag = np.asarray(skews, dtype=float) - float(np.min(skews))
    frac = np.linspace(0.0, 1.0, SAMPLES_PER_SEGMENT)
    in_step = progress(frac)[None, :]  # (1, samples): every robot's fraction, no skew
    worst = np.zeros(n)
    for k in range(0, n, CHUNK):  # bounded memory, as segment_strain
        sl = slice(k, min(k + CHUNK, n))
        if lag.any():
            d = durations[sl][:, None]
            window = frac[None, :] * (lag.max() + d)  # (m, samples), from the first start
            fraction = [progress((window - lag[i]) / d) for i in range(points.shape[0])]
        else:
            fraction = [in_step] * points.shape[0]
        steps = points[:, sl.start + 1 : sl.stop + 1] - points[:, sl]  # (robots, m, 2)
        part = worst[sl]
        for (ia, ib), length in pair_lengths.items():
            g0 = points[ia, sl] - points[ib, sl]
            da, db = steps[ia], steps[ib]
            c0, c1, c2 = _dot(g0, g0), 2.0 * _dot(g0, da), -2.0 * _dot(g0, db)
            c3, c4, c5 = _dot(da, da), -2.0 * _dot(da, db), _dot(db, db)
            sa, sb = fraction[ia], fraction[ib]
            sq = sa * c3 + sb * c4  # (m, samples)
            sq += c1
            sq *= sa
            sq += c0
            tb = sb * c5
            tb += c2
            tb *= sb
            sq += tb
            np.maximum(sq, 0.0, out=sq)  # (rounding: a square is never negative)
            gap = np.sqrt(sq, out=sq)
            gap -= length
            np.maximum(part, np.abs(gap, out=gap).max(axis=1), out=part)
    return worst


def _dot(a: Array, b: Array) -> Array:
    """Row-wise dot products of two (m, 2) arrays, as a column (m, 1)."""
    out: Array = (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])[:, None]
    return out


def expected_strain(
    points: Array, durations: Array, pair_lengths: dict[tuple[int, int], float], skew_s: float
) -> float:
    """The worst strain of a plan whose robots start each segment up to ``skew_s`` apart:
    each robot in turn late by the skew (the others on time)."""
    r = points.shape[0]
    cases = [np.zeros(r)]
    if skew_s > 0:
        for i in range(r):
            skews = np.zeros(r)
            skews[i] = skew_s
            cases.append(skews)
    return max(
        float(lockstep_strain(points, durations, pair_lengths, skews).max(initial=0.0))
        for skews in cases
    )
