"""Modbus over TCP or RTU through pymodbus: the only module that calls the pymodbus client.

pymodbus 3.16's defaults are overridden because their behaviour is wrong for a handshake
line: ``timeout=3`` with ``retries=3`` blocks 12 s on a dead module and resends writes;
``reconnect_delay`` starts a background reconnect loop that competes with ours. Here:

- retries=0: pymodbus never resends, so a write is never silently repeated;
- reconnect_delay=0: no background reconnect (pymodbus 3.16.1 transport.py starts one
  only when it is non-zero); this class reopens the link itself, with bounded backoff;
- each call has its own deadline (asyncio.timeout) covering reconnect and request; the
  client's own timeout is only a backstop longer than any call's deadline;
- after a timeout the link is dropped: the answer may still arrive, and pymodbus matches
  a response to whatever request is waiting (on RTU frames carry no transaction id), so
  a late answer could be taken for a newer request. A fresh TCP connection cannot
  receive it. A serial line is the same wire after a reopen, so an RTU link first stays
  quiet for RTU_QUIET_S (pymodbus drops frames that arrive with no request waiting), and
  every answer must have the shape of its request (function, address, count). A later
  stray answer of the same shape would carry older levels, never newer ones: for the
  level-based handshake that delays a segment, it cannot release one early;
- a link lost while a request is in flight fails that request at once (pymodbus would
  leave it waiting until its deadline).
"""

from __future__ import annotations

import abc
import asyncio
import logging
from collections.abc import Mapping, Sequence
from typing import Any

from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException
from pymodbus.framer import FramerType
from pymodbus.pdu.bit_message import (
    ReadCoilsResponse,
    ReadDiscreteInputsResponse,
    WriteMultipleCoilsResponse,
)

from drivers.errors import IoRefused, IoTimeout, IoUnavailable
from drivers.io.base import IoBackend, IoState

# pymodbus logs a line per failed request at ERROR; the backend raises instead.
logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

# The client's own timeout: only a backstop; every call's deadline is shorter.
BACKSTOP_TIMEOUT = 30.0
BACKOFF_INITIAL = 0.05  # s after the first failure: a replugged module is found quickly
BACKOFF_MAX = 2.0  # s: bounded, so a dead module costs one attempt per 2 s at most
# After a timeout on a serial line: silence long enough for a late answer to arrive and
# be dropped (a module answers within a few ms; RTU frames take < 3 ms at 115200 baud).
RTU_QUIET_S = 0.05

Client = AsyncModbusTcpClient | AsyncModbusSerialClient


