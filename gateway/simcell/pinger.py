"""A ping client in a process of its own, for `bench daemon`: the round trip an operator's
`cellsync` command sees while the daemon works, measured where nothing of the bench can
delay it (the bench's process also runs the simulated cell, whose interpreter would make
the bench's own pings late and blame the daemon for it).

`python -m gateway.simcell.pinger SOCKET PERIOD_S`: one ping a period, each on a connection
of its own (as a command makes); when its stdin closes it prints one JSON line:
{"pings": n, "rtt_ms_max": ..., "lag_ms_max": ...} (``lag_ms_max``: the most the daemon's
own probe reported) and exits. Its first line, once the first ping is answered, says
that it samples. Blocking sockets only: this is a measuring instrument.
"""

from __future__ import annotations

import json
import os
import select
import socket
import sys
import time
from typing import Any

from gateway.daemon.api import API_VERSION, line

# A ping the daemon does not answer in this long is reported as this long: the bench's
# figure is then far past its target, and the pinger still ends when it is told to.
PING_TIMEOUT_S = 30.0


def ping(path: str) -> tuple[float, float]:
    """One ping on a fresh connection: its round trip (s) and the daemon's reported lag (ms)."""
    t0 = time.perf_counter()
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(PING_TIMEOUT_S)
        sock.connect(path)
        sock.sendall(line({"v": API_VERSION, "id": 1, "method": "ping", "params": {}}))
        with sock.makefile("rb") as answers:
            reply: dict[str, Any] = json.loads(answers.readline() or b"{}")
    rtt = time.perf_counter() - t0
    return rtt, float(reply.get("result", {}).get("loop_lag_ms_max", 0.0))


def main(argv: list[str]) -> int:
    path, period = argv[0], float(argv[1])
    rtts: list[float] = []
    lags: list[float] = []
    while True:
        try:
            rtt, lag = ping(path)
        except TimeoutError:
            rtt, lag = PING_TIMEOUT_S, 0.0
        rtts.append(rtt)
        lags.append(lag)
        if len(rtts) == 1:
            print("sampling", flush=True)  # the bench waits for this line
        told, _, _ = select.select([sys.stdin], [], [], period)  # the sampling period
        if told and not os.read(sys.stdin.fileno(), 1):
            break
    print(
        json.dumps(
            {
                "pings": len(rtts),
                "rtt_ms_max": round(max(rtts) * 1000.0, 2),
                "lag_ms_max": round(max(lags), 2),
            }
        ),
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
