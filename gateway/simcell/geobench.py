"""`cellsync bench geometry`: the segment distance against an independent library.

The reference is coal (the maintained fork of FCL, the Flexible Collision Library): each
pair becomes two capsules of radius ORACLE_RADIUS_MM and coal's distance plus both radii is
their axes' distance. coal is an optional dependency (`pip install -e .[test]`), imported
here only.

coal is not exact either: on nearly parallel segments it is off by up to 1e-5 mm. Where
the two disagree by more than AGREE_MM, `exact_distance` settles it: the same minimum in
rational arithmetic (fractions.Fraction, no rounding until the final square root), over
every candidate (the interior critical point and the four end-to-segment minima).
"""

from __future__ import annotations

import math
import time
from fractions import Fraction
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gateway.geometry.workspace.segdist import segment_distance_soa
from protocol.errors import CellsyncError

Array = NDArray[np.float64]

ORACLE_RADIUS_MM = 1.0
# Coordinates of a cell: within a metre of the origin.
SPAN_MM = 1000.0


def adversarial_pairs(n: int, seed: int = 0) -> Array:
    """n segment pairs (n, 4, 3): p0, p1, q0, q1. Random ones, and a tenth each of the kinds
    that break naive code: parallel, anti-parallel and collinear, nearly parallel, a point
    against a segment, a point against a point, and touching (q0 on segment p)."""
    rng = np.random.default_rng(seed)
    pairs = rng.uniform(-SPAN_MM / 2, SPAN_MM / 2, (n, 4, 3))
    kinds = np.array_split(rng.permutation(n), 10)
    d1 = pairs[:, 1] - pairs[:, 0]
    par, anti, col, near, pt_seg, pt_pt, touch = kinds[:7]
    pairs[par, 3] = pairs[par, 2] + d1[par] * rng.uniform(0.1, 2, (len(par), 1))
    pairs[anti, 3] = pairs[anti, 2] - d1[anti] * rng.uniform(0.1, 2, (len(anti), 1))
    line = rng.uniform(-1.5, 1.5, (len(col), 2, 1))
    pairs[col, 2:] = pairs[col, None, 0] + line * d1[col, None]
    tilt = rng.normal(size=(len(near), 3)) * 1e-7
    pairs[near, 3] = pairs[near, 2] + d1[near] * (1 + tilt)
    pairs[pt_seg, 1] = pairs[pt_seg, 0]
    pairs[pt_pt, 1] = pairs[pt_pt, 0]
    pairs[pt_pt, 3] = pairs[pt_pt, 2]
    pairs[touch, 2] = pairs[touch, 0] + d1[touch] * rng.uniform(0, 1, (len(touch), 1))
    return pairs


def soa(pairs: Array) -> tuple[Array, Array, Array, Array]:
    p0, p1, q0, q1 = (np.ascontiguousarray(pairs[:, k].T) for k in range(4))
    return p0, p1, q0, q1


def coal_distances(pairs: Array) -> tuple[Array, float]:
    """Every pair's axis distance by coal, and the seconds its distance calls took."""
    try:
        import coal  # type: ignore[import-untyped]
    except ImportError as e:  # pragma: no cover - the test extra installs it
        raise CellsyncError(
            "bench geometry needs coal, its reference: pip install -e .[test]"
        ) from e
    shapes = [_capsule(coal, p0, p1) for p0, p1 in zip(pairs[:, 0], pairs[:, 1], strict=True)]
    others = [_capsule(coal, q0, q1) for q0, q1 in zip(pairs[:, 2], pairs[:, 3], strict=True)]
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    out = np.empty(len(pairs))
    t0 = time.perf_counter()
    for i, ((s1, t1), (s2, t2)) in enumerate(zip(shapes, others, strict=True)):
        res.clear()
        out[i] = coal.distance(s1, t1, s2, t2, req, res)
    spent = time.perf_counter() - t0
    return out + 2 * ORACLE_RADIUS_MM, spent


