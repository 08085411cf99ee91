"""systemd's notify protocol: one datagram on $NOTIFY_SOCKET (a leading @ means the
abstract namespace). A few lines; no dependency. Silent when not under systemd."""

from __future__ import annotations

import contextlib
import os
import socket


class Notifier:
    def __init__(self, path: str | None = None) -> None:
        self.path = path if path is not None else os.environ.get("NOTIFY_SOCKET")
        self._sock: socket.socket | None = None
        if self.path:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, **fields: str | int) -> None:
        """notify(READY=1, STATUS="...") -> one datagram "READY=1\\nSTATUS=..."."""
        if self._sock is None or not self.path:
            return
        data = "\n".join(f"{k}={v}" for k, v in fields.items()).encode()
        addr = "\0" + self.path[1:] if self.path.startswith("@") else self.path
        with contextlib.suppress(OSError):  # systemd went away: nothing to tell
            self._sock.sendto(data, addr)

    def watchdog_interval(self) -> float | None:
        """Half of WATCHDOG_USEC, if the watchdog is ours (WATCHDOG_PID unset or our pid)."""
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        if not usec or (pid and int(pid) != os.getpid()):
            return None
        return int(usec) / 1e6 / 2

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
