"""The cell's I/O module as the handshake uses it: which lines are whose, and its backend."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from drivers.io import make_backend
from drivers.io.base import IoBackend
from gateway.config import CellConfig
from protocol.errors import CellsyncError


def parity(k: int) -> bool:
    return k % 2 == 1


@dataclass(frozen=True)
class IoMap:
    """Which module lines are whose: go outputs form one contiguous range, written in one
    request; each robot has two go lines, A and B, at complementary levels (PROTOCOL.md
    6.5): A shows the parity of the released unit k, B its complement, so every release
    is a rising edge on exactly one line of each robot (A for odd k, B for even k)."""

    robots: tuple[str, ...]
    go_first: int
    go_count: int
    done_first: int
    done_count: int
    done_offset: Mapping[str, int]  # robot -> index in a read of the done range
    go_offset: Mapping[str, tuple[int, int]]  # robot -> (A, B) indices in the go range

    def go_levels(self, k: int) -> list[bool]:
        """The go range's levels that release unit k (k = 0: before the first release)."""
        levels = [False] * self.go_count
        for a, b in self.go_offset.values():
            levels[a], levels[b] = parity(k), not parity(k)
        return levels

    @classmethod
    def from_config(cls, cfg: CellConfig) -> IoMap:
        wired = [(r.name, r.io) for r in cfg.robots if r.io is not None]
        if not wired or len(wired) != len(cfg.robots):
            raise CellsyncError(f"{cfg.source}: every robot needs io = {{ go, done }}")
        gos = [n for _, io in wired for n in io.go]
        dones = [io.done for _, io in wired]
        first, go_first = min(dones), min(gos)
        return cls(
            robots=tuple(name for name, _ in wired),
            go_first=go_first, go_count=max(gos) - go_first + 1,
            done_first=first, done_count=max(dones) - first + 1,
            done_offset={name: io.done - first for name, io in wired},
            go_offset={name: (io.go[0] - go_first, io.go[1] - go_first) for name, io in wired},
        )  # fmt: skip


def make_io(cfg: CellConfig) -> IoBackend:
    """The cell's I/O backend, configured from the cell file and its I/O map."""
    if cfg.io is None:
        raise CellsyncError(f"{cfg.source}: no [io] module configured")
    params = dict(cfg.io.params)
    if cfg.io.backend == "serial-gpio":
        # A GPIO pin is an output only when told: the go lines are this module's outputs.
        params.setdefault("outputs", [n for r in cfg.robots if r.io is not None for n in r.io.go])
    return make_backend(cfg.io.backend, **params)
