"""A whole simulated cell: one SimController per robot, started and stopped together."""

from __future__ import annotations

from collections.abc import Sequence
from types import TracebackType
from typing import TYPE_CHECKING

from sim_controller.controllers import SimController, SimControllerSpec

if TYPE_CHECKING:
    from sim_controller.controllers import AnyController


class SimCell:
    def __init__(self, specs: Sequence[SimControllerSpec]) -> None:
        self.specs = tuple(specs)
        self.controllers: list[AnyController] = []

    async def start(self) -> SimCell:
        try:
            for spec in self.specs:
                ctl = SimController(spec)
                await ctl.start()
                self.controllers.append(ctl)
        except BaseException:
            await self.close()
            raise
        return self

    async def close(self) -> None:
        for ctl in self.controllers:
            await ctl.close()
        self.controllers.clear()

    def __getitem__(self, name: str) -> AnyController:
        for ctl in self.controllers:
            if ctl.name == name:
                return ctl
        raise KeyError(name)

    async def __aenter__(self) -> SimCell:
        return await self.start()

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()
