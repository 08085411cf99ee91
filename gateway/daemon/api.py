"""The control API: JSON lines over a unix socket in the runtime directory.

The socket is bound inside a directory created with mode 0750 first (a chmod after bind
would leave a window), and every peer is checked with SO_PEERCRED: root, the daemon's own
user, and members of the configured group are served; others are told so and dropped.
The socket and its directory are handed to that group. A TCP listener only if configured
(below).

Request:  {"v": 1, "id": 7, "method": "status", "params": {}}
Events:   {"v": 1, "method": "subscribe"} answers ok, then the connection carries
          {"v": 1, "event": "link", "robot": "r1", "state": "backoff"} and the like.
Response: {"v": 1, "id": 7, "ok": true, "result": {...}}
          {"v": 1, "id": 7, "ok": false, "error": {"code": "bad_request", "message": "..."}}

A malformed request gets an error and the daemon goes on. Methods are registered by the
daemon; each validates its own params.

TCP (off unless the cell file's [daemon] listen is set; loopback only): the same lines,
but a connection's first request must be {"v": 1, "id": 1, "method": "auth", "params":
{"token": "..."}}; anything else, or a wrong token, is answered "unauthorized" and the
connection closed. SO_PEERCRED means nothing over TCP: the token is the only check.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import fcntl
import grp
import hmac
import json
import os
import pwd
import socket
import struct
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import structlog

from gateway.errors import ApiCode, ApiError
from protocol.errors import CellsyncError

log = structlog.get_logger("api")

API_VERSION = 1
MAX_REQUEST = 64 * 1024  # bytes of one request line: requests are small
AUTH_TIMEOUT_S = 2.0  # a TCP client that says nothing is dropped: it holds a slot for free


# Who sent the request being handled ("alice (uid 1000)", "tcp 127.0.0.1:51234"): set
# per connection, so that what a handler starts (a run in the journal) names its operator.
PEER: contextvars.ContextVar[str] = contextvars.ContextVar("peer", default="")


def _user(uid: int) -> str:
    try:
        return f"{pwd.getpwuid(uid).pw_name} (uid {uid})"
    except KeyError:
        return f"uid {uid}"


Handler = Callable[[dict[str, Any]], Awaitable[Any]]


def peer_credentials(sock: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process at the other end of a unix socket."""
    data = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", data)
    return pid, uid, gid


# Held (flock) by the daemon that serves a runtime directory, with its pid inside: a second
# daemon on the same directory refuses to start, naming the first, instead of taking over
# (and, on its exit, deleting) the first one's control socket.
LOCK_FILE = "cellsync.lock"


class DaemonRunning(CellsyncError):
    """Another daemon serves this runtime directory."""


