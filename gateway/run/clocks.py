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

import asyncio

from drivers.link import ControllerLink

OFFSET_SAMPLES = 24


def now() -> float:
    """The gateway's control clock, in seconds: the running event loop's. On a real loop
    that is time.monotonic(); in the test suite and the simulating benchmarks it is the
    virtual clock of the whole in-process cell (sim_controller/virtual.py), so every
    deadline, timeout and measured interval of the gateway is on the cell's one clock.
    Wall-clock time (time.time()) is kept for what people read: the journal's dates."""
    return asyncio.get_running_loop().time()


async def offset(link: ControllerLink, samples: int = OFFSET_SAMPLES) -> tuple[float, float]:
    """(offset_s, rtt_s): the estimate and the shortest round trip of ``samples``."""
    bound = -float("inf")
    rtt = float("inf")
    for _ in range(samples):
        t0 = now()
        pong = await link.ping()
        t1 = now()
        bound = max(bound, pong.time - t1)
        rtt = min(rtt, t1 - t0)
    return bound, rtt
