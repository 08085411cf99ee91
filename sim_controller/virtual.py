"""One virtual clock and one in-memory network for a whole in-process cell.

``VirtualLoop`` is an asyncio event loop whose ``time()`` is virtual: it stands still while
anything is ready to run, and when nothing is (no ready callback, no I/O ready on a poll,
no thread of ``run_in_executor`` still working) it jumps to the next timer. So everything
on the loop (the gateway's lockstep engine, link timeouts and heartbeats, the simulated
controllers' 1 ms V+ slices, the arms, the I/O module) sees the same instants on every
run, whatever the machine's load: what happens between two instants is instantaneous in
loop time, and a 10 s carry takes as long as its computation.

The rules, and why they are these (looptime, the well-kept library, was tried first: it
advances the clock after 42 idle loop cycles and, while a thread works, in step with real
time, both of which make the outcome depend on scheduling, the very thing to remove):

- the clock never moves while a callback is ready (asyncio polls with timeout 0 then);
- a poll that finds real I/O ready returns it without moving the clock;
- while a thread started by ``run_in_executor`` (``asyncio.to_thread``) has not finished,
  the loop waits for it in real time and the clock stands still: work done off the loop
  takes no loop time, as work on it takes none;
- otherwise the clock jumps to the earliest timer, exactly (``call_at(t)`` runs at t).

The network: TCP connections and servers (``loop.create_connection`` and
``loop.create_server``, so ``asyncio.open_connection``, ``asyncio.start_server`` and
pymodbus' TCP transport alike) are in-memory pipes between the two ends, on one virtual
host: a port is a port whatever address is given. Bytes written arrive ``latency_s``
later in loop time (a LAN's one-way latency), in order; ``close()`` and ``abort()`` arrive
as an end of stream after the data (a FIN), ``abort()`` with unread data received as a
connection reset, as Linux does. A socket that is not TCP (unix
sockets, pipes, ptys) stays real: it is polled as above, but a peer in another process or
behind a kernel queue is not on this clock, so a test that needs one runs on real time.
Subprocesses are refused: a child runs on real time, which this clock cannot wait for.
"""

from __future__ import annotations

import asyncio
import collections
import errno
import functools
import itertools
import selectors
import socket
from collections.abc import Callable
from typing import Any, TypeVar

_T = TypeVar("_T")
_Event = tuple[selectors.SelectorKey, int]

# The clock starts here, not at 0: code that takes "0" for "long ago" (a last-seen time
# never set) must not see a fresh loop as the epoch.
START_S = 10_000.0
# One-way latency of a connection on the in-memory network: half the raw round trip the
# simulated I/O module answers in on loopback (`cellsync bench io`: 0.5 ms), a switched
# LAN's order of magnitude. Never zero: a loop that polls a peer back to back (the
# lockstep engine's done lines) must let the clock move, and at a real round trip's pace.
LATENCY_S = 250e-6
# Ports handed out for port 0, as an OS's ephemeral range.
EPHEMERAL_FIRST = 40_000
# A write arrives in pieces of at most this many bytes, as a socket's reads return what its
# receive buffer held: a receiver that pauses reading (a StreamReader at its limit) stops
# taking a long write part-way, and the rest stays with the sender.
SEGMENT_BYTES = 16384


