"""Each controller's clock against the gateway's: offset = controller time - gateway time.

Estimated from PING/PONG round trips. A controller's clock is read at a tick: V+ TIMER
has 1 ms resolution, and the simulated V+ reads the instant of the 1 ms slice the server
task runs in. The reading happened before the PONG left, so before the gateway received
it at t1: each round trip gives a lower bound, ``pong - t1 <= offset``, that holds
whatever the tick and however late the controller answered. The bound is tight when the
reply left just after the tick it read; over many round trips at unrelated phases the
largest bound approaches the offset from below, to within the controller's shortest time
from its tick to the reply reaching the gateway (about a slice on the simulated V+, which
reads a request at the start of its next cycle). That remainder is alike for two
controllers running the same programs, so the skew between them, what the offsets are
for, keeps little of it. The midpoint of a round trip, the usual estimate, assumes a
reply halfway: a V+ server task that reads requests once per 16 ms cycle answers late in
the round trip, and the midpoint is then off by up to 8 ms.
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
    return bound, rtt
