"""Waiting on a simulated controller's state, for tests and benches: a predicate re-checked
whenever the controller says it changed, never polled and never slept on."""

from __future__ import annotations

import asyncio
from collections.abc import Callable


class Waiters:
    def __init__(self) -> None:
        self._waiters: list[tuple[Callable[[], bool], asyncio.Future[None]]] = []

    def changed(self) -> None:
        for pred, fut in list(self._waiters):
            if not fut.done() and pred():
                fut.set_result(None)
        self._waiters = [(p, f) for p, f in self._waiters if not f.done()]

    async def wait_until(self, pred: Callable[[], bool], timeout: float) -> None:
        """Return once ``pred()`` holds."""
        if pred():
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._waiters.append((pred, fut))
        await asyncio.wait_for(fut, timeout)

    def cancel(self) -> None:
        for _, fut in self._waiters:
            if not fut.done():
                fut.cancel()