class VirtualLoop(asyncio.SelectorEventLoop):
    """An event loop on a virtual clock with an in-memory TCP network (module docstring)."""

    def __init__(self, *, start_s: float = START_S, latency_s: float = LATENCY_S) -> None:
        super().__init__()
        if latency_s <= 0:
            raise ValueError("the network's latency must be positive (polls must take time)")
        self._now = float(start_s)
        self.latency_s = latency_s
        self._threads = 0  # run_in_executor jobs not finished yet
        self.network = MemoryNetwork(self)
        real: selectors.BaseSelector = self._selector  # type: ignore[attr-defined]
        self._real_select: Callable[[float | None], list[_Event]] = real.select
        real.select = self._select  # type: ignore[method-assign,assignment]

    # ---------------------------------------------------------------- the clock

    def time(self) -> float:
        return self._now

    def advance(self, seconds: float) -> None:
        """Move the clock forward by hand (a test that wants time to pass with nothing
        scheduled); timers due meanwhile run at the next loop iteration."""
        if seconds < 0:
            raise ValueError("the clock never goes back")
        self._now += seconds

    def _select(self, timeout: float | None) -> list[_Event]:
        ready = self._real_select(0)
        if ready or timeout == 0:
            return ready
        if self._threads:
            # A thread's result comes through the self-pipe: wait for it in real time.
            return self._real_select(None)
        if self._scheduled:  # type: ignore[attr-defined]
            when = self._scheduled[0]._when  # type: ignore[attr-defined]
            self._now = max(self._now, when)
            return []
        # Nothing scheduled, nothing ready: only the outside world can wake the loop.
        return self._real_select(timeout)

    def run_in_executor(  # type: ignore[override]
        self, executor: Any, func: Callable[..., _T], *args: Any
    ) -> asyncio.Future[_T]:
        fut = super().run_in_executor(executor, func, *args)
        self._threads += 1

        def finished(_: object) -> None:
            self._threads -= 1

        fut.add_done_callback(finished)
        return fut

    # ---------------------------------------------------------------- the network

    async def create_connection(  # type: ignore[override]
        self,
        protocol_factory: Callable[[], asyncio.BaseProtocol],
        host: str | None = None,
        port: int | None = None,
        **_: Any,
    ) -> tuple[asyncio.Transport, asyncio.BaseProtocol]:
        return self.network.connect(protocol_factory, host or "127.0.0.1", int(port or 0))

    async def create_server(  # type: ignore[override]
        self,
        protocol_factory: Callable[[], asyncio.BaseProtocol],
        host: Any = None,
        port: int | None = None,
        **_: Any,
    ) -> MemoryServer:
        return self.network.listen(protocol_factory, str(host or "0.0.0.0"), int(port or 0))

    async def subprocess_exec(self, *args: Any, **kwargs: Any) -> Any:
        raise RuntimeError(
            "a subprocess runs on real time: this test is on the virtual clock (mark it realtime)"
        )

    subprocess_shell = subprocess_exec


class _FakeSocket:
    """What code asks of a server's socket: its address."""

    def __init__(self, host: str, port: int) -> None:
        self._addr = (host, port)
        self.family = socket.AF_INET

    def getsockname(self) -> tuple[str, int]:
        return self._addr


class MemoryServer(asyncio.AbstractServer):
    """A listening port on the in-memory network."""

    def __init__(
        self,
        network: MemoryNetwork,
        factory: Callable[[], asyncio.BaseProtocol],
        host: str,
        port: int,
    ) -> None:
        self._network = network
        self._factory = factory
        self._serving = True
        self._closed = asyncio.Event()
        self.port = port
        self.sockets = (_FakeSocket(host, port),)

    def close(self) -> None:
        if self._serving:
            self._serving = False
            self._network.unbind(self.port, self)
            self._closed.set()

    async def wait_closed(self) -> None:
        await self._closed.wait()

    def is_serving(self) -> bool:
        return self._serving

    def get_loop(self) -> asyncio.AbstractEventLoop:
        return self._network.loop

    async def start_serving(self) -> None:
        return None

    async def serve_forever(self) -> None:
        await self._closed.wait()

    async def __aenter__(self) -> MemoryServer:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()
        await self.wait_closed()


