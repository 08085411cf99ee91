"""The simulated I/O module as a Numato-style USB/serial GPIO module on a pty.

Commands end with CR; the module echoes the command, answers, and prompts with ``>``
(see drivers/io/serial_gpio.py). Pin n drives module output n when it is an output
(``gpio iodir`` bit clear) and reads module input n when it is an input.
"""

from __future__ import annotations

import asyncio
import contextlib

from sim_controller.iomodule import SimIoModule
from sim_controller.ptys import Pty, PtyReader


class GpioModuleServer:
    def __init__(self, module: SimIoModule, pins: int = 8, has_all: bool = True) -> None:
        self.module = module
        self.pins = pins
        self.has_all = has_all
        self.iodir = (1 << pins) - 1  # 1 = input; every pin starts as an input
        self.iomask = (1 << pins) - 1
        self._pty: Pty | None = None
        self._reader: PtyReader | None = None
        self._rx = bytearray()
        self._queue: asyncio.Queue[str] = asyncio.Queue()
        self._task: asyncio.Task[None] | None = None

    @property
    def device(self) -> str:
        assert self._pty is not None, "start() first"
        return self._pty.path

    async def start(self) -> None:
        self._pty = Pty()
        self._reader = PtyReader(self._pty, self._on_data)
        self._task = asyncio.create_task(self._serve(), name="gpio-module")

    async def close(self) -> None:
        self.module.set_silent(False)
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._reader is not None:
            self._reader.close()
        if self._pty is not None:
            self._pty.close()

    def _on_data(self, data: bytes) -> None:
        self._rx += data
        while b"\r" in self._rx:
            idx = self._rx.index(b"\r")
            line = bytes(self._rx[:idx]).strip(b"\n ")
            del self._rx[: idx + 1]
            self._queue.put_nowait(line.decode("ascii", "replace"))

    async def _serve(self) -> None:
        while True:
            command = await self._queue.get()
            await self.module.gate()
            answer = self._execute(command)
            out = command + "\n\r" + (answer + "\n\r" if answer else "") + ">"
            assert self._pty is not None
            self._pty.write(out.encode("ascii"))

    def _hex(self, value: int) -> str:
        return f"{value:0{self.pins // 4}x}"

    def _execute(self, command: str) -> str:
        words = command.split()
        mod = self.module
        if words == ["ver"]:
            return "00000008"
        if len(words) < 2 or words[0] != "gpio":
            return "Unknown command"
        verb, args = words[1], words[2:]
        try:
            if verb in ("set", "clear", "read") and len(args) == 1:
                pin = int(args[0])
                if not 0 <= pin < self.pins:
                    return "Invalid pin"
                if verb == "read":
                    level = (
                        mod.read_inputs(pin, 1)[0] if self.iodir >> pin & 1 else mod.outputs[pin]
                    )
                    return "1" if level else "0"
                self.iodir &= ~(1 << pin)  # writing a pin makes it an output
                mod.write_outputs(pin, [verb == "set"])
                return ""
            if self.has_all and verb == "readall" and not args:
                ins = mod.read_inputs(0, self.pins)
                value = sum(
                    1 << p
                    for p in range(self.pins)
                    if (ins[p] if self.iodir >> p & 1 else mod.outputs[p])
                )
                return self._hex(value)
            if self.has_all and verb in ("writeall", "iodir", "iomask") and len(args) == 1:
                value = int(args[0], 16)
                if verb == "iodir":
                    self.iodir = value
                elif verb == "iomask":
                    self.iomask = value
                else:  # one module update for every writable pin, as the hardware does
                    writable = self.iomask & ~self.iodir
                    levels = [
                        bool(value >> p & 1) if writable >> p & 1 else mod.outputs[p]
                        for p in range(self.pins)
                    ]
                    mod.write_outputs(0, levels)
                return ""
        except ValueError:
            return "Invalid value"
        return "Unknown command"
