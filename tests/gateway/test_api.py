"""The control API's framing on its own: a real ControlServer on a unix socket, raw lines
and the client, with methods registered by the test (no daemon, no cell)."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from gateway.daemon.api import API_VERSION, MAX_REQUEST, ControlServer
from gateway.daemon.client import Client, Endpoint, call, events
from gateway.errors import ApiCode, ApiError


@pytest.fixture
async def server(tmp_path: Path) -> AsyncIterator[ControlServer]:
    srv = ControlServer(tmp_path / "run")

    async def echo(params: dict[str, Any]) -> dict[str, Any]:
        return {"echo": params}

    async def refuse(params: dict[str, Any]) -> None:
        raise ApiError(ApiCode.BUSY, "held by run 3")

    async def crash(params: dict[str, Any]) -> None:
        raise ZeroDivisionError("a bug")

    for name, handler in (("echo", echo), ("refuse", refuse), ("crash", crash)):
        srv.method(name, handler)
    await srv.start()
    yield srv
    await srv.close()


async def raw(srv: ControlServer, *lines: bytes) -> list[dict[str, Any]]:
    """Send lines on one connection; every reply line until the server closes or stops."""
    reader, writer = await asyncio.open_unix_connection(str(srv.path))
    try:
        replies = []
        for line in lines:
            try:
                writer.write(line)
                await writer.drain()
            except ConnectionError:  # the server closed the connection
                break
            got = await asyncio.wait_for(reader.readline(), 5)
            if not got:
                break
            replies.append(json.loads(got))
        return replies
    finally:
        writer.close()


def req(method: str, params: object = None, v: int = API_VERSION, rid: int = 1) -> bytes:
    body: dict[str, Any] = {"v": v, "id": rid, "method": method}
    if params is not None:
        body["params"] = params
    return json.dumps(body).encode() + b"\n"


async def test_a_request_gets_its_result_with_its_id(server: ControlServer) -> None:
    [reply] = await raw(server, req("echo", {"a": 1}, rid=42))
    assert reply == {"v": API_VERSION, "id": 42, "ok": True, "result": {"echo": {"a": 1}}}


@pytest.mark.parametrize(
    ("line", "code", "text"),
    [
        (b"not json\n", ApiCode.BAD_REQUEST, "not JSON"),
        (b"[1, 2]\n", ApiCode.BAD_REQUEST, "a request is a JSON object"),
        (req("echo", v=2), ApiCode.BAD_VERSION, f"speaks version {API_VERSION}"),
        (req("nothing"), ApiCode.UNKNOWN_METHOD, "known: crash, echo, refuse"),
        (req("echo", [1]), ApiCode.BAD_REQUEST, "params must be an object"),
        (req("refuse"), ApiCode.BUSY, "held by run 3"),
        (req("crash"), ApiCode.FAILED, "ZeroDivisionError: a bug"),
    ],
)
async def test_a_bad_request_gets_its_error_and_the_connection_goes_on(
    server: ControlServer, line: bytes, code: ApiCode, text: str
) -> None:
    bad, good = await raw(server, line, req("echo", {}, rid=2))
    assert bad["ok"] is False and bad["error"]["code"] == code and text in bad["error"]["message"]
    assert good["ok"] is True and good["id"] == 2  # the same connection still serves


async def test_a_line_over_the_cap_is_refused_and_the_connection_closed(
    server: ControlServer,
) -> None:
    huge = req("echo", {"x": "a" * MAX_REQUEST})
    replies = await raw(server, huge, req("echo", {}))
    assert replies[0]["error"]["code"] == ApiCode.BAD_REQUEST
    assert "too long" in replies[0]["error"]["message"] and len(replies) == 1
    assert (await call(server.dir, "echo", {"after": True}))["echo"] == {"after": True}


async def test_the_client_raises_the_servers_error_with_its_code(server: ControlServer) -> None:
    async with Client(Endpoint.unix(server.dir)) as client:
        assert await client.call("echo", {"n": 1}) == {"echo": {"n": 1}}
        with pytest.raises(ApiError, match="held by run 3") as exc:
            await client.call("refuse")
        assert exc.value.code is ApiCode.BUSY
        assert await client.call("echo", {"n": 2}) == {"echo": {"n": 2}}  # still usable


async def test_subscribers_get_each_published_event_in_order(server: ControlServer) -> None:
    stream = events(server.dir)
    assert (await anext(stream))["event"] == "subscribed"
    for n in range(3):
        server.publish({"event": "link", "robot": "r1", "n": n})
    got = [await asyncio.wait_for(anext(stream), 5) for _ in range(3)]
    assert [(e["v"], e["event"], e["n"]) for e in got] == [
        (API_VERSION, "link", n) for n in range(3)
    ]
    await stream.aclose()


async def test_an_unknown_code_from_the_daemon_is_kept_as_failed() -> None:
    exc = ApiError("from_a_newer_daemon", "words")
    assert exc.code is ApiCode.FAILED and str(exc) == "words"
