"""The cell's I/O module as the handshake uses it: which lines are whose, and its backend."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from drivers.io import make_backend
from drivers.io.base import IoBackend
from gateway.config import CellConfig
from protocol.errors import CellsyncError


@dataclass(frozen=True)
class IoMap:
    """Which module lines are whose: go outputs form one contiguous range."""

    robots: tuple[str, ...]
    go_first: int
    go_count: int
    done_first: int
    done_count: int
    done_offset: Mapping[str, int]  # robot -> index in a read of the done range

    @classmethod
    def from_config(cls, cfg: CellConfig) -> IoMap:
        wired = [(r.name, r.io) for r in cfg.robots if r.io is not None]
        if not wired or len(wired) != len(cfg.robots):
            raise CellsyncError(f"{cfg.source}: every robot needs io = {{ go, done }}")
        gos = [io.go for _, io in wired]
        dones = [io.done for _, io in wired]
        first = min(dones)
        return cls(
            robots=tuple(name for name, _ in wired),
            go_first=min(gos), go_count=len(gos),
            done_first=first, done_count=max(dones) - first + 1,
            done_offset={name: io.done - first for name, io in wired},
        )  # fmt: skip


def make_io(cfg: CellConfig) -> IoBackend:
    """The cell's I/O backend, configured from the cell file and its I/O map."""
    if cfg.io is None:
        raise CellsyncError(f"{cfg.source}: no [io] module configured")
    params = dict(cfg.io.params)
    if cfg.io.backend == "serial-gpio":
        # A GPIO pin is an output only when told: the go lines are this module's outputs.
        params.setdefault("outputs", [r.io.go for r in cfg.robots if r.io is not None])
    return make_backend(cfg.io.backend, **params)
