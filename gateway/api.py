"""The control API: JSON lines over a unix socket in the runtime directory.

The socket is bound inside a directory created with mode 0750 first (a chmod after bind
would leave a window), and every peer is checked with SO_PEERCRED: root, the daemon's own
user, and members of the configured group are served; others are told so and dropped.
No TCP listener.

Request:  {"v": 1, "id": 7, "method": "status", "params": {}}
Events:   {"v": 1, "method": "subscribe"} answers ok, then the connection carries
          {"v": 1, "event": "link", "robot": "r1", "state": "backoff"} and the like.
Response: {"v": 1, "id": 7, "ok": true, "result": {...}}
          {"v": 1, "id": 7, "ok": false, "error": {"code": "bad_request", "message": "..."}}

A malformed request gets an error and the daemon goes on. Methods are registered by the
daemon; each validates its own params.
"""

from __future__ import annotations

import asyncio
import contextlib
import grp
import json
import os
import pwd
import socket
import struct
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import structlog

log = structlog.get_logger("api")

API_VERSION = 1
MAX_REQUEST = 64 * 1024  # bytes of one request line: requests are small


class ApiError(Exception):
    def __init__(self, code: str, message: str) -> None:
        self.code = code
        super().__init__(message)


Handler = Callable[[dict[str, Any]], Awaitable[Any]]


def peer_credentials(sock: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process at the other end of a unix socket."""
    data = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", data)
    return pid, uid, gid


class ControlServer:
    def __init__(self, runtime_dir: str | Path, group: str | None = None) -> None:
        self.dir = Path(runtime_dir)
        self.path = self.dir / "control.sock"
        self.group = group
        self.methods: dict[str, Handler] = {}
        self._server: asyncio.AbstractServer | None = None
        self._subscribers: set[asyncio.StreamWriter] = set()
        self.refused = 0

    def method(self, name: str, handler: Handler) -> None:
        self.methods[name] = handler

    def publish(self, event: dict[str, Any]) -> None:
        """Send an event to every subscriber (a slow or gone one is dropped)."""
        line = json.dumps({"v": API_VERSION, **event}).encode() + b"\n"
        for writer in list(self._subscribers):
            if writer.is_closing() or writer.transport.get_write_buffer_size() > MAX_REQUEST:
                self._subscribers.discard(writer)
                writer.close()
                continue
            writer.write(line)

    def allowed(self, uid: int, gid: int) -> bool:
        if uid in (0, os.getuid()):
            return True
        if self.group is None:
            return False
        try:
            g = grp.getgrnam(self.group)
        except KeyError:
            return False
        if gid == g.gr_gid:
            return True
        try:
            name = pwd.getpwuid(uid).pw_name
        except KeyError:
            return False
        return name in g.gr_mem

    async def start(self) -> None:
        self.dir.mkdir(mode=0o750, parents=True, exist_ok=True)
        os.chmod(self.dir, 0o750)  # the directory guards the socket: no window after bind
        if self.group is not None:
            with contextlib.suppress(KeyError, PermissionError):
                os.chown(self.dir, -1, grp.getgrnam(self.group).gr_gid)
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self._server = await asyncio.start_unix_server(self._client, path=str(self.path))
        os.chmod(self.path, 0o660)  # the group connects (writes); the 0750 directory guarded it

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        _, uid, gid = peer_credentials(sock)
        if not self.allowed(uid, gid):
            self.refused += 1
            log.warning("control client refused", uid=uid, gid=gid)
            await _reply(writer, _error(None, "forbidden", f"uid {uid} may not use this daemon"))
            writer.close()
            return
        try:
            while True:
                try:
                    line = await reader.readuntil(b"\n")
                except asyncio.LimitOverrunError:
                    await _reply(writer, _error(None, "bad_request", "request too long"))
                    break
                except asyncio.IncompleteReadError:
                    break
                reply = await self._handle(line)
                await _reply(writer, reply)
                if reply.get("ok") and reply.get("result") == {"subscribed": True}:
                    self._subscribers.add(writer)
        except ConnectionError:
            pass
        finally:
            self._subscribers.discard(writer)
            writer.close()

    async def _handle(self, line: bytes) -> dict[str, Any]:
        try:
            req = json.loads(line)
        except ValueError as exc:
            return _error(None, "bad_request", f"not JSON: {exc}")
        if not isinstance(req, dict):
            return _error(None, "bad_request", "a request is a JSON object")
        rid = req.get("id")
        if req.get("v") != API_VERSION:
            return _error(rid, "bad_version", f"this daemon speaks version {API_VERSION}")
        method = req.get("method")
        params = req.get("params", {})
        if method == "subscribe":
            return {"v": API_VERSION, "id": rid, "ok": True, "result": {"subscribed": True}}
        if not isinstance(method, str) or method not in self.methods:
            return _error(
                rid,
                "unknown_method",
                f"no method {method!r} (known: {', '.join(sorted(self.methods))})",
            )
        if not isinstance(params, dict):
            return _error(rid, "bad_request", "params must be an object")
        try:
            result = await self.methods[method](params)
        except ApiError as exc:
            return _error(rid, exc.code, str(exc))
        except Exception as exc:  # a failed request must never stop the daemon
            log.exception("request failed", method=method)
            return _error(rid, "failed", f"{type(exc).__name__}: {exc}")
        return {"v": API_VERSION, "id": rid, "ok": True, "result": result}


def _error(rid: Any, code: str, message: str) -> dict[str, Any]:
    return {"v": API_VERSION, "id": rid, "ok": False, "error": {"code": code, "message": message}}


async def _reply(writer: asyncio.StreamWriter, obj: dict[str, Any]) -> None:
    writer.write(json.dumps(obj).encode() + b"\n")
    with contextlib.suppress(ConnectionError):
        await writer.drain()


async def events(runtime_dir: str | Path) -> Any:
    """Subscribe; yields {"event": "subscribed"} once the daemon has registered the
    subscription, then each event it sends (an async generator)."""
    path = Path(runtime_dir) / "control.sock"
    reader, writer = await asyncio.open_unix_connection(str(path))
    try:
        writer.write(
            json.dumps({"v": API_VERSION, "id": 1, "method": "subscribe"}).encode() + b"\n"
        )
        reply = json.loads(await reader.readline())
        if not reply.get("ok"):
            raise ApiError(reply["error"]["code"], reply["error"]["message"])
        yield {"v": API_VERSION, "event": "subscribed"}
        while line := await reader.readline():
            yield json.loads(line)
    finally:
        writer.close()


async def call(runtime_dir: str | Path, method: str, params: dict[str, Any] | None = None,
               timeout: float = 5.0) -> Any:  # fmt: skip
    """One request to the daemon; raises ApiError with the daemon's error."""
    path = Path(runtime_dir) / "control.sock"
    async with asyncio.timeout(timeout):
        reader, writer = await asyncio.open_unix_connection(str(path))
        try:
            writer.write(
                json.dumps(
                    {"v": API_VERSION, "id": 1, "method": method, "params": params or {}}
                ).encode()
                + b"\n"
            )
            reply = json.loads(await reader.readline())
        finally:
            writer.close()
    if not reply.get("ok"):
        err = reply.get("error", {})
        raise ApiError(err.get("code", "failed"), err.get("message", "no reason given"))
    return reply["result"]
