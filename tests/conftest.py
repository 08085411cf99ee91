"""Shared fixtures: simulated controllers on ephemeral loopback ports."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any

import pytest

from drivers.link import ControllerLink, LinkConfig
from sim_controller import ProgramSpec, SimController, SimControllerSpec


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
