"""The in-memory backend: a real backend whose module lives in this process.

A MemoryModule is a named image of outputs and inputs. Other code in the same process
(a dry run's simulated cell, a test) attaches to the module by name and reads the outputs
and drives the inputs; the backend reads and writes it like any other module, in one step
per call. With nothing attached, inputs keep whatever was last driven.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from typing import ClassVar

from drivers.errors import IoRefused, IoUnavailable
from drivers.io.base import IoBackend, IoState

Watcher = Callable[[int, bool], None]


class MemoryModule:
    _modules: ClassVar[dict[str, MemoryModule]] = {}

    def __init__(self, size: int = 32) -> None:
        self.outputs = [False] * size
        self.inputs = [False] * size
        self._output_watchers: list[Watcher] = []

    @classmethod
    def named(cls, name: str, size: int = 32) -> MemoryModule:
        """The module called ``name``, created on first use."""
        if name not in cls._modules:
            cls._modules[name] = cls(size)
        return cls._modules[name]

    @classmethod
    def forget(cls, name: str) -> None:
        cls._modules.pop(name, None)

    def watch_outputs(self, watcher: Watcher) -> Callable[[], None]:
        self._output_watchers.append(watcher)
        return lambda: self._output_watchers.remove(watcher)

    def set_outputs(self, first: int, values: Sequence[bool]) -> None:
        for i, v in enumerate(values):
            n = first + i
            if self.outputs[n] != v:
                self.outputs[n] = v
                for w in list(self._output_watchers):
                    w(n, v)


class MemoryIo(IoBackend):
    name = "memory"

    def __init__(self, module: str = "default", size: int = 32, round_trip_ms: float = 0.5) -> None:
        """``round_trip_ms``: how long each call takes, as a real module's request and
        answer do (the simulated module's on loopback: `cellsync bench io`). Not zero by
        default: a caller that polls back to back (the lockstep engine) would otherwise
        spin a core, and on a virtual clock never let time move."""
        super().__init__()
        if not 0 <= round_trip_ms <= 1000:
            raise ValueError(f"round_trip_ms {round_trip_ms} outside 0..1000")
        self.module_name = module
        self._size = size
        self._round_trip_s = round_trip_ms / 1000.0
        self._module: MemoryModule | None = None

    @property
    def module(self) -> MemoryModule:
        if self._module is None:
            raise IoUnavailable(self.name, "not open")
        return self._module

    async def open(self) -> None:
        self._module = MemoryModule.named(self.module_name, self._size)
        self.state = IoState.READY

    async def close(self) -> None:
        self._module = None
        self.state = IoState.CLOSED

    def _check(self, first: int, count: int, kind: str) -> MemoryModule:
        mod = self.module
        if first < 0 or count < 1 or first + count > len(mod.inputs):
            raise IoRefused(
                self.name, f"{kind} {first}..{first + count - 1} outside 0..{len(mod.inputs) - 1}"
            )
        return mod

    async def _round_trip(self) -> None:
        # The answer comes a round trip later (at least a yield): a caller polling in a
        # loop must not starve the rest of the process (a dry run's simulated controllers).
        await asyncio.sleep(self._round_trip_s)

    async def read_inputs(self, first: int, count: int, timeout: float) -> tuple[bool, ...]:
        mod = self._check(first, count, "inputs")
        await self._round_trip()
        return tuple(mod.inputs[first : first + count])  # as the module holds them now

    async def read_outputs(self, first: int, count: int, timeout: float) -> tuple[bool, ...]:
        mod = self._check(first, count, "outputs")
        await self._round_trip()
        return tuple(mod.outputs[first : first + count])

    async def write_outputs(self, first: int, values: Sequence[bool], timeout: float) -> None:
        mod = self._check(first, len(values), "outputs")
        mod.set_outputs(first, values)
        await self._round_trip()
