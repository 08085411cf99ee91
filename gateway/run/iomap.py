"""The cell's I/O module as the handshake uses it: which lines are whose, and its backend."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from drivers.io import make_backend
from drivers.io.base import IoBackend
from gateway.config import CellConfig, GoKind
from protocol.errors import CellsyncError


def parity(k: int) -> bool:
    return k % 2 == 1


@dataclass(frozen=True)
class IoMap:
    """Which module lines are whose: go outputs form one contiguous range, written in one
    request; each robot has two go lines (PROTOCOL.md 6.5): A, the release pulse (raised
    by every release, cleared GO_PULSE_S later: one rising edge per release on one line,
    the one fast input a V+ system connects to an interrupt [REL 12.4, INT.EVENT]), and
    B, the parity of the released unit as a level (what a controller that polls reads)."""

    robots: tuple[str, ...]
    go_first: int
    go_count: int
    done_first: int
    done_count: int
    done_offset: Mapping[str, int]  # robot -> index in a read of the done range
    go_offset: Mapping[str, tuple[int, int]]  # robot -> (A, B) indices in the go range
    pulsed: bool = True  # some robot's go inputs are fast: each pulse on A is cleared

    def go_levels(self, k: int, raised: bool = False) -> list[bool]:
        """The go range's levels once unit k is released (k = 0: before the first
        release): B shows parity(k); A is on while the release pulse is ``raised``."""
        levels = [False] * self.go_count
        for a, b in self.go_offset.values():
            levels[a], levels[b] = raised and k > 0, parity(k)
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
            go_first=go_first,
            go_count=max(gos) - go_first + 1,
            done_first=first,
            done_count=max(dones) - first + 1,
            done_offset={name: io.done - first for name, io in wired},
            go_offset={name: (io.go[0] - go_first, io.go[1] - go_first) for name, io in wired},
            pulsed=any(io.go_kind is GoKind.FAST for _, io in wired),
        )


def make_io(cfg: CellConfig) -> IoBackend:
    """The cell's I/O backend, configured from the cell file and its I/O map."""
    if cfg.io is None:
        raise CellsyncError(f"{cfg.source}: no [io] module configured")
    params = dict(cfg.io.params)
    if cfg.io.backend == "serial-gpio":
        # A GPIO pin is an output only when told: the go lines are this module's outputs.
        params.setdefault("outputs", [n for r in cfg.robots if r.io is not None for n in r.io.go])
    return make_backend(cfg.io.backend, **params)
