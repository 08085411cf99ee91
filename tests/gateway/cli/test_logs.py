"""Logs: JSON lines off a terminal that keep an exception's text and traceback."""

from __future__ import annotations

import io
import json
import logging

import structlog

from gateway.cli import logs


def lines(out: io.StringIO) -> list[dict[str, object]]:
    return [json.loads(line) for line in out.getvalue().splitlines()]


def test_a_logged_exception_keeps_its_text_and_traceback_in_json() -> None:
    out = io.StringIO()  # not a terminal: JSON
    logs.configure(out, "info")
    try:
        1 / 0  # noqa: B018
    except ZeroDivisionError:
        structlog.get_logger("test").exception("request failed", method="status")
    [entry] = lines(out)
    assert entry["event"] == "request failed" and entry["method"] == "status"
    assert "exc_info" not in entry
    text = str(entry["exception"])
    assert "Traceback" in text and "ZeroDivisionError: division by zero" in text


def test_a_standard_library_logger_goes_through_the_same_renderer() -> None:
    out = io.StringIO()
    logs.configure(out, "info")
    try:
        raise ConnectionResetError("peer gone")
    except ConnectionResetError:
        logging.getLogger("a.library").exception("transport failed")
    [entry] = lines(out)
    assert entry["event"] == "transport failed" and entry["level"] == "error"
    assert "ConnectionResetError: peer gone" in str(entry["exception"])
