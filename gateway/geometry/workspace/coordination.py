"""The coordination diagram of two paths: where both robots may be at once, and from where
both can still finish. Pure numpy.

A cell (i, j) of the grid is "a occupies segment i's swept volume and b segment j's": a
robot running segment i, or standing at its end, is inside it (the start of the path is
inside segment 0). A cell is free when the conflict map says the two volumes keep their
clearance. A robot moving on takes a step (i, j) -> (i + 1, j); the magnet's retreat is a
step back, (i, j) -> (i - 1, j).

`viable[i, j]`: from (i, j) there is a monotone path of free cells to (n_a - 1, n_b - 1),
both robots at their ends, moving forward only. The supervisor (gateway/run/workspace/supervisor.py)
keeps the corner of the two reservations viable, which is what makes it deadlock-free:
when both robots have reached what they were granted, one of the two forward steps from
a viable cell is viable again, and free.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Bools = NDArray[np.bool_]


def viable(conflict: Bools) -> Bools:
    """Forward viability of every cell (module docstring), by rows from the last."""
    free = ~np.asarray(conflict, dtype=bool)
    n_a, n_b = free.shape
    out = np.zeros_like(free)
    idx = np.arange(n_b)
    big = n_b + 1
    below = np.zeros(n_b, dtype=bool)
    below_end = np.zeros(n_b, dtype=bool)
    below_end[-1] = True  # the last row: only moving b on is left; its goal is the last cell
    for i in range(n_a - 1, -1, -1):
        row = free[i]
        goal = (below if i < n_a - 1 else below_end) & row
        # viable[i, j]: some k >= j with goal[k] and row[j..k] all free.
        next_goal = np.minimum.accumulate(np.where(goal, idx, big)[::-1])[::-1]
        next_block = np.minimum.accumulate(np.where(~row, idx, big)[::-1])[::-1]
        out[i] = row & (next_goal < next_block)
        below = out[i]
    return out
