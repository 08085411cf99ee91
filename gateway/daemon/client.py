"""The control API's client: where the daemon is, one connection for many requests,
one-shot calls, and the event stream. The framing is gateway.daemon.api's.

Where the daemon is by default: $RUNTIME_DIRECTORY (as systemd sets it), else
/run/cellsync for root, else a per-user directory; the server and every client agree
through runtime_dir().
"""

from __future__ import annotations

import asyncio
import json
import os
from collections.abc import AsyncGenerator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gateway.daemon.api import API_VERSION, line
from gateway.errors import ApiCode, ApiError

MAX_REPLY = 16 * 1024 * 1024  # what a client accepts in one line: a long taught list


def runtime_dir(given: str | None) -> str:
    """The control socket's directory: ``given``, or the default above."""
    if given:
        return given
    if os.environ.get("RUNTIME_DIRECTORY"):
        return os.environ["RUNTIME_DIRECTORY"].split(":")[0]
    if os.getuid() == 0:
        return "/run/cellsync"
    base = os.environ.get("XDG_RUNTIME_DIR") or f"/tmp/cellsync-{os.getuid()}"  # per user, 0750
    return f"{base}/cellsync"


@dataclass(frozen=True)
class Endpoint:
    """Where a client reaches the daemon: its unix socket, or its loopback TCP listener
    with the token."""

    path: Path | None = None
    tcp: tuple[str, int] | None = None
    token: str = ""

    @classmethod
    def unix(cls, runtime_dir: str | Path) -> Endpoint:
        return cls(path=Path(runtime_dir) / "control.sock")

    def __str__(self) -> str:
        if self.path is not None:
            return str(self.path)
        assert self.tcp is not None
        return f"{self.tcp[0]}:{self.tcp[1]}"

    async def open(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        if self.path is not None:
            return await asyncio.open_unix_connection(str(self.path), limit=MAX_REPLY)
        assert self.tcp is not None
        reader, writer = await asyncio.open_connection(*self.tcp, limit=MAX_REPLY)
        writer.write(
            line({"v": API_VERSION, "id": 0, "method": "auth", "params": {"token": self.token}})
        )
        reply = json.loads(await reader.readline() or b"{}")
        if not reply.get("ok"):
            writer.close()
            err = reply.get("error", {})
            raise ApiError(err.get("code", ApiCode.UNAUTHORIZED), err.get("message", "no answer"))
        return reader, writer


def _endpoint(where: str | Path | Endpoint) -> Endpoint:
    return where if isinstance(where, Endpoint) else Endpoint.unix(where)


class Client:
    """One connection to the daemon for many requests (a hold-to-run jog sends one at
    every key repeat)."""

    def __init__(self, where: str | Path | Endpoint) -> None:
        self.endpoint = _endpoint(where)
        self._rw: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None = None
        self._id = 0

    async def __aenter__(self) -> Client:
        self._rw = await self.endpoint.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._rw is not None:
            self._rw[1].close()
            self._rw = None

    async def call(
        self, method: str, params: dict[str, Any] | None = None, timeout: float = 5.0
    ) -> Any:
        """One request; raises ApiError with the daemon's error."""
        assert self._rw is not None, "use the client as an async context manager"
        reader, writer = self._rw
        self._id += 1
        async with asyncio.timeout(timeout):
            writer.write(
                line({"v": API_VERSION, "id": self._id, "method": method, "params": params or {}})
            )
            answer = await reader.readline()
        if not answer:
            raise ConnectionResetError("the daemon closed the connection")
        reply = json.loads(answer)
        if not reply.get("ok"):
            err = reply.get("error", {})
            raise ApiError(err.get("code", ApiCode.FAILED), err.get("message", "no reason given"))
        return reply["result"]


async def events(where: str | Path | Endpoint) -> AsyncGenerator[dict[str, Any], None]:
    """Subscribe; yields {"event": "subscribed"} once the daemon has registered the
    subscription, then each event it sends (an async generator)."""
    reader, writer = await _endpoint(where).open()
    try:
        writer.write(line({"v": API_VERSION, "id": 1, "method": "subscribe"}))
        reply = json.loads(await reader.readline())
        if not reply.get("ok"):
            raise ApiError(reply["error"]["code"], reply["error"]["message"])
        yield {"v": API_VERSION, "event": "subscribed"}
        while event := await reader.readline():
            yield json.loads(event)
    finally:
        writer.close()


async def call(
    where: str | Path | Endpoint,
    method: str,
    params: dict[str, Any] | None = None,
    timeout: float = 5.0,
) -> Any:
    """One request to the daemon on a connection of its own; raises ApiError."""
    async with asyncio.timeout(timeout):
        async with Client(where) as client:
            return await client.call(method, params, timeout)
