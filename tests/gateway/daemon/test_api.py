"""The control API's framing on its own: a real ControlServer on a unix socket, raw lines
and the client, with methods registered by the test (no daemon, no cell)."""

from __future__ import annotations

import asyncio
import json
import tempfile
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
        (b'{"v": true, "id": 1, "method": "echo"}\n', ApiCode.BAD_VERSION, "speaks version 1"),
        (b'{"v": 1.0, "id": 1, "method": "echo"}\n', ApiCode.BAD_VERSION, "speaks version 1"),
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


# ------------------------------------------------------------------ hostile requests

DEEP = b'{"v": 1, "id": 1, "method": "echo", "params": ' + b"[" * 30_000 + b"]" * 30_000 + b"}\n"


@pytest.mark.parametrize(
    ("line", "text"),
    [
        (DEEP, "nested too deeply"),
        (b'{"v": 1, "id": NaN, "method": "echo"}\n', "NaN is not JSON"),
        (
            b'{"v": 1, "id": 1, "method": "echo", "params": {"x": Infinity}}\n',
            "Infinity is not JSON",
        ),
        (b'{"v": 1, "id": 1, "method": "echo", "params": {"s": "\\ud800"}}\n', "lone surrogate"),
        (b'"just a string"\n', "a request is a JSON object"),
        (b"\xff\xfe not utf-8\n", "not JSON"),
    ],
    ids=["deep", "nan-id", "infinity", "surrogate", "string", "bytes"],
)
async def test_hostile_json_gets_a_clear_error_and_the_daemon_goes_on(
    server: ControlServer, line: bytes, text: str
) -> None:
    bad, good = await raw(server, line, req("echo", {}, rid=2))
    assert bad["ok"] is False and bad["error"]["code"] == ApiCode.BAD_REQUEST
    assert text in bad["error"]["message"]
    assert good["ok"] is True


async def test_an_answer_that_is_not_json_becomes_an_error(server: ControlServer) -> None:
    async def nan(params: dict[str, Any]) -> dict[str, float]:
        return {"x": float("nan")}

    server.method("nan", nan)
    [reply] = await raw(server, req("nan", {}, rid=5))
    assert reply["id"] == 5 and reply["error"]["code"] == ApiCode.FAILED


TOKEN = "a-token-of-sixteen-or-more"


@pytest.fixture
async def tcp_server(tmp_path: Path) -> AsyncIterator[ControlServer]:
    srv = ControlServer(tmp_path / "run", tcp=("127.0.0.1", 0), token=TOKEN)

    async def echo(params: dict[str, Any]) -> dict[str, Any]:
        return {"echo": params}

    srv.method("echo", echo)
    await srv.start()
    yield srv
    await srv.close()


@pytest.mark.parametrize(
    "first",
    [
        b"[1, 2]\n",
        b'"auth"\n',
        b'{"method": "auth", "params": [1]}\n',
        DEEP,
        b'{"method": "auth", "params": {"token": 7}}\n',
        json.dumps({"method": "auth", "params": {"token": TOKEN + "x"}}).encode() + b"\n",
        json.dumps({"method": "auth", "params": {"token": TOKEN[:-1]}}).encode() + b"\n",
        json.dumps({"method": "echo", "params": {"token": TOKEN}}).encode() + b"\n",
    ],
    ids=[
        "array",
        "string",
        "params-array",
        "deep",
        "token-number",
        "token-longer",
        "token-shorter",
        "not-auth-with-token",
    ],
)
async def test_a_tcp_client_whose_first_line_is_not_auth_is_refused_and_others_served(
    tcp_server: ControlServer, first: bytes
) -> None:
    assert tcp_server.tcp_port is not None
    reader, writer = await asyncio.open_connection("127.0.0.1", tcp_server.tcp_port)
    try:
        writer.write(first)
        await writer.drain()
        reply = json.loads(await asyncio.wait_for(reader.readline(), 5))
        assert reply["error"]["code"] == ApiCode.UNAUTHORIZED
        assert await asyncio.wait_for(reader.read(), 5) == b""  # and the connection closed
    finally:
        writer.close()
    ep = Endpoint(tcp=("127.0.0.1", tcp_server.tcp_port), token=TOKEN)
    assert await call(ep, "echo", {"n": 1}) == {"echo": {"n": 1}}  # the listener goes on
    assert tcp_server.refused == 1


JSON_VALUE = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=8,
)
REQUEST = (
    st.fixed_dictionaries(
        {},
        optional={
            "v": st.sampled_from([1, 2, "1", None]) | JSON_VALUE,
            "id": JSON_VALUE,
            "method": st.sampled_from(["echo", "refuse", "crash", "subscribe", "nope"])
            | JSON_VALUE,
            "params": JSON_VALUE,
        },
    )
    | JSON_VALUE
)


@given(requests=st.lists(REQUEST, min_size=1, max_size=4))
@settings(max_examples=60, deadline=None)
def test_any_request_shape_gets_one_json_answer_and_the_connection_goes_on(
    requests: list[Any],
) -> None:
    async def exchange() -> None:
        with tempfile.TemporaryDirectory() as tmp:
            srv = ControlServer(Path(tmp) / "run")

            async def echo(params: dict[str, Any]) -> dict[str, Any]:
                return {"echo": params}

            srv.method("echo", echo)
            await srv.start()
            try:
                lines = [json.dumps(r).encode() + b"\n" for r in requests]
                replies = await raw(srv, *lines, req("echo", {"last": True}, rid=99))
            finally:
                await srv.close()
        assert len(replies) == len(requests) + 1  # one answer a line, and the last served
        for reply in replies:
            assert isinstance(reply["ok"], bool)
            assert reply["ok"] or reply["error"]["code"] in tuple(ApiCode)
        assert replies[-1]["result"] == {"echo": {"last": True}}

    asyncio.run(exchange())


def test_only_root_the_daemons_user_and_its_group_may_connect(tmp_path: Path) -> None:
    """The peer-credential check on its own (the tests run as root)."""
    import grp
    import os

    nobody = 65534
    alone = ControlServer(tmp_path / "a")
    assert alone.allowed(0, 0) and alone.allowed(os.getuid(), nobody)
    assert not alone.allowed(nobody, nobody)  # no group: only root and the daemon's user
    group = grp.getgrgid(nobody).gr_name
    shared = ControlServer(tmp_path / "b", group=group)
    assert shared.allowed(nobody, nobody)  # its primary group is the daemon's group
    assert not shared.allowed(nobody, nobody - 1)
    assert not ControlServer(tmp_path / "c", group="no-such-group-here").allowed(nobody, nobody)
