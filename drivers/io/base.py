"""One small abstraction for digital I/O modules: read a group of inputs, write a group of
outputs, each call in one request with its own deadline.

Numbering is the module's own, from 0: output n is Modbus coil n or GPIO pin n; input n
is Modbus discrete input n or GPIO pin n. Which number is which robot's go or done line
is configuration (the I/O map), not something a backend knows.

Every backend owns its deadlines and retries: a call either completes within its
deadline or raises IoTimeout, and a write is never sent twice by the backend.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from enum import Enum
from types import TracebackType
from typing import ClassVar

from drivers.errors import IoError


class IoState(Enum):
    """Where a backend's link to its module stands."""

    CLOSED = "closed"  # not opened yet, or closed: calls fail with IoUnavailable
    CONNECTING = "connecting"  # opening the link (TCP connect, serial open)
    READY = "ready"  # the link is up: calls go out at once
    DOWN = "down"  # the link failed; the next call tries to reopen it (bounded backoff)


class IoBackend(abc.ABC):
    """A digital I/O module. Subclasses register a name in drivers.io.BACKENDS."""

    name: ClassVar[str]

    def __init__(self) -> None:
        self.state = IoState.CLOSED
        self.last_error: str | None = None  # why the link last failed (status shows it)

    @classmethod
    def config_problems(
        cls, params: Mapping[str, object], gos: Sequence[int], dones: Sequence[int]
    ) -> list[tuple[str, str]]:
        """What this backend cannot do with a cell file's ``params`` and its wiring (the
        go outputs and done inputs the robots use): (key under [io], why) for each, so
        that `config check` names them before anything opens. Its own rules, here."""
        return []

    def failed(self, exc: IoError) -> IoError:
        """Note why the link failed, for whoever shows the module's state; returns ``exc``
        to raise."""
        self.last_error = str(exc)
        return exc

    @abc.abstractmethod
    async def open(self) -> None:
        """Open the link; raises IoUnavailable if the module cannot be reached."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Close the link; further calls fail until open() again."""

    @abc.abstractmethod
    async def read_inputs(self, first: int, count: int, timeout: float) -> tuple[bool, ...]:
        """Inputs first..first+count-1, in one request."""

    @abc.abstractmethod
    async def read_outputs(self, first: int, count: int, timeout: float) -> tuple[bool, ...]:
        """Outputs first..first+count-1 as the module holds them (for status), one request."""

    @abc.abstractmethod
    async def write_outputs(self, first: int, values: Sequence[bool], timeout: float) -> None:
        """Outputs first..first+len(values)-1, in one request (never split, never repeated)."""

    async def __aenter__(self) -> IoBackend:
        await self.open()
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()
