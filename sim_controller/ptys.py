"""Pseudo-terminals for the simulated serial devices.

A device the gateway opens by path (pyserial) is the slave side of a pty; the simulator
holds the master. When the simulated device must itself be opened by path (pymodbus'
serial server), a NullModem joins two ptys back to back, as a null-modem cable would.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty
from collections.abc import Callable


class Pty:
    """One pty in raw mode: ``path`` for whoever opens the device, ``master`` for us."""

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        # Raw at once: a cooked line discipline would echo and translate bytes before
        # the opener (pyserial) sets raw mode itself.
        tty.setraw(self._slave)
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.master, view)
            except BlockingIOError:
                continue  # a pty buffer of kilobytes never stays full for long
            view = view[n:]

    def read(self) -> bytes:
        try:
            return os.read(self.master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def close(self) -> None:
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class PtyReader:
    """Calls ``on_data`` with what arrives on a pty's master, from the event loop."""

    def __init__(self, pty: Pty, on_data: Callable[[bytes], None]) -> None:
        self.pty = pty
        self._on_data = on_data
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(pty.master, self._readable)

    def _readable(self) -> None:
        data = self.pty.read()
        if data:
            self._on_data(data)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._loop.remove_reader(self.pty.master)


class NullModem:
    """Two ptys joined: bytes written on one device arrive on the other."""

    def __init__(self) -> None:
        self.a, self.b = Pty(), Pty()
        self._readers = [PtyReader(self.a, self.b.write), PtyReader(self.b, self.a.write)]

    def close(self) -> None:
        for r in self._readers:
            r.close()
        self.a.close()
        self.b.close()