def _capsule(coal: Any, p0: Array, p1: Array) -> tuple[Any, Any]:
    """coal's capsule lies along its frame's z axis, centred: rotate z onto p1 - p0."""
    length = float(np.linalg.norm(p1 - p0))
    tf = coal.Transform3s()
    tf.setTranslation(0.5 * (p0 + p1))
    if length > 0:
        z = (p1 - p0) / length
        v = np.cross([0.0, 0.0, 1.0], z)
        if np.linalg.norm(v) < 1e-12:
            rot = np.eye(3) if z[2] > 0 else np.diag([1.0, -1.0, -1.0])
        else:
            vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
            rot = np.eye(3) + vx + vx @ vx / (1 + z[2])
        tf.setRotation(rot)
    return coal.Capsule(ORACLE_RADIUS_MM, length), tf


# Disagreement above this is adjudicated by exact arithmetic (the error target).
AGREE_MM = 1e-9


def exact_distance(p0: Array, p1: Array, q0: Array, q1: Array) -> float:
    """The segments' distance in rational arithmetic, then one rounding (slow: tests and
    adjudication only)."""
    P0, P1, Q0, Q1 = ([Fraction(float(x)) for x in v] for v in (p0, p1, q0, q1))
    d1 = [P1[i] - P0[i] for i in range(3)]
    d2 = [Q1[i] - Q0[i] for i in range(3)]
    r = [P0[i] - Q0[i] for i in range(3)]

    def dot(u: list[Fraction], v: list[Fraction]) -> Fraction:
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    def unit(x: Fraction) -> Fraction:
        return min(max(x, Fraction(0)), Fraction(1))

    a, e, b, c, f = dot(d1, d1), dot(d2, d2), dot(d1, d2), dot(d1, r), dot(d2, r)
    cands: list[tuple[Fraction, Fraction]] = []
    denom = a * e - b * b
    if denom > 0:
        s, t = (b * f - c * e) / denom, (a * f - b * c) / denom
        if 0 <= s <= 1 and 0 <= t <= 1:
            cands.append((s, t))
    for s in (Fraction(0), Fraction(1)):
        cands.append((s, unit((b * s + f) / e) if e else Fraction(0)))
    for t in (Fraction(0), Fraction(1)):
        cands.append((unit((b * t - c) / a) if a else Fraction(0), t))
    best = min(
        dot(g, g) for g in ([r[i] + s * d1[i] - t * d2[i] for i in range(3)] for s, t in cands)
    )
    return math.sqrt(best)


def bench_geometry(pairs: int = 100_000, repeat: int = 7, seed: int = 0) -> dict[str, Any]:
    data = adversarial_pairs(pairs, seed)
    arrays = soa(data)
    out = np.empty(pairs)
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        segment_distance_soa(*arrays, out=out)
        best = min(best, time.perf_counter() - t0)
    ref, ref_s = coal_distances(data)
    vs_coal = np.abs(out - ref)
    # Where coal and cellsync disagree, exact arithmetic says which is right: the reference
    # is then the exact value.
    split = np.flatnonzero(vs_coal > AGREE_MM)
    exact = np.array([exact_distance(*data[i]) for i in split])
    truth = ref.copy()
    truth[split] = exact
    err = np.abs(out - truth)
    coal_err = np.abs(ref[split] - exact)
    return {
        "pairs": pairs,
        "pairs_per_s": round(pairs / best),
        "reference": "coal capsule-capsule distance (exact arithmetic where they disagree)",
        "reference_pairs_per_s": round(pairs / ref_s),
        "ratio": round(ref_s / best, 1),
        "max_abs_error_mm": float(err.max()),
        "max_abs_error_vs_coal_mm": float(vs_coal.max()),
        "disagreements": int(split.size),
        "coal_wrong": int((coal_err > AGREE_MM).sum()),
        "coal_max_error_mm": float(coal_err.max()) if split.size else 0.0,
    }
