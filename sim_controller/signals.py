"""Digital signals of a simulated controller, numbered as V+ numbers them.

Inputs 1001-1012 and outputs 1-8 on the SmartController XDIO. The simulated I/O module
(a later piece) writes the inputs and reads the outputs; the controller program reads its
inputs only at its scan instants, as a real controller does.
"""

from __future__ import annotations

from collections.abc import Callable


class SignalBus:
    def __init__(self) -> None:
        self._levels: dict[int, bool] = {}
        self._watchers: list[Callable[[int, bool], None]] = []

    def sig(self, n: int) -> bool:
        """V+ SIG(n): the level of signal n (False if never set)."""
        return self._levels.get(n, False)

    def signal(self, n: int, on: bool) -> None:
        """V+ SIGNAL n / SIGNAL -n, or the outside world driving an input."""
        if self._levels.get(n, False) == on:
            return
        self._levels[n] = on
        for watcher in list(self._watchers):
            watcher(n, on)

    def watch(self, callback: Callable[[int, bool], None]) -> Callable[[], None]:
        self._watchers.append(callback)
        return lambda: self._watchers.remove(callback)
