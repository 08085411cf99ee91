"""Stopping and clearing the cell: what an operator needs after a fault, with or without
the daemon (the daemon's `stop` and `reset`, and the same commands standalone).

STOP goes to every controller at once, so one controller that is connected but does not
answer delays no other robot's stop. RESET clears latched faults once their cause is gone
(a controller whose e-stop is still open refuses it); nothing moves.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Mapping, Sequence

from drivers.link import ControllerLink, LinkState
from gateway.config import CellConfig
from gateway.run.cell import Cell
from protocol import messages as m
from protocol.errors import CellsyncError


async def stop_all(links: Mapping[str, ControllerLink], timeout: float | None = None) -> set[str]:
    """STOP to every link at once; the names of those that confirmed it."""

    async def one(name: str, link: ControllerLink) -> str | None:
        if link.state is not LinkState.READY:
            return None
        try:
            await link.ok(m.Stop, timeout=timeout)
        except CellsyncError:
            return None
        return name

    answers = await asyncio.gather(*(one(n, lk) for n, lk in links.items()))
    return {name for name in answers if name is not None}


async def stop(links: Mapping[str, ControllerLink], robots: Sequence[str]) -> dict[str, list[str]]:
    """STOP on the named robots: {"stopped": [...], "unreachable": [...]}, in cell order."""
    named = {name: link for name, link in links.items() if name in robots}
    stopped = await stop_all(named)
    return {
        "stopped": [n for n in named if n in stopped],
        "unreachable": [n for n in named if n not in stopped],
    }


async def reset(
    links: Mapping[str, ControllerLink], robots: Sequence[str]
) -> dict[str, list[str] | dict[str, str]]:
    """RESET on the named robots: {"reset": [...], "refused": {robot: why}}."""
    done: list[str] = []
    refused: dict[str, str] = {}
    for name in (n for n in links if n in robots):
        try:
            await links[name].ok(m.Reset)
            done.append(name)
        except CellsyncError as exc:
            refused[name] = str(exc)
    return {"reset": done, "refused": refused}


@contextlib.asynccontextmanager
async def reachable(cfg: CellConfig) -> AsyncIterator[Cell]:
    """The cell's own links (no daemon), every one tried at once and those that can be
    reached ready; one that cannot is not an error here (a standalone stop must reach
    what it can), its link says why. Closed on the way out."""
    cell = Cell(cfg)
    try:
        wait = cfg.link.connect_timeout_s
        tries = (link.connect(wait) for link in cell.links.values())
        await asyncio.gather(*tries, return_exceptions=True)
        yield cell
    finally:
        await cell.close()
