"""The notify protocol against a real datagram socket standing in for systemd."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from gateway.daemon.notify import Notifier


def test_datagrams_reach_the_notify_socket(tmp_path: Path) -> None:
    path = str(tmp_path / "notify")
    sd = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sd.bind(path)
    sd.settimeout(2)
    n = Notifier(path)
    n.send(READY=1, STATUS="both controllers up")
    assert sd.recv(4096) == b"READY=1\nSTATUS=both controllers up"
    n.close()
    sd.close()


def test_an_abstract_socket_name_is_honoured() -> None:
    name = f"cellsync-test-{os.getpid()}"
    sd = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sd.bind("\0" + name)
    sd.settimeout(2)
    Notifier("@" + name).send(STOPPING=1)
    assert sd.recv(4096) == b"STOPPING=1"
    sd.close()


def test_without_systemd_it_is_silent(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled
    n.send(READY=1)  # nothing to send to, nothing raised


def test_the_watchdog_is_ours_only_when_its_pid_is(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert Notifier("x").watchdog_interval() == 1.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
    assert Notifier("x").watchdog_interval() is None