class ModbusIo(IoBackend):
    """Outputs are coils (FC 15, write multiple coils), inputs are discrete inputs (FC 2)."""

    def __init__(self, device_id: int = 1) -> None:
        super().__init__()
        if not 0 <= device_id <= 247:
            raise ValueError(f"device_id {device_id} outside 0..247")
        self.device_id = device_id
        self._client: Client | None = None
        self._backoff = BACKOFF_INITIAL
        self._next_attempt = 0.0
        self._opened = False
        self._timed_out = False  # the last call timed out: a late answer may be on its way
        self._caller: asyncio.Task[Any] | None = None  # the task awaiting a request now
        self._lost = False
        self.reconnects = 0

    quiet_after_timeout: float = 0.0  # s of silence before reusing the line after a timeout

    def _on_trace_connect(self, up: bool) -> None:
        """pymodbus reports the link going down: fail the request in flight now."""
        if not up and self._caller is not None and not self._lost:
            # Cancel the waiting task itself (as asyncio.timeout does): no extra task
            # per request. _call turns this cancellation into IoUnavailable.
            self._lost = True
            self._caller.cancel()

    @abc.abstractmethod
    def _make_client(self) -> Client: ...

    @abc.abstractmethod
    def describe(self) -> str: ...

    async def open(self) -> None:
        self._opened = True
        await self._connect(BACKSTOP_TIMEOUT)

    async def close(self) -> None:
        self._opened = False
        self._drop()
        self.state = IoState.CLOSED

    def _drop(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            client.close()
        if self._opened:
            self.state = IoState.DOWN

    async def _connect(self, timeout: float) -> Client:
        loop = asyncio.get_running_loop()
        self.state = IoState.CONNECTING
        client = self._make_client()
        try:
            async with asyncio.timeout(timeout):
                ok = await client.connect()
        except TimeoutError:
            ok = False
        if not ok:
            client.close()
            self.state = IoState.DOWN
            self._next_attempt = loop.time() + self._backoff
            wait, self._backoff = self._backoff, min(self._backoff * 2, BACKOFF_MAX)
            raise self.failed(
                IoUnavailable(
                    self.name, f"cannot connect to {self.describe()} (next try in {wait:g} s)"
                )
            )
        self._client = client
        self._backoff = BACKOFF_INITIAL
        self.state = IoState.READY
        return client

    async def _ready_client(self, timeout: float) -> Client:
        if not self._opened:
            raise IoUnavailable(self.name, "not open")
        if self._client is not None and self._client.connected:
            return self._client
        self._drop()
        if asyncio.get_running_loop().time() < self._next_attempt:
            raise IoUnavailable(self.name, f"{self.describe()} is down (backing off)")
        self.reconnects += 1
        client = await self._connect(timeout)
        if self._timed_out and self.quiet_after_timeout > 0:
            await asyncio.sleep(self.quiet_after_timeout)  # the quiet period itself
        self._timed_out = False
        return client

    async def _call(self, what: str, timeout: float, method: str, *args: Any, **kw: Any) -> Any:
        self._lost = False
        caller = asyncio.current_task()
        pending = caller.cancelling() if caller is not None else 0
        try:
            async with asyncio.timeout(timeout):
                client = await self._ready_client(timeout)
                self._caller = caller
                try:
                    reply = await getattr(client, method)(*args, device_id=self.device_id, **kw)
                finally:
                    self._caller = None
            if caller is not None and caller.cancelling() > pending:
                # Our caller was cancelled just as the answer arrived, and pymodbus's
                # asyncio.wait_for swallowed the cancellation (Python 3.11, gh-86296; fixed
                # in 3.12): deliver it, or a cancelled run step would go on polling.
                raise asyncio.CancelledError
        except asyncio.CancelledError:
            if not self._lost or caller is None:
                raise  # our caller is being cancelled
            caller.uncancel()
            self._drop()
            raise self.failed(
                IoUnavailable(self.name, f"{what}: link to {self.describe()} lost")
            ) from None
        except TimeoutError:
            self._timed_out = True
            self._drop()
            raise self.failed(
                IoTimeout(
                    self.name, f"{what}: no answer from {self.describe()} in {timeout * 1000:g} ms"
                )
            ) from None
        except ModbusException as exc:
            self._drop()
            raise self.failed(IoUnavailable(self.name, f"{what}: {exc}")) from None
        if reply.isError():
            raise IoRefused(
                self.name, f"{what}: Modbus exception {getattr(reply, 'exception_code', '?')}"
            )
        return reply

    async def read_inputs(self, first: int, count: int, timeout: float) -> tuple[bool, ...]:
        what = f"read inputs {first}..{first + count - 1}"
        return await self._read_bits(
            what, "read_discrete_inputs", ReadDiscreteInputsResponse, first, count, timeout
        )

    async def read_outputs(self, first: int, count: int, timeout: float) -> tuple[bool, ...]:
        what = f"read outputs {first}..{first + count - 1}"
        return await self._read_bits(what, "read_coils", ReadCoilsResponse, first, count, timeout)

    async def _read_bits(
        self,
        what: str,
        method: str,
        answer: type[ReadCoilsResponse] | type[ReadDiscreteInputsResponse],
        first: int,
        count: int,
        timeout: float,
    ) -> tuple[bool, ...]:
        reply = await self._call(what, timeout, method, first, count=count)
        # The answer must be an answer to this kind of request, holding every bit asked for.
        if not isinstance(reply, answer) or len(reply.bits) < count:
            self._drop()
            raise IoRefused(
                self.name, f"{what}: answer of another request ({type(reply).__name__})"
            )
        return tuple(bool(b) for b in reply.bits[:count])

    async def write_outputs(self, first: int, values: Sequence[bool], timeout: float) -> None:
        what = f"write outputs {first}..{first + len(values) - 1}"
        reply = await self._call(what, timeout, "write_coils", first, list(values))
        if (
            not isinstance(reply, WriteMultipleCoilsResponse)
            or reply.address != first
            or reply.count != len(values)
        ):
            self._drop()
            raise IoRefused(
                self.name, f"{what}: answer of another request ({type(reply).__name__})"
            )


class ModbusTcpBase(ModbusIo):
    name = "modbus-tcp"

    def __init__(self, host: str, port: int = 502, device_id: int = 1) -> None:
        super().__init__(device_id)
        self.host, self.port = host, port

    @classmethod
    def config_problems(
        cls, params: Mapping[str, object], gos: Sequence[int], dones: Sequence[int]
    ) -> list[tuple[str, str]]:
        port = params.get("port", 502)
        if isinstance(port, int) and not 1 <= port <= 65535:
            return [("port", f"must be within 1..65535, got {port}")]
        return []

    def describe(self) -> str:
        return f"{self.host}:{self.port} unit {self.device_id}"

    def _make_client(self) -> Client:
        return AsyncModbusTcpClient(
            self.host,
            port=self.port,
            framer=FramerType.SOCKET,
            timeout=BACKSTOP_TIMEOUT,
            retries=0,
            reconnect_delay=0,
            reconnect_delay_max=0,
            trace_connect=self._on_trace_connect,
        )


class ModbusRtuBase(ModbusIo):
    name = "modbus-rtu"
    quiet_after_timeout = RTU_QUIET_S

    def __init__(
        self,
        device: str,
        baudrate: int = 115_200,
        parity: str = "N",
        stopbits: int = 1,
        bytesize: int = 8,
        device_id: int = 1,
    ) -> None:
        super().__init__(device_id)
        if parity not in ("N", "E", "O"):
            raise ValueError(f"parity {parity!r}: N, E or O")
        self.device, self.baudrate, self.parity = device, baudrate, parity
        self.stopbits, self.bytesize = stopbits, bytesize

    def describe(self) -> str:
        return f"{self.device} unit {self.device_id}"

    def _make_client(self) -> Client:
        return AsyncModbusSerialClient(
            self.device,
            framer=FramerType.RTU,
            baudrate=self.baudrate,
            parity=self.parity,
            stopbits=self.stopbits,
            bytesize=self.bytesize,
            timeout=BACKSTOP_TIMEOUT,
            retries=0,
            reconnect_delay=0,
            reconnect_delay_max=0,
            trace_connect=self._on_trace_connect,
        )
