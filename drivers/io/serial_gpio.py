"""The `serial-gpio` backend: USB/serial GPIO modules with the Numato-style ASCII commands.

The module echoes each command, then answers and prompts with ``>``:

    gpio set 3\\r        ->  gpio set 3\\n\\r>
    gpio read 3\\r       ->  gpio read 3\\n\\r1\\n\\r>
    gpio readall\\r      ->  gpio readall\\n\\r00ff\\n\\r>     (hex, pin 0 = bit 0)
    gpio writeall 05\\r  ->  gpio writeall 05\\n\\r>

A group of several pins is read with ``readall`` and written with ``writeall`` (one
request each); a module without them (``has_all = False``) serves single pins only, so the
I/O map's check refuses to put both go lines on it. At open, the output pins are set as
outputs (``gpio iodir``, 1 = input) and as the only pins ``writeall`` touches
(``gpio iomask``). The port is non-blocking and read by the event loop (add_reader).

The ASCII protocol carries no transaction ids. After a timeout the port is reopened and
resynchronised before the next command: ``ver`` is sent and everything before its echo is
discarded (the module answers commands in order, so a late answer to an old command comes
before it). So a late answer is never taken for a newer command's.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
from collections.abc import Mapping, Sequence

import serial

from drivers.errors import IoRefused, IoTimeout, IoUnavailable
from drivers.io.base import IoBackend, IoState

PROMPT = b">"
OPEN_TIMEOUT = 1.0  # s for the set-up commands after opening the port
_HEX = re.compile(rb"\A[0-9a-fA-F]+\Z")


class SerialGpioIo(IoBackend):
    name = "serial-gpio"

    @classmethod
    def config_problems(
        cls, params: Mapping[str, object], gos: Sequence[int], dones: Sequence[int]
    ) -> list[tuple[str, str]]:
        out = []
        shared = sorted(set(gos) & set(dones))
        if shared:
            # A GPIO pin is one line: as an output it reads back its own level, which the
            # engine would take for a robot's done.
            out.append(
                ("robot.io", f"on a GPIO module go and done need distinct pins, both use {shared}")
            )
        if len(gos) > 1 and params.get("has_all") is False:
            out.append(("has_all", "several go lines in one request need a module with writeall"))
        return out

    def __init__(
        self,
        device: str,
        baudrate: int = 19_200,
        pins: int = 8,
        outputs: Sequence[int] = (),
        has_all: bool = True,
    ) -> None:
        super().__init__()
        if pins not in (8, 16, 32, 64):
            raise ValueError(f"pins {pins}: a module has 8, 16, 32 or 64")
        bad = [p for p in outputs if not 0 <= p < pins]
        if bad:
            raise ValueError(f"output pins {bad} outside 0..{pins - 1}")
        self.device, self.baudrate, self.pins = device, baudrate, pins
        self.outputs = tuple(outputs)
        self.has_all = has_all
        self._port: serial.Serial | None = None
        self._rx = bytearray()
        self._waiter: asyncio.Future[bytes] | None = None
        self._lock = asyncio.Lock()
        self._image = 0  # last value written to the outputs, for writeall

    async def open(self) -> None:
        async with self._lock:
            await self._open_port(OPEN_TIMEOUT)

    async def _open_port(self, timeout: float) -> None:
        """Open the port, read it from the event loop, resynchronise (the lock is held)."""
        self.state = IoState.CONNECTING
        try:
            port = serial.Serial(self.device, self.baudrate, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError) as exc:
            self.state = IoState.DOWN
            raise self.failed(
                IoUnavailable(self.name, f"cannot open {self.device}: {exc}")
            ) from None
        self._port = port
        self._rx.clear()
        asyncio.get_running_loop().add_reader(port.fileno(), self._on_readable)
        self.state = IoState.READY
        await self._setup(timeout)

    async def _setup(self, timeout: float) -> None:
        """Resynchronise, then set the pins' directions (the lock is held)."""
        await self._exchange("ver", timeout, resync=True)
        if self.has_all:
            mask = sum(1 << p for p in self.outputs)
            inputs = ((1 << self.pins) - 1) & ~mask
            await self._exchange(f"gpio iomask {self._hex(mask)}", timeout)
            await self._exchange(f"gpio iodir {self._hex(inputs)}", timeout)

    async def close(self) -> None:
        self._drop()
        self.state = IoState.CLOSED

    def _drop(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(port.fileno())
            port.close()
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_exception(IoUnavailable(self.name, "port closed"))
        self.state = IoState.DOWN

    def _hex(self, value: int) -> str:
        return f"{value:0{self.pins // 4}x}"

    def _on_readable(self) -> None:
        port = self._port
        if port is None:
            return
        try:
            data = port.read(4096)
        except (serial.SerialException, OSError):
            self._drop()
            return
        self._rx += data
        self._deliver()

    def _deliver(self) -> None:
        waiter = self._waiter
        if waiter is not None and not waiter.done() and PROMPT in self._rx:
            idx = self._rx.index(PROMPT)
            reply = bytes(self._rx[:idx])
            del self._rx[: idx + 1]
            waiter.set_result(reply)

    async def _command(self, text: str, timeout: float) -> str:
        """Send one command; return the answer between the echo and the prompt."""
        async with self._lock:
            async with asyncio.timeout(timeout):
                if self._port is None:
                    if self.state is IoState.CLOSED:
                        raise IoUnavailable(self.name, "not open")
                    await self._open_port(timeout)
            return await self._exchange(text, timeout)

    async def _exchange(self, text: str, timeout: float, resync: bool = False) -> str:
        port = self._port
        if port is None:
            raise IoUnavailable(self.name, "port closed")
        if not resync:
            self._rx.clear()
        self._waiter = asyncio.get_running_loop().create_future()
        try:
            port.write(text.encode("ascii") + b"\r")
            async with asyncio.timeout(timeout):
                while True:
                    self._deliver()
                    reply = await self._waiter
                    lines = _lines(reply)
                    if lines and lines[0] == text:
                        break
                    if not resync:
                        raise IoRefused(self.name, f"{text!r}: unexpected answer {reply!r}")
                    self._waiter = asyncio.get_running_loop().create_future()  # stale: skip
        except TimeoutError:
            self._drop()  # a late answer must not be read as the next one's
            raise self.failed(
                IoTimeout(
                    self.name, f"{text!r}: no answer from {self.device} in {timeout * 1000:g} ms"
                )
            ) from None
        except (serial.SerialException, OSError) as exc:
            self._drop()
            raise self.failed(IoUnavailable(self.name, f"{text!r}: {exc}")) from None
        finally:
            self._waiter = None
        return lines[1] if len(lines) > 1 else ""

    async def read_inputs(self, first: int, count: int, timeout: float) -> tuple[bool, ...]:
        self._check(first, count)
        if count == 1 and not self.has_all:
            answer = await self._command(f"gpio read {first}", timeout)
            if answer not in ("0", "1"):
                raise IoRefused(self.name, f"gpio read {first}: answer {answer!r}")
            return (answer == "1",)
        self._need_all(count)
        answer = await self._command("gpio readall", timeout)
        if not _HEX.match(answer.encode()):
            raise IoRefused(self.name, f"gpio readall: answer {answer!r}")
        value = int(answer, 16)
        return tuple(bool(value >> (first + i) & 1) for i in range(count))

    async def read_outputs(self, first: int, count: int, timeout: float) -> tuple[bool, ...]:
        # A pin set as an output reads back its own level (the reason go and done need
        # distinct pins): the same commands as for inputs.
        return await self.read_inputs(first, count, timeout)

    async def write_outputs(self, first: int, values: Sequence[bool], timeout: float) -> None:
        self._check(first, len(values))
        if len(values) == 1 and not self.has_all:
            await self._command(f"gpio {'set' if values[0] else 'clear'} {first}", timeout)
            return
        self._need_all(len(values))
        image = self._image
        for i, v in enumerate(values):
            bit = 1 << (first + i)
            image = image | bit if v else image & ~bit
        await self._command(f"gpio writeall {self._hex(image)}", timeout)
        self._image = image

    def _check(self, first: int, count: int) -> None:
        if first < 0 or count < 1 or first + count > self.pins:
            raise IoRefused(
                self.name, f"pins {first}..{first + count - 1} outside 0..{self.pins - 1}"
            )

    def _need_all(self, count: int) -> None:
        if not self.has_all:
            raise IoRefused(self.name, f"{count} pins in one request need readall/writeall")


def _lines(reply: bytes) -> list[str]:
    text = reply.replace(b"\r", b"\n").decode("ascii", "replace")
    return [ln.strip() for ln in text.split("\n") if ln.strip()]
