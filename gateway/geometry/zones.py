"""Shared zones, from the conflict map of two paths. Pure numpy and plain Python, no I/O.

The conflict map C (gateway/geometry/clearance.py) says which segment i of robot a may
come within the clearance of which segment j of robot b. A zone is a connected component
of the bipartite graph whose edges are the conflicts: every segment of a that conflicts
with anything belongs to exactly one zone, and so does every segment of b. So

    C[i, j] implies zone_a[i] == zone_b[j]

(`check_partition` asserts it): a robot moving through segments of zone z can meet only
the other robot's segments of zone z. A segment of no zone (free, label FREE) meets nothing
the other robot ever sweeps. On each path a zone's segments form stretches (maximal runs
of one label); stretches of different zones may touch, forming a chain.

The privilege protocol (protocol/PROTOCOL.md, section 8) stands on these facts:

- exclusion: a robot moves in a stretch of z only while it holds z, and one robot holds z
  at a time, so the two robots never sweep conflicting segments at once;
- a safe place to wait: the point before a chain is the end of a free segment, clear of
  every place the other robot's path goes;
- a safe retreat (the magnet): a robot that holds the zones of its chain so far can go
  back along it to the chain's start: those segments meet only the other robot's segments
  of the zones it holds itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FREE = -1


@dataclass(frozen=True)
class Stretch:
    """Segments [first, last] of one path, all of one zone."""

    zone: int
    first: int
    last: int


@dataclass(frozen=True)
class Zones:
    """Each path's zone labels (FREE or 0..count-1), per segment."""

    count: int
    a: NDArray[np.int64]
    b: NDArray[np.int64]

    def stretches(self, robot: int) -> list[Stretch]:
        return stretches(self.a if robot == 0 else self.b)

    def chain_start(self, robot: int, segment: int) -> int:
        """The first segment of the chain of stretches holding `segment` (the segment
        after the last free one before it, or 0)."""
        labels = self.a if robot == 0 else self.b
        free = np.flatnonzero(labels[:segment] == FREE)
        return int(free[-1]) + 1 if free.size else 0


def zones(conflict: NDArray[np.bool_]) -> Zones:
    """Label every segment of both paths with its zone (module docstring)."""
    n_a, n_b = conflict.shape
    parent = list(range(n_a + n_b))  # union-find over a's segments, then b's

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in np.argwhere(conflict):
        ri, rj = find(int(i)), find(n_a + int(j))
        if ri != rj:
            parent[ri] = rj
    used = np.zeros(n_a + n_b, dtype=bool)
    used[:n_a] = conflict.any(axis=1)
    used[n_a:] = conflict.any(axis=0)
    roots: dict[int, int] = {}
    labels = np.full(n_a + n_b, FREE, dtype=np.int64)
    for k in np.flatnonzero(used):
        labels[k] = roots.setdefault(find(int(k)), len(roots))
    return Zones(count=len(roots), a=labels[:n_a], b=labels[n_a:])


def stretches(labels: NDArray[np.int64]) -> list[Stretch]:
    out: list[Stretch] = []
    start = 0
    for k in range(1, len(labels) + 1):
        if k == len(labels) or labels[k] != labels[start]:
            if labels[start] != FREE:
                out.append(Stretch(int(labels[start]), start, k - 1))
            start = k
    return out


def check_partition(conflict: NDArray[np.bool_], z: Zones) -> None:
    """Raise AssertionError unless every conflict lies inside one zone (a self-check)."""
    i, j = np.nonzero(conflict)
    bad = z.a[i] != z.b[j]
    free = (z.a[i] == FREE) | (z.b[j] == FREE)
    if bad.any() or free.any():
        raise AssertionError(f"conflicts across zones at {np.argwhere(conflict)[bad | free][:5]}")
