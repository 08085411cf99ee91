"""The distance between two line segments in 3D, vectorized. Pure numpy, no I/O.

Two capsules (a segment swept by a ball) are apart by the distance of their axes minus
both radii, so this is the one primitive the shared workspace's clearance is made of.

The closest points are P(s) = p0 + s (p1 - p0) and Q(t) = q0 + t (q1 - q0), s and t in
[0, 1]. With d1 = p1 - p0, d2 = q1 - q0, r = p0 - q0 and

    a = d1.d1,  e = d2.d2,  b = d1.d2,  c = d1.r,  f = d2.r,  D = a e - b^2,

the squared distance |r + s d1 - t d2|^2 is a convex quadratic in (s, t). Its minimum
over the square is found as Ericson does (Real-Time Collision Detection, 5.1.9): s where
the lines' common normal meets line p, clamped; t as the best for that s, clamped; s again
as the best for that t. Three cases need care, and none divides by (nearly) zero:

- a degenerate segment (a point, |d| below EPS_MM): its parameter is 0;
- nearly parallel segments: the textbook s = (b f - c e) / (a e - b^2) loses every digit
  to cancellation (at 1e-7 rad over a metre the error was 1e-4 mm). Here
  s = ((d2 x r) . n) / |n|^2 with n = d1 x d2, which needs no subtraction of near-equal
  products and keeps full precision;
- parallel segments (n = 0): every s is on a common normal, s = 0 starts the alternation
  (t for s, s for t), which ends on the overlap or at the nearest ends;
- one more alternating step (s for t, then t for s) follows in every case: each is an
  exact minimisation in one variable, so it never increases the distance, and the true
  minimum is a fixed point of it.

tests/gateway/test_segdist.py checks this against coal (an independent collision
library) on random and adversarial pairs; `cellsync bench geometry` measures both.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

# A segment shorter than this is a point (mm). Far below any capsule's radius, far
# above float64's round-off on cell coordinates (1e-13 mm at 1 m).
EPS_MM = 1e-9


# Pairs per pass: the temporaries of one pass (about 20 arrays of CHUNK floats) stay in
# the CPU's L2 cache; measured fastest at 4k-8k on the cell PC class of machine.
CHUNK = 8192


def segment_distance(p0: ArrayLike, p1: ArrayLike, q0: ArrayLike, q1: ArrayLike) -> Array:
    """Distance between segments [p0, p1] and [q0, q1]: arrays (..., 3), broadcast -> (...)."""
    ends = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (p0, p1, q0, q1)))
    shape = ends[0].shape
    if shape[-1:] != (3,):
        raise ValueError(f"segment ends must be (..., 3) arrays, got shape {shape}")
    soa = [np.ascontiguousarray(v.reshape(-1, 3).T) for v in ends]
    return segment_distance_soa(*soa).reshape(shape[:-1])


def segment_distance_soa(
    p0: Array, p1: Array, q0: Array, q1: Array, out: Array | None = None
) -> Array:
    """The same on coordinates laid out as (3, N) arrays: the layout the clearance code
    builds, about three times faster than transposing (N, 3) rows first."""
    n = p0.shape[1]
    if out is None:
        out = np.empty(n)
    eps2 = EPS_MM * EPS_MM
    for lo in range(0, n, CHUNK):
        hi = min(n, lo + CHUNK)
        a0, b0 = p0[:, lo:hi], q0[:, lo:hi]
        d1 = p1[:, lo:hi] - a0
        d2 = q1[:, lo:hi] - b0
        r = a0 - b0
        a = np.einsum("ij,ij->j", d1, d1)
        e = np.einsum("ij,ij->j", d2, d2)
        b = np.einsum("ij,ij->j", d1, d2)
        c = np.einsum("ij,ij->j", d1, r)
        f = np.einsum("ij,ij->j", d2, r)
        # s where the lines' common normal meets line p, from cross products: ae - b^2
        # would lose every digit to cancellation for nearly parallel segments, where
        # n = d1 x d2 keeps them (|n|^2 is ae - b^2, computed without the subtraction).
        nx, ny, nz = _cross(d1, d2)
        mx, my, mz = _cross(d2, r)
        nn = nx * nx
        nn += ny * ny
        nn += nz * nz
        s = mx * nx
        s += my * ny
        s += mz * nz
        # Parallel (or a point): n = 0, and s = 0 (x / inf) starts the alternation.
        s /= np.where(nn > 0.0, nn, np.inf)
        np.clip(s, 0.0, 1.0, out=s)
        # A point's 1/|d|^2 is huge but finite; its parameter is then forced to 0.
        inv_a = 1.0 / np.maximum(a, eps2)
        inv_e = 1.0 / np.maximum(e, eps2)
        t = (b * s + f) * inv_e
        np.clip(t, 0.0, 1.0, out=t)
        # s for that t, then t for that s: Ericson's re-clamp and the refinement step.
        s = (b * t - c) * inv_a
        np.clip(s, 0.0, 1.0, out=s)
        s[a <= eps2] = 0.0
        t = (b * s + f) * inv_e
        np.clip(t, 0.0, 1.0, out=t)
        t[e <= eps2] = 0.0
        gap = r + s * d1 - t * d2
        np.sqrt(np.einsum("ij,ij->j", gap, gap), out=out[lo:hi])
    return out


def _cross(u: Array, v: Array) -> tuple[Array, Array, Array]:
    """The components of the cross products of (3, N) columns."""
    return u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]
