"""The daemon's Prometheus endpoint (``[daemon] metrics = "127.0.0.1:9464"``): what IT
monitoring reads, in the text format, from prometheus_client (its HTTP server, in its own
thread; its exposition). Off unless the cell file names the address.

Two kinds of figures:
- counted from the run events as they are published, on the event loop: runs by kind and
  outcome, faults by cause, segments by kind, each carry segment's start skew and strain
  (histograms);
- read at each scrape from the daemon's own status, on the event loop (the scrape's
  thread hands the question over and waits, at most SCRAPE_TIMEOUT_S): readiness, each
  link's state, the I/O module's, the run in progress and its segment, the loop's lag.

Read-only: nothing here can move a robot or change the daemon.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.exposition import start_http_server
from prometheus_client.registry import Collector

from gateway.run.vocabulary import CarryMode, RunKind

# A scrape waits this long for the daemon's status: a loop held longer than that is
# reported as the scrape's failure (cellsync_status_up 0), never by blocking the scraper.
SCRAPE_TIMEOUT_S = 2.0
# Start skew between the robots of a carry segment (s): its design bound is a few ms.
SKEW_BUCKETS = (0.0005, 0.001, 0.002, 0.004, 0.008, 0.016, 0.032, 0.064, 0.128)
# The grasps' strain of a carry segment (mm): the linkage tolerance is typically 0.05-0.5.
STRAIN_BUCKETS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
LINK_STATES = ("connecting", "handshaking", "ready", "backoff", "closed")
ENDINGS = ("done", "fault", "stopped", "aborted")

Status = Callable[[], Awaitable[dict[str, Any]]]


class Telemetry:
    """The registry, fed by ``on_event`` (a ControlServer listener) and, at each scrape,
    by ``status`` (the daemon's status method) and ``lag_s``."""

    def __init__(
        self, loop: asyncio.AbstractEventLoop, status: Status, lag_s: Callable[[], float]
    ) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.runs = Counter(
            "cellsync_runs",
            "runs ended, by kind and outcome",
            ["kind", "outcome"],
            registry=self.registry,
        )
        self.faults = Counter(
            "cellsync_run_faults",
            "runs ended by a fault, by its cause",
            ["cause"],
            registry=self.registry,
        )
        self.segments = Counter(
            "cellsync_segments",
            "segments completed, by run kind",
            ["kind"],
            registry=self.registry,
        )
        self.skew = Histogram(
            "cellsync_carry_skew_seconds",
            "start skew between the robots of a carry segment",
            buckets=SKEW_BUCKETS,
            registry=self.registry,
        )
        self.strain = Histogram(
            "cellsync_carry_strain_mm",
            "the grasps' strain over a carry segment (mm)",
            buckets=STRAIN_BUCKETS,
            registry=self.registry,
        )
        self.registry.register(_StatusCollector(loop, status, lag_s))
        self._done: dict[Any, int] = {}  # per run in progress: its segments counted
        self._server: Any = None
        self._thread: threading.Thread | None = None

    def on_event(self, event: dict[str, Any]) -> None:
        """A published daemon event: run events are counted (on the loop, cheap)."""
        name = str(event.get("event", ""))
        if not name.startswith("run."):
            return
        what = name[4:]
        workspace = event.get("mode") == CarryMode.WORKSPACE
        kind = str(RunKind.WORKSPACE if workspace else RunKind.CARRY)
        if what == "segment":
            self.segments.labels(kind).inc(self._completed(event))
        elif what in ENDINGS:
            self._done.pop(event.get("run"), None)
            self.runs.labels(kind, what).inc()
            if what == "fault":
                self.faults.labels(str(event.get("cause") or "unknown")).inc()

    def _completed(self, event: dict[str, Any]) -> int:
        """The segments a progress event reports done since the run's one before: a
        workspace run's event is one robot's one segment; a carry's covers a unit, its
        ``done`` the run's count so far."""
        if "robot" in event:
            return 1
        run, done = event.get("run"), int(event.get("done") or 0)
        before = self._done.get(run, 0)
        self._done[run] = done
        return max(done - before, 0)

    def on_segment(self, skew_ms: float | None, strain_mm: float | None) -> None:
        """A carry segment as it is journalled: its start skew and strain observed."""
        if skew_ms is not None:
            self.skew.observe(skew_ms / 1000.0)
        if strain_mm is not None:
            self.strain.observe(strain_mm)

    def start(self, host: str, port: int) -> int:
        """Serve on host:port (0: any free port); the port served."""
        self._server, self._thread = start_http_server(port, addr=host, registry=self.registry)
        return int(self._server.server_address[1])

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join()
            self._thread = None


class _StatusCollector(Collector):
    """The daemon's status as gauges, asked of the event loop at each scrape."""

    def __init__(
        self, loop: asyncio.AbstractEventLoop, status: Status, lag_s: Callable[[], float]
    ) -> None:
        self.loop, self.status, self.lag_s = loop, status, lag_s

    def describe(self) -> list[Metric]:
        return []  # known only at a scrape: nothing to check at registration

    def collect(self) -> Iterator[Metric]:
        up = GaugeMetricFamily("cellsync_status_up", "the daemon answered this scrape's status")
        try:
            fut = asyncio.run_coroutine_threadsafe(self._read(), self.loop)
            st, lag = fut.result(SCRAPE_TIMEOUT_S)
        except (TimeoutError, RuntimeError, OSError):  # a held loop, or one shutting down
            up.add_metric([], 0)
            yield up
            return
        up.add_metric([], 1)
        yield up
        yield _gauge(
            "cellsync_ready",
            "the cell is ready for a run (every link and the module)",
            1 if st.get("ready") else 0,
        )
        link = GaugeMetricFamily(
            "cellsync_link_state",
            "each controller link's state (1: the one it is in)",
            labels=["robot", "state"],
        )
        fault = GaugeMetricFamily(
            "cellsync_controller_error",
            "each controller's latched error code (0: none)",
            labels=["robot"],
        )
        for robot in st.get("robots", []):
            for state in LINK_STATES:
                link.add_metric([robot["name"], state], 1 if robot.get("link") == state else 0)
            fault.add_metric([robot["name"]], float(robot.get("error") or 0))
        yield link
        yield fault
        io = st.get("io")
        if io is not None:
            yield _gauge(
                "cellsync_io_up", "the I/O module answers", 1 if io.get("state") == "ready" else 0
            )
        run = st.get("run")
        yield _gauge("cellsync_run_in_progress", "a run is in progress", 0 if run is None else 1)
        if run is not None:
            yield _gauge(
                "cellsync_run_id", "the run in progress (journal id)", float(run.get("run") or 0)
            )
        yield _gauge(
            "cellsync_loop_lag_seconds",
            "the event loop's longest lag since the last ping (probed while a run starts or runs)",
            lag,
        )

    async def _read(self) -> tuple[dict[str, Any], float]:
        return await self.status(), self.lag_s()


def _gauge(name: str, doc: str, value: float) -> GaugeMetricFamily:
    g = GaugeMetricFamily(name, doc)
    g.add_metric([], value)
    return g
