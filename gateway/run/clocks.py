"""Each controller's clock against the gateway's: offset = controller time - gateway time.

Estimated from PING/PONG round trips: the controller read its clock somewhere inside the
round trip, so with the midpoint as the estimate the error is at most half the RTT; the
sample with the smallest RTT is taken. Loopback: tens of microseconds; a real controller
(1 ms timer) a millisecond or so, which bounds what the skew metric can resolve there.
"""

from __future__ import annotations

import time

from drivers.link import ControllerLink

OFFSET_SAMPLES = 16


async def offset(link: ControllerLink, samples: int = OFFSET_SAMPLES) -> tuple[float, float]:
    """(offset_s, rtt_s) of the best of ``samples`` round trips."""
    best: tuple[float, float] | None = None
    for _ in range(samples):
        t0 = time.perf_counter()
        pong = await link.ping()
        t1 = time.perf_counter()
        rtt = t1 - t0
        est = pong.time - (t0 + t1) / 2.0
        if best is None or rtt < best[1]:
            best = (est, rtt)
    assert best is not None
    return best
