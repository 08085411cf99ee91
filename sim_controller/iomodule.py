"""The simulated digital I/O module and its wiring to the simulated controllers.

The cell PC owns the module; its outputs drive each controller's go input and each
controller's done output comes back on one of its inputs, as on the real cell. The module
itself is fast (it answers at once); the controllers sample and publish their I/O at their
own scan instants (python/program.py, vplus/hardware.py), so skew and latency have the
same causes as on hardware.

Transports serve this one state: Modbus TCP and RTU (modbus_server.py) and a Numato-style
serial GPIO module (gpio_server.py). Fault hooks act on every transport at once.
"""

from __future__ import annotations

import asyncio
import collections
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sim_controller.controllers import Controller

WRITE_LOG_KEPT = 256  # the writes a test can look back over (a few seconds of a run)


@dataclass(frozen=True)
class Wire:
    """One robot's lines: module outputs -> controller go inputs A (the release pulse) and
    B (the released unit's parity), controller done output -> module input."""

    robot: str
    go_outputs: tuple[int, int]
    done_input: int
    priv_output: int | None = None  # module output of the privilege line, if wired


class SimIoModule:
    def __init__(self, size: int = 16) -> None:
        self.size = size
        self.outputs = [False] * size
        self.inputs = [False] * size
        self._wires: list[tuple[Wire, Controller]] = []
        self._answering = asyncio.Event()
        self._answering.set()
        self.delay = 0.0  # s before each answer (a slow module)
        self.ack_delay = 0.0  # s between applying a write and answering it (a slow link)
        self.stuck: dict[int, bool] = {}  # input -> level it is stuck at
        self.input_lag: dict[int, float] = {}  # input -> s each change takes to show
        self.missed: dict[int, int] = {}  # input -> changes still to be missed
        self.requests = 0  # requests that reached the module (answered or held)
        self.writes = 0  # output writes applied
        # (loop time, every output's level after it) of the last writes applied
        self.write_log: collections.deque[tuple[float, tuple[bool, ...]]] = collections.deque(
            maxlen=WRITE_LOG_KEPT
        )
        self._request_waiters: list[tuple[int, asyncio.Future[None]]] = []

    def attach(
        self,
        controller: Controller,
        go_outputs: tuple[int, int],
        done_input: int,
        priv_output: int | None = None,
    ) -> None:
        wire = Wire(controller.name, go_outputs, done_input, priv_output)
        self._wires.append((wire, controller))
        spec = controller.spec.program

        def done_changed(n: int, level: bool) -> None:
            if n != spec.done_output:
                return
            if self.missed.get(done_input, 0) > 0:  # a change the module never shows
                self.missed[done_input] -= 1
                return
            lag = self.input_lag.get(done_input, 0.0)
            if lag > 0:  # a slow input filter: each change shows that much later
                asyncio.get_running_loop().call_later(lag, self._set_input, done_input, level)
            else:
                self.inputs[done_input] = level

        controller.signals.watch(done_changed)
        self.inputs[done_input] = controller.signals.sig(spec.done_output)
        for out, inp in zip(go_outputs, spec.go_inputs, strict=True):
            controller.signals.signal(inp, self.outputs[out])
        if priv_output is not None and spec.priv_input:
            controller.signals.signal(spec.priv_input, self.outputs[priv_output])

    # ---------------------------------------------------------------- the module's I/O

    async def gate(self) -> None:
        """Every request passes here first: a silent module never gets past it."""
        self.requests += 1
        for n, fut in list(self._request_waiters):
            if self.requests >= n and not fut.done():
                fut.set_result(None)
        await self._answering.wait()
        if self.delay > 0:
            await asyncio.sleep(self.delay)  # the injected latency itself

    def write_outputs(self, first: int, values: Sequence[bool]) -> None:
        self.writes += 1
        for i, v in enumerate(values):
            self.outputs[first + i] = bool(v)
        self.write_log.append((asyncio.get_running_loop().time(), tuple(self.outputs)))
        # The module answers the write at once; the controllers see the new levels just
        # after (at their next scan), never inside the module's request handling, as a
        # real module's answer does not wait for the controllers.
        asyncio.get_running_loop().call_soon(self._drive_controllers, first, len(values))

    def _drive_controllers(self, first: int, count: int) -> None:
        # Each line's change reaches its input in the order of the lines; a controller sees
        # both in the same instant (one module update).
        for wire, ctl in self._wires:
            pairs = list(zip(wire.go_outputs, ctl.spec.program.go_inputs, strict=True))
            if wire.priv_output is not None and ctl.spec.program.priv_input:
                pairs.append((wire.priv_output, ctl.spec.program.priv_input))
            for out, inp in pairs:
                if first <= out < first + count:
                    ctl.signals.signal(inp, self.outputs[out])

    def read_inputs(self, first: int, count: int) -> list[bool]:
        return [self.stuck.get(n, self.inputs[n]) for n in range(first, first + count)]

    async def wait_requests(self, n: int, timeout: float) -> None:
        """Return once the module has received its n-th request (for tests)."""
        if self.requests >= n:
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._request_waiters.append((n, fut))
        try:
            await asyncio.wait_for(fut, timeout)
        finally:
            self._request_waiters.remove((n, fut))

    # ---------------------------------------------------------------- fault hooks

    def set_silent(self, on: bool) -> None:
        """Accept connections and requests but never answer."""
        if on:
            self._answering.clear()
        else:
            self._answering.set()

    def _set_input(self, n: int, level: bool) -> None:
        self.inputs[n] = level

    def lag_input(self, n: int, seconds: float) -> None:
        """An input whose changes show ``seconds`` late (a module's input filter, a slow
        optocoupler): a healthy line that trails its controller's reports."""
        self.input_lag[n] = seconds

    def miss_changes(self, n: int, count: int) -> None:
        """The next ``count`` changes of input n never show (two flips inside one update
        of the module, as two segments done within one controller scan are)."""
        self.missed[n] = count

    def stick_input(self, n: int, level: bool | None) -> None:
        """An input stuck at a level (a broken wire or relay); None frees it."""
        if level is None:
            self.stuck.pop(n, None)
        else:
            self.stuck[n] = level
