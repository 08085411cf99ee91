"""Each controller's clock against the gateway's: offset = controller time - gateway time.

Estimated from PING/PONG round trips. A controller's clock is read at a tick: V+ TIMER
has 1 ms resolution, and the simulated V+ reads the instant of the 1 ms slice the server
task runs in. The reading happened before the PONG left, so before the gateway received
it at t1: each round trip gives a lower bound, ``pong - t1 <= offset``, that holds
whatever the tick and however late the controller answered. The bound is tight when the
tick came just before the reply left; over many round trips at unrelated phases the
largest bound approaches the offset from below, to within the reply's one-way trip
(about half the shortest round trip, which is added back). The midpoint of one round
trip, the usual estimate, is off by up to a whole tick here: a millisecond, the size of
the skews being measured.
"""

from __future__ import annotations

import time

from drivers.link import ControllerLink

OFFSET_SAMPLES = 24


async def offset(link: ControllerLink, samples: int = OFFSET_SAMPLES) -> tuple[float, float]:
    """(offset_s, rtt_s): the estimate and the shortest round trip of ``samples``."""
    bound = -float("inf")
    rtt = float("inf")
    for _ in range(samples):
        t0 = time.perf_counter()
        pong = await link.ping()
        t1 = time.perf_counter()
        bound = max(bound, pong.time - t1)
        rtt = min(rtt, t1 - t0)
    return bound + rtt / 2.0, rtt
