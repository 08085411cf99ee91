"""A simulated SmartController on the network: the TCP server task of the V+ programs.

One client at a time (V+ ``/CLIENTS 1``): a second connection is told CLOSING and closed,
so a half-open old session keeps the robot until its read timeout stops it. The read
timeout comes from HELLO; before HELLO a connection gets PRE_HELLO_TIMEOUT.

Fault hooks for tests: drop_connection, set_silent, set_reply_delay, tap_outgoing, inject_raw,
set_estop,
stall_next_segment, misreport_pose.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import Callable

import structlog

from protocol import messages as m
from protocol.connection import Connection, SessionState
from protocol.errors import ProtocolError
from protocol.messages import ErrorCode, Message, Role
from sim_controller.arm import SimArm
from sim_controller.python.program import ControllerProgram
from sim_controller.signals import SignalBus
from sim_controller.spec import SimControllerSpec
from sim_controller.waiting import Waiters

log = structlog.get_logger("sim.controller")

# A connection that never says HELLO is dropped after this long, so that a port scanner
# or a stuck client cannot hold the controller's only session slot.
PRE_HELLO_TIMEOUT = 10.0
READ_CHUNK = 4096
# How long close() lets a reset session finish before cancelling it.
CLOSE_TIMEOUT = 2.0


class PythonController:
    """The Python reference model of the V+ programs behind a TCP server."""

    implementation = "python"

    def __init__(self, spec: SimControllerSpec) -> None:
        self.spec = spec
        self._loop = asyncio.get_running_loop()
        boot = self._loop.time()
        self.signals = SignalBus()
        self.arm = SimArm(spec.arm, self._loop.time)
        self.program = ControllerProgram(spec.program, self.arm, self.signals, self._loop, boot)
        self.program.on_change = self._changed
        self._server: asyncio.Server | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._silent = asyncio.Event()
        self._speaking = asyncio.Event()
        self._speaking.set()
        self._reply_delay = 0.0
        self._out_tap: Callable[[bytes], bytes] | None = None
        self._waits = Waiters()
        self.sessions_served = 0
        self.lines_received = 0

    @property
    def name(self) -> str:
        return self.spec.program.robot

    @property
    def port(self) -> int:
        assert self._server is not None, "start() first"
        sock = self._server.sockets[0]
        return int(sock.getsockname()[1])

    @property
    def connected(self) -> bool:
        return self._writer is not None

    async def start(self) -> None:
        self._server = await asyncio.start_server(
            self._on_client, self.spec.host, self.spec.port, reuse_address=True
        )
        log.info("listening", robot=self.name, port=self.port)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        # End the session by resetting its socket, not by cancelling its task: the task
        # then finishes as on any lost link (and Python 3.11's start_server logs a
        # spurious error for a cancelled client task).
        self.set_silent(False)
        self.drop_connection()
        if self._tasks:
            _, stuck = await asyncio.wait(list(self._tasks), timeout=CLOSE_TIMEOUT)
            for task in stuck:  # pragma: no cover - a session that ignores its reset
                task.cancel()
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None
        self._waits.cancel()

    # ---------------------------------------------------------------- waiting (tests)

    def _changed(self) -> None:
        self._waits.changed()

    async def wait_until(self, pred: Callable[[], bool], timeout: float) -> None:
        """Return once ``pred()`` holds, re-checked whenever the controller changes."""
        await self._waits.wait_until(pred, timeout)

    # ---------------------------------------------------------------- fault hooks

    def drop_connection(self) -> None:
        """The link drops: the socket is reset, as when a cable is pulled and replugged."""
        writer = self._writer
        if writer is not None:
            writer.transport.abort()

    def set_silent(self, on: bool) -> None:
        """The network task hangs: it reads nothing and writes nothing (and so enforces no
        read timeout either); motion already commanded goes on."""
        if on:
            self._silent.set()
            self._speaking.clear()
        else:
            self._silent.clear()
            self._speaking.set()

    def tap_outgoing(self, tap: Callable[[bytes], bytes] | None) -> None:
        """Every line the controller sends passes ``tap`` first, which returns what leaves
        (b"": nothing); None removes it. A controller that answers but drops its DONEs."""
        self._out_tap = tap

    def set_reply_delay(self, seconds: float) -> None:
        """Every line the controller sends leaves this much later (a loaded controller)."""
        self._reply_delay = seconds

    def inject_raw(self, data: bytes) -> None:
        """Send bytes as they are (garbage, a partial line) to the connected client."""
        if self._writer is not None:
            self._writer.write(data)

    def set_estop(self, on: bool) -> None:
        self.program.set_estop(on)

    def misreport_pose(self, mm: float) -> None:
        """Every DONE from now on reports x ``mm`` away from where the arm stands."""
        self.program.misreport_mm = mm

    def stall_next_segment(self, seconds: float) -> None:
        """The next segment takes ``seconds`` longer (an obstructed or overloaded arm)."""
        self.program.stall = seconds

    def set_monitor_speed(self, percent: float) -> None:
        """The operator turns the pendant's monitor speed to ``percent``."""
        self.program.monitor_speed = min(max(percent, 1.0), 100.0)

    # ---------------------------------------------------------------- the session

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self._writer is not None:
            conn = Connection(Role.CONTROLLER)
            writer.write(
                conn.send(m.Closing(code=int(ErrorCode.BUSY), text="another session is open"))
            )
            with contextlib.suppress(ConnectionError):
                await writer.drain()
            writer.close()
            return
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        self._writer = writer
        self.sessions_served += 1
        try:
            await self._session(reader, writer)
        finally:
            self._tasks.discard(task)
            self._writer = None
            writer.transport.abort()
            self._changed()

    async def _session(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        conn = Connection(Role.CONTROLLER)
        timeout = PRE_HELLO_TIMEOUT
        program = self.program

        def send(msg: Message) -> None:
            if self._speaking.is_set():
                data = conn.send(msg)
                if self._out_tap is not None:
                    data = self._out_tap(data)
                    if not data:
                        return
                if self._reply_delay > 0:
                    self._loop.call_later(self._reply_delay, _write, writer, data)
                else:
                    _write(writer, data)

        program.session_opened(send)
        log.info("session opened", robot=self.name)
        heard = self._loop.time()  # the last whole line: bytes alone do not reset the timeout
        while True:
            try:
                left = max(0.0, heard + timeout - self._loop.time())
                async with asyncio.timeout(left):  # not wait_for: it can lose a cancel
                    data = await reader.read(READ_CHUNK)
            except TimeoutError:
                if self._silent.is_set():
                    await self._speaking.wait()  # a hung task notices nothing
                    continue
                log.warning("read timeout: stopping the arm", robot=self.name, timeout=timeout)
                send(
                    m.Closing(
                        code=int(ErrorCode.HEARTBEAT), text=f"nothing for {timeout * 1000:.0f} ms"
                    )
                )
                with contextlib.suppress(ConnectionError):
                    await writer.drain()
                program.session_lost(ErrorCode.HEARTBEAT)
                return
            except ConnectionError:
                data = b""
            if self._silent.is_set():
                await self._speaking.wait()  # bytes read while hung are lost with the task
                continue
            conn.receive_data(data)
            for event in conn.events():
                if isinstance(event, ProtocolError | Message):
                    heard = self._loop.time()
                if isinstance(event, ProtocolError):
                    self.lines_received += 1
                    log.warning("bad line", robot=self.name, error=str(event))
                    program.bad_line(event)
                    continue
                if not isinstance(event, Message):  # CLOSED
                    log.info("session closed by the peer", robot=self.name)
                    program.session_lost(ErrorCode.HEARTBEAT)
                    return
                self.lines_received += 1
                if isinstance(event, m.Hello):
                    if event.version != m.PROTOCOL_VERSION:
                        send(
                            m.Err(
                                seq=event.seq,
                                code=int(ErrorCode.VERSION),
                                text=f"version {event.version} not supported",
                            )
                        )
                        continue
                    timeout = event.timeout_ms / 1000.0
                elif conn.state in (SessionState.IDLE, SessionState.HELLO_SENT):
                    send(
                        m.Err(
                            seq=getattr(event, "seq", 0),
                            code=int(ErrorCode.NO_SESSION),
                            text="HELLO first",
                        )
                    )
                    continue
                program.handle(event, conn.last_line)
                if isinstance(event, m.Bye):
                    with contextlib.suppress(ConnectionError):
                        await writer.drain()
                    program.session_opened(lambda msg: None)
                    return


def _write(writer: asyncio.StreamWriter, data: bytes) -> None:
    if not writer.is_closing():
        writer.write(data)