class MemoryNetwork:
    """Ports, listeners and pipes of one loop's virtual host."""

    def __init__(self, loop: VirtualLoop) -> None:
        self.loop = loop
        self._servers: dict[int, MemoryServer] = {}
        self._ephemeral = itertools.count(EPHEMERAL_FIRST)
        self.connections = 0

    def _free_port(self) -> int:
        for port in self._ephemeral:
            if port not in self._servers:
                return port
        raise AssertionError("unreachable")  # pragma: no cover

    def listen(
        self, factory: Callable[[], asyncio.BaseProtocol], host: str, port: int
    ) -> MemoryServer:
        if port == 0:
            port = self._free_port()
        elif port in self._servers:
            raise OSError(
                errno.EADDRINUSE,
                f"[Errno {errno.EADDRINUSE}] address already in use: ({host!r}, {port})",
            )
        server = MemoryServer(self, factory, host, port)
        self._servers[port] = server
        return server

    def unbind(self, port: int, server: MemoryServer) -> None:
        if self._servers.get(port) is server:
            del self._servers[port]

    def connect(
        self, factory: Callable[[], asyncio.BaseProtocol], host: str, port: int
    ) -> tuple[asyncio.Transport, asyncio.BaseProtocol]:
        server = self._servers.get(port)
        if server is None or not server.is_serving():
            raise ConnectionRefusedError(
                errno.ECONNREFUSED, f"Connect call failed ({host!r}, {port})"
            )
        self.connections += 1
        client_port = next(self._ephemeral)  # the counter's ports are never a listener's
        client_proto = factory()
        server_proto = server._factory()
        client = MemoryTransport(self.loop, client_proto, ("127.0.0.1", client_port), (host, port))
        served = MemoryTransport(self.loop, server_proto, (host, port), ("127.0.0.1", client_port))
        client.peer, served.peer = served, client
        server_proto.connection_made(served)
        client_proto.connection_made(client)
        return client, client_proto


def _size(deliver: Callable[[], None]) -> int:
    """The bytes a delivery carries (a piece of data), 0 for an end of stream or a loss."""
    if isinstance(deliver, functools.partial) and deliver.args:
        return len(deliver.args[0])
    return 0


