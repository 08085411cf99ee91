"""Shared fixtures: simulated controllers on ephemeral loopback ports; and the check that
no process a test started outlives the suite."""

from __future__ import annotations

import asyncio
import gc
import os
import uuid
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import settings

from drivers.link import ControllerLink, LinkConfig
from sim_controller import ProgramSpec, SimController, SimControllerSpec, virtual
from tests.support import READING_SETS, TEST_CACHE, under_readings

# Every Hypothesis test draws the same examples on every run (the suite is deterministic:
# a red run reproduces, a green one is the same check each time).
settings.register_profile("cellsync", derandomize=True)
settings.load_profile("cellsync")

# Every process the suite starts inherits this mark in its environment, so the check below
# finds the ones still alive at the end, even those whose parent died (reparented to init).
SESSION_MARK = "CELLSYNC_TEST_SESSION"


def pytest_configure(config: pytest.Config) -> None:
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # Each worker checks its own children: a mark of its own, not the controller's,
        # which every worker inherits (another worker's live children are not leaks).
        os.environ[SESSION_MARK] = uuid.uuid4().hex
    else:
        os.environ.setdefault(SESSION_MARK, uuid.uuid4().hex)
    os.environ["XDG_CACHE_HOME"] = str(TEST_CACHE)  # the tests' cache, not the user's


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A test of the daemon (the ``served`` fixture: `cellsync serve` as a subprocess) is
    on real time, whatever its file."""
    for item in items:
        if "served" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.realtime)


def pytest_asyncio_loop_factories(config: pytest.Config, item: pytest.Item) -> dict[str, object]:
    """Every async test runs on the virtual clock with the in-memory network
    (sim_controller/virtual.py): the same interleaving on every run, at the speed of its
    computation. A test marked ``realtime`` talks to a peer the clock cannot wait for (a
    subprocess, a pty, a real socket's kernel queue) and runs on a real loop."""
    if item.get_closest_marker("realtime") is not None or "served" in getattr(
        item, "fixturenames", ()
    ):
        return {"real": asyncio.new_event_loop}
    return {"virtual": virtual.new_loop}


@pytest.fixture(autouse=True)
def real_time_peers_not_stalled_by_the_collector(request: pytest.FixtureRequest) -> Iterator[None]:
    """A ``realtime`` test's in-process peers (a simulated cell, a module) run on the wall
    clock: what the worker holds when it starts (modules, the compiled V+ programs the
    earlier tests left cached) is kept out of the collector's sight meanwhile, so that a
    full collection (100 ms and more over a simulated cell) does not stall them past the
    deadlines the gateway keeps. Given back to the collector after the test."""
    if request.node.get_closest_marker("realtime") is None:
        yield
        return
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def marked_processes(mark: str) -> list[tuple[int, str]]:
    """(pid, command line) of every live process other than this one carrying the mark."""
    needle = f"{SESSION_MARK}={mark}".encode()
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            environ = (proc / "environ").read_bytes()
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:  # gone meanwhile, or a zombie: not alive
            continue
        if needle in environ.split(b"\0"):
            found.append((int(proc.name), cmdline.strip()))
    return found


@pytest.fixture(scope="session", autouse=True)
def no_process_outlives_the_suite() -> Iterator[None]:
    """Fails the suite if a daemon, simulator or CLI a test started is still running."""
    yield
    leaked = marked_processes(os.environ[SESSION_MARK])
    assert leaked == [], f"processes started by the tests are still running: {leaked}"


@pytest.fixture
async def sim() -> AsyncIterator[SimController]:
    ctl = SimController(SimControllerSpec(program=ProgramSpec(robot="r1")))
    await ctl.start()
    yield ctl
    await ctl.close()


class SimFactory:
    """Starts simulated controllers with ProgramSpec overrides; the fixture closes them."""

    def __init__(self) -> None:
        self.started: list[SimController] = []

    async def __call__(self, **program: Any) -> SimController:
        ctl = SimController(SimControllerSpec(program=ProgramSpec(**{"robot": "r1", **program})))
        await ctl.start()
        self.started.append(ctl)
        return ctl


@pytest.fixture
async def make_sim() -> AsyncIterator[SimFactory]:
    factory = SimFactory()
    yield factory
    for ctl in factory.started:
        await ctl.close()


def link_for(ctl: SimController, **kw: float) -> ControllerLink:
    cfg = {"read_timeout": 1.0, "connect_timeout": 1.0, "request_timeout": 1.0, **kw}
    return ControllerLink(LinkConfig(robot=ctl.name, host="127.0.0.1", port=ctl.port, **cfg))


@pytest.fixture
async def link(sim: SimController) -> AsyncIterator[ControllerLink]:
    lk = link_for(sim)
    await lk.connect()
    yield lk
    await lk.close()


@pytest.fixture(params=READING_SETS)
def every_reading(request: pytest.FixtureRequest) -> Iterator[str]:
    """The simulated V+ controllers made in the test take each set of readings in turn
    (request it before the fixtures that make them)."""
    with under_readings(request.param):
        yield request.param