class ControlServer:
    def __init__(
        self,
        runtime_dir: str | Path,
        group: str | None = None,
        tcp: tuple[str, int] | None = None,
        token: str = "",
    ) -> None:
        self.dir = Path(runtime_dir)
        self.path = self.dir / "control.sock"
        self.group = group
        self.tcp = tcp
        self.token = token
        if tcp is not None and not token:
            raise ValueError("a TCP listener needs a token")
        self.methods: dict[str, Handler] = {}
        self._server: asyncio.AbstractServer | None = None
        self._tcp_server: asyncio.Server | None = None
        self._subscribers: set[asyncio.StreamWriter] = set()
        # in-process observers of every published event (the Prometheus counters)
        self.listeners: list[Callable[[dict[str, Any]], None]] = []
        self.refused = 0
        self._lock_fd: int | None = None

    def method(self, name: str, handler: Handler) -> None:
        self.methods[name] = handler

    def publish(self, event: dict[str, Any]) -> None:
        """Send an event to every subscriber (a slow or gone one is dropped), and to every
        listener in this process (telemetry)."""
        for listener in self.listeners:
            listener(event)
        data = line({"v": API_VERSION, **event})
        for writer in list(self._subscribers):
            if writer.is_closing() or writer.transport.get_write_buffer_size() > MAX_REQUEST:
                self._subscribers.discard(writer)
                writer.close()
                continue
            writer.write(data)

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
        gid = None
        if self.group is not None:
            gid = grp.getgrnam(self.group).gr_gid  # the daemon checked it exists at start-up
        self.dir.mkdir(mode=0o750, parents=True, exist_ok=True)
        os.chmod(self.dir, 0o750)  # the directory guards the socket: no window after bind
        self._lock()  # before the socket is touched: it may be another daemon's
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self._server = await asyncio.start_unix_server(
            self._unix_client, path=str(self.path), limit=MAX_REQUEST
        )
        os.chmod(self.path, 0o660)  # the group connects (writes); the 0750 directory guarded it
        if gid is not None:
            for path in (self.dir, self.path):
                try:
                    os.chown(path, -1, gid)
                except PermissionError:  # the daemon's user is not in the group
                    log.warning(
                        "cannot give the control socket to its group",
                        group=self.group,
                        path=str(path),
                    )
        if self.tcp is not None:
            self._tcp_server = await asyncio.start_server(
                self._tcp_client, *self.tcp, limit=MAX_REQUEST
            )

    def _lock(self) -> None:
        fd = os.open(self.dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o640)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            held = os.read(fd, 32).decode("ascii", "replace").strip() or "?"
            os.close(fd)
            raise DaemonRunning(
                f"another cellsync daemon (pid {held}) serves {self.dir}: stop it, or give "
                "this one another --runtime-dir"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd

    @property
    def serving(self) -> bool:
        servers = [self._server] + ([self._tcp_server] if self.tcp is not None else [])
        return all(srv is not None and srv.is_serving() for srv in servers)

    @property
    def tcp_port(self) -> int | None:
        """The TCP listener's port (the configured one, or the one bound for port 0)."""
        if self._tcp_server is None:
            return None
        return int(self._tcp_server.sockets[0].getsockname()[1])

    async def close(self) -> None:
        for server in (self._server, self._tcp_server):
            if server is not None:
                server.close()
                await server.wait_closed()
        self._server = self._tcp_server = None
        if self._lock_fd is not None:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
            os.close(self._lock_fd)  # the lock goes with it (the file stays: no race)
            self._lock_fd = None

    async def _unix_client(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        sock = writer.get_extra_info("socket")
        _, uid, gid = peer_credentials(sock)
        if not self.allowed(uid, gid):
            self.refused += 1
            log.warning("control client refused", uid=uid, gid=gid)
            await _reply(
                writer, _error(None, ApiCode.FORBIDDEN, f"uid {uid} may not use this daemon")
            )
            writer.close()
            return
        PEER.set(_user(uid))
        await self._serve(reader, writer)

    async def _tcp_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        try:
            req = decode(await asyncio.wait_for(reader.readuntil(b"\n"), AUTH_TIMEOUT_S))
            params = req.get("params")
            auth = req.get("method") == "auth" and isinstance(params, dict)
            token = params.get("token") if auth and isinstance(params, dict) else None
        except (
            OSError,
            ValueError,
            asyncio.IncompleteReadError,
            asyncio.LimitOverrunError,
            TimeoutError,
        ):
            req, token = {}, None
        if not isinstance(token, str) or not hmac.compare_digest(
            token.encode(), self.token.encode()
        ):
            self.refused += 1
            log.warning("TCP control client refused", peer=str(peer))
            await _reply(
                writer,
                _error(
                    None,
                    ApiCode.UNAUTHORIZED,
                    "the first request must be auth with the daemon's token",
                ),
            )
            writer.close()
            return
        await _reply(
            writer,
            {"v": API_VERSION, "id": req.get("id"), "ok": True, "result": {"authorized": True}},
        )
        PEER.set(f"tcp {peer[0]}:{peer[1]}" if isinstance(peer, tuple) else "tcp")
        await self._serve(reader, writer)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                try:
                    line = await reader.readuntil(b"\n")
                except asyncio.LimitOverrunError:
                    await _reply(writer, _error(None, ApiCode.BAD_REQUEST, "request too long"))
                    break
                except asyncio.IncompleteReadError:
                    break
                reply = await self._handle(line)
                await _reply(writer, reply)
                if reply.get("ok") and reply.get("result") == {"subscribed": True}:
                    self._subscribers.add(writer)
        except ConnectionError:
            pass
        except asyncio.CancelledError:
            # The daemon is stopping (the loop cancels what still runs): this client's
            # connection ends here. Ending the handler normally, not cancelled, is what
            # keeps asyncio's stream callback (3.11) from logging the cancellation as an
            # "Exception in callback" error with a traceback.
            pass
        finally:
            self._subscribers.discard(writer)
            writer.close()

    async def _handle(self, line: bytes) -> dict[str, Any]:
        try:
            req = decode(line)
        except ValueError as exc:
            return _error(None, ApiCode.BAD_REQUEST, str(exc))
        rid = req.get("id")
        version = req.get("v")
        # an integer: JSON's true (Python's True == 1) and 1.0 are not version 1
        if type(version) is not int or version != API_VERSION:
            return _error(rid, ApiCode.BAD_VERSION, f"this daemon speaks version {API_VERSION}")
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
            return _error(rid, ApiCode.BAD_REQUEST, "params must be an object")
        try:
            result = await self.methods[method](params)
        except ApiError as exc:
            return _error(rid, exc.code, str(exc))
        except Exception as exc:  # a failed request must never stop the daemon
            log.exception("request failed", method=method)
            return _error(rid, ApiCode.FAILED, f"{type(exc).__name__}: {exc}")
        return {"v": API_VERSION, "id": rid, "ok": True, "result": result}


def _error(rid: Any, code: str, message: str) -> dict[str, Any]:
    return {"v": API_VERSION, "id": rid, "ok": False, "error": {"code": code, "message": message}}


async def _reply(writer: asyncio.StreamWriter, obj: dict[str, Any]) -> None:
    try:
        data = line(obj)
    except ValueError as exc:  # a result that is not JSON (NaN): an error, never a bad line
        data = line(_error(obj.get("id"), ApiCode.FAILED, f"the answer is not JSON: {exc}"))
    writer.write(data)
    with contextlib.suppress(ConnectionError):
        await writer.drain()


def line(obj: dict[str, Any]) -> bytes:
    """One message of the API: a JSON object on one line (strictly JSON: no NaN)."""
    return json.dumps(obj, allow_nan=False).encode() + b"\n"


def _no_constant(name: str) -> None:
    raise ValueError(f"{name} is not JSON")


def decode(data: bytes) -> dict[str, Any]:
    """A request line as an object; ValueError saying what is wrong with it (not JSON,
    NaN or Infinity, nested deeper than a request can be, a lone surrogate in a string,
    not an object)."""
    try:
        req = json.loads(data, parse_constant=_no_constant)
    except RecursionError:
        raise ValueError("not JSON this daemon reads: nested too deeply") from None
    except ValueError as exc:
        raise ValueError(f"not JSON: {exc}") from None
    if not isinstance(req, dict):
        raise ValueError("a request is a JSON object")
    try:
        json.dumps(req, ensure_ascii=False).encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("a string holds a lone surrogate: not Unicode text") from None
    return req