class MemoryTransport(asyncio.Transport):
    """One end of an in-memory TCP connection."""

    def __init__(
        self,
        loop: VirtualLoop,
        protocol: asyncio.BaseProtocol,
        local: tuple[str, int],
        remote: tuple[str, int],
    ) -> None:
        super().__init__()
        self._loop = loop
        self._protocol = protocol
        self._local = local
        self._remote = remote
        self.peer: MemoryTransport | None = None
        self._closing = False  # close() or abort() called on this end
        self._lost = False  # connection_lost delivered to this end's protocol
        self._paused = False  # reading paused by the protocol (StreamReader's limit)
        self._held: list[Callable[[], None]] = []  # deliveries held while paused
        self._held_bytes = 0  # of them, the bytes of data: what the peer sees as unsent
        self._outbox: collections.deque[tuple[float, Callable[[], None]]] = (
            collections.deque()
        )  # (when it arrives, what arrives), in the order sent

    # ---------------------------------------------------------------- sending

    def _send(self, deliver: Callable[[], None]) -> None:
        """Deliver to the peer one latency from now, after everything sent before. One
        timer at a time per direction: asyncio's timers due at the same instant run in
        no defined order, and a stream's bytes must keep theirs."""
        loop = self._loop
        due = max(self._outbox[-1][0] if self._outbox else 0.0, loop.time() + loop.latency_s)
        self._outbox.append((due, deliver))
        if len(self._outbox) == 1:
            loop.call_at(due, self._flush)

    def _flush(self) -> None:
        now = self._loop.time()
        box = self._outbox
        while box and box[0][0] <= now:
            _, deliver = box.popleft()
            peer = self.peer
            if peer is not None:
                peer._arrive(deliver)
        if box:
            self._loop.call_at(box[0][0], self._flush)

    def write(self, data: bytes | bytearray | memoryview) -> None:
        if self._closing or not data:
            return
        peer = self.peer
        if peer is None:
            return
        whole = bytes(data)
        for at in range(0, len(whole), SEGMENT_BYTES):
            chunk = whole[at : at + SEGMENT_BYTES]
            self._send(functools.partial(peer._data, chunk))

    def writelines(self, list_of_data: Any) -> None:
        self.write(b"".join(list_of_data))

    def write_eof(self) -> None:
        peer = self.peer
        if peer is not None and not self._closing:
            self._send(peer._eof)

    def can_write_eof(self) -> bool:
        return True

    def close(self) -> None:
        if self._closing:
            return
        self._closing = True
        peer = self.peer
        if peer is not None:
            self._send(peer._eof)
            self._send(lambda: peer._lose(None))
        self._loop.call_soon(self._lose, None)

    def abort(self) -> None:
        """As asyncio's abort on a TCP socket: closed at once, unsent data lost, and the
        kernel sends a FIN
        (the peer reads to the end of stream), or a reset where data this end received
        was still unread (the peer's read fails)."""
        if self._closing:
            return
        unread = bool(self._held)
        self._closing = True
        peer = self.peer
        if peer is not None:
            # what the peer's protocol has not taken (it paused reading) was still in this
            # end's write buffer, and abort loses it ("buffered data will be lost": the
            # asyncio docs, BaseTransport.abort)
            peer._held.clear()
            peer._held_bytes = 0
            if unread:
                reset = ConnectionResetError(errno.ECONNRESET, "Connection reset by peer")
                self._send(lambda: peer._lose(reset))
            else:
                self._send(peer._eof)
                self._send(lambda: peer._lose(None))
        self._loop.call_soon(self._lose, None)

    def is_closing(self) -> bool:
        return self._closing

    def get_write_buffer_size(self) -> int:
        """Bytes written that the peer's protocol has not taken (it paused reading): what
        a socket's send buffer and the peer's window hold while the peer does not read."""
        peer = self.peer
        return peer._held_bytes if peer is not None and not peer._lost else 0

    def get_write_buffer_limits(self) -> tuple[int, int]:
        return (0, 0)

    def set_write_buffer_limits(self, high: int | None = None, low: int | None = None) -> None:
        return None

    # ---------------------------------------------------------------- receiving

    def _arrive(self, deliver: Callable[[], None]) -> None:
        if self._lost:
            return
        if self._paused:
            self._held.append(deliver)
            self._held_bytes += _size(deliver)
        else:
            deliver()

    def _data(self, chunk: bytes) -> None:
        if not self._closing:
            self._protocol.data_received(chunk)  # type: ignore[attr-defined]

    def _eof(self) -> None:
        if self._closing:
            return
        keep_open = self._protocol.eof_received()  # type: ignore[attr-defined]
        if not keep_open:
            self.close()

    def _lose(self, exc: Exception | None) -> None:
        if self._lost:
            return
        self._lost = True
        self._closing = True
        self._held.clear()
        self._held_bytes = 0
        self._protocol.connection_lost(exc)

    def pause_reading(self) -> None:
        self._paused = True

    def resume_reading(self) -> None:
        if not self._paused:
            return
        self._paused = False
        held, self._held = self._held, []
        self._held_bytes = 0
        for deliver in held:
            if self._paused:
                self._held.append(deliver)
                self._held_bytes += _size(deliver)
            else:
                deliver()

    def is_reading(self) -> bool:
        return not self._paused and not self._closing

    # ---------------------------------------------------------------- the rest

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        if name == "peername":
            return self._remote
        if name == "sockname":
            return self._local
        return default

    def set_protocol(self, protocol: asyncio.BaseProtocol) -> None:
        self._protocol = protocol

    def get_protocol(self) -> asyncio.BaseProtocol:
        return self._protocol


def new_loop() -> VirtualLoop:
    """A loop factory (asyncio.Runner(loop_factory=...), pytest-asyncio's hook)."""
    return VirtualLoop()


def run(main: Any) -> Any:
    """asyncio.run on the virtual clock."""
    with asyncio.Runner(loop_factory=new_loop) as runner:
        return runner.run(main)


__all__ = [
    "LATENCY_S",
    "START_S",
    "MemoryNetwork",
    "MemoryServer",
    "MemoryTransport",
    "VirtualLoop",
    "new_loop",
    "run",
]
