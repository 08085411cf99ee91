"""The paper's shared-workspace test (section 4, eq. 9), as published: kept to compare.

Robot R2 may make a move when each of its elbow and wrist (P'theta2, P'theta3) is further
than 2l from each link of the privileged robot R1 (L1: base to elbow, L2: elbow to wrist):

    d(P, L) = ((y0 - y1) x + (x1 - x0) y + (x0 y1 - x1 y0)) / |P1 - P0|        (eq. 9)

is the distance from P to the link's line; when it is not above 2l and P projects inside
the link, the move is refused; when P projects outside, the distance to the nearer end
decides. Eq. 9 is signed (its sign says on which side of the line P lies), and the text
compares "the distances d" with 2l: read literally, every point on the negative side is
"closer than 2l". `eq9_clear` takes |d|, the evident intent.

What it misses, and why cellsync does not use it: it tests four points against two
segments, so two links that cross each other pass with every endpoint far from the other
robot's links (tests/gateway/test_clearance.py builds one), and it tests a pose, not the
motion to the next one.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def eq9(p: ArrayLike, l0: ArrayLike, l1: ArrayLike) -> Array:
    """Signed distance (eq. 9) of points p (..., 2) from the lines through l0, l1 (..., 2)."""
    p, l0, l1 = (np.asarray(v, dtype=float) for v in (p, l0, l1))
    x, y = p[..., 0], p[..., 1]
    x0, y0, x1, y1 = l0[..., 0], l0[..., 1], l1[..., 0], l1[..., 1]
    num = (y0 - y1) * x + (x1 - x0) * y + (x0 * y1 - x1 * y0)
    return np.asarray(num / np.hypot(x1 - x0, y1 - y0))


def eq9_clear(points: ArrayLike, links: ArrayLike, two_l: float) -> bool:
    """The paper's test: may the robot with `points` (k, 2) (its elbow and wrist) move, the
    privileged robot's links being `links` (m, 2, 2) (each link's two ends)?"""
    pts = np.asarray(points, dtype=float)[:, None, :]
    lk = np.asarray(links, dtype=float)[None, :, :, :]
    l0, l1 = lk[..., 0, :], lk[..., 1, :]
    d = np.abs(eq9(pts, l0, l1))
    seg = l1 - l0
    u = np.einsum("...i,...i->...", pts - l0, seg) / np.einsum("...i,...i->...", seg, seg)
    inside = (u >= 0) & (u <= 1)
    ends = np.minimum(np.linalg.norm(pts - l0, axis=-1), np.linalg.norm(pts - l1, axis=-1))
    ok = np.where(d > two_l, True, np.where(inside, False, ends > two_l))
    return bool(ok.all())
