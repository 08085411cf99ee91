"""The motion profile every controller runs for a carry segment, as cellsync plans it.

Each segment runs rest to rest as one MOVES with a DURATION. The controller is sent a
speed high enough that its own profile for the segment is a triangle (it accelerates at
its acceleration a to the middle, then brakes: distance d < v^2 / a), so the profile's
natural length is 2 sqrt(d / a); DURATION then slows the motion in time to the segment's
duration T, keeping its shape. Every robot thus follows the same normalised profile
s(tau), tau = t / T in [0, 1]:

    s = 2 tau^2              (tau <= 1/2)
    s = 1 - 2 (1 - tau)^2    (tau >= 1/2)

with peak speed 2 d / T at the middle and acceleration 4 d / T^2 (at most a when T is at
least the natural length). NOT CONFIRMED: that V+ DURATION stretches a motion this way
(protocol/vplus/README.md); the simulator does (sim_controller/arm.py), and a robot that
does not shows it in the strain measured from its reports (gateway/geometry/carry/strain.py).

Pure numpy; times in seconds, lengths in mm (degrees for a turn).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

# The speed sent is this much above the least that keeps the profile a triangle (a margin
# for the controller's rounding), and a turn must stay this far below the turn at which
# the yaw profile would stop being one.
TRIANGLE_MARGIN = 0.8
COMMAND_FACTOR = 1.0 / TRIANGLE_MARGIN


def triangle_time(distance: ArrayLike, peak: float, accel: float) -> Array:
    """The shortest duration of each rest-to-rest segment with the triangle's peak at most
    ``peak`` and its acceleration at most ``accel``."""
    d = np.asarray(distance, dtype=float)
    out: Array = np.maximum(2.0 * d / peak, 2.0 * np.sqrt(d / accel))
    return out


def command_speed(distance: ArrayLike, accel: float) -> Array:
    """The SPEED each segment is sent with: its profile is then a triangle (d < v^2 / a)."""
    d = np.asarray(distance, dtype=float)
    out: Array = np.maximum(COMMAND_FACTOR * np.sqrt(accel * d), 1.0)
    return out


def progress(tau: ArrayLike) -> Array:
    """s(tau): the fraction of a segment covered at the fraction tau of its duration
    (clipped: 0 before the start, 1 after the end).

    Both halves of the triangle in one expression: with u = tau - 1/2 in [-1/2, 1/2],
    s = 1/2 + 2 u (1 - |u|) is 2 tau^2 for u <= 0 and 1 - 2 (1 - tau)^2 for u >= 0 (expand
    either), computed in place: the strain model evaluates it on millions of samples a
    plan, and one pass is 7 times faster than both branches and a select."""
    u = np.asarray(np.clip(np.asarray(tau, dtype=float) - 0.5, -0.5, 0.5))
    out: Array = np.empty_like(u)  # (a 0-d array for a number, as before)
    np.abs(u, out=out)
    np.subtract(1.0, out, out=out)
    np.multiply(out, u, out=out)
    np.multiply(out, 2.0, out=out)
    np.add(out, 0.5, out=out)
    return out
