"""Shared fixtures: simulated controllers on ephemeral loopback ports."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable

import pytest

from drivers.link import ControllerLink, LinkConfig
from sim_controller import ProgramSpec, SimController, SimControllerSpec


@pytest.fixture
async def sim() -> AsyncIterator[SimController]:
    ctl = SimController(SimControllerSpec(program=ProgramSpec(robot="r1")))
    await ctl.start()
    yield ctl
    await ctl.close()


@pytest.fixture
def make_sim() -> Callable[..., object]:
    started: list[SimController] = []

    async def make(**program: object) -> SimController:
        spec = SimControllerSpec(program=ProgramSpec(**{"robot": "r1", **program}))  # type: ignore[arg-type]
        ctl = SimController(spec)
        await ctl.start()
        started.append(ctl)
        return ctl

    make.started = started  # type: ignore[attr-defined]
    return make


@pytest.fixture
async def sims_cleanup(make_sim: Callable[..., object]) -> AsyncIterator[None]:
    yield
    for ctl in make_sim.started:  # type: ignore[attr-defined]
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
