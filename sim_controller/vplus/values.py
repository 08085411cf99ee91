"""V+ values: reals in single precision, strings of at most 128 characters, locations.

Reals are Python floats rounded to single precision when stored in a variable [UG p.102];
expressions are evaluated in double precision (NOT CONFIRMED, see SEMANTICS.md).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from sim_controller.vplus import facts
from sim_controller.vplus.errors import VplusRuntimeError

_F32 = struct.Struct("f")


def single(x: float) -> float:
    """``x`` as a V+ real holds it: IEEE single precision (24-bit mantissa)."""
    if -16777216.0 <= x <= 16777216.0 and x == int(x):
        return x  # an integer of 24 bits or fewer is exact (the common case: counters)
    try:
        return float(_F32.unpack(_F32.pack(x))[0])
    except OverflowError:
        raise VplusRuntimeError(facts.ILLEGAL_VALUE, "*Value out of range*") from None


@dataclass(frozen=True)
class Trans:
    """A location (transformation): x, y, z in mm; yaw, pitch, roll in degrees (Z-Y-Z)."""

    x: float
    y: float
    z: float
    yaw: float
    pitch: float
    roll: float

    def components(self) -> tuple[float, ...]:
        return (self.x, self.y, self.z, self.yaw, self.pitch, self.roll)


@dataclass(frozen=True)
class PPoint:
    """A precision point: joint values (degrees, joint 3 in mm)."""

    joints: tuple[float, ...]


def truth(v: object) -> bool:
    if isinstance(v, float | int):
        return v != 0
    raise VplusRuntimeError(facts.ILLEGAL_VALUE, "*Illegal value*: a real was expected")


def real(v: object) -> float:
    if isinstance(v, float | int) and not isinstance(v, bool):
        return float(v)
    if isinstance(v, bool):  # pragma: no cover - the compiler never yields bools
        return facts.TRUE if v else facts.FALSE
    raise VplusRuntimeError(facts.ILLEGAL_VALUE, "*Illegal value*: a real was expected")


def string(v: object) -> str:
    if isinstance(v, str):
        return v
    raise VplusRuntimeError(facts.ILLEGAL_VALUE, "*Illegal value*: a string was expected")


def checked_string(s: str) -> str:
    if len(s) > facts.MAX_STRING:
        raise VplusRuntimeError(facts.STRING_TOO_LONG, f"*String too long*: {len(s)} characters")
    return s


def boolean(b: bool) -> float:
    return facts.TRUE if b else facts.FALSE
