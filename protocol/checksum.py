"""The point-list checksum that a controller confirms before a run can start.

Adler-32 over the canonical bytes of each held PT line (as ``codec.encode`` writes it:
single spaces, LF-terminated), in index order. Adler-32 needs only additions modulo 65521,
so a V+ program computes it exactly with ordinary reals (every intermediate stays below
2^17), which a CRC's bit operations would not make easy. The controller checksums the
line it received after normalising it (one space between fields, LF terminator), so
both sides agree even if the sender padded with spaces.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable

ADLER_MOD = 65_521
ADLER_START = 1  # Adler-32 of no bytes


def extend(value: int, lines: Iterable[bytes]) -> int:
    """The Adler-32 ``value`` continued over more LF-terminated canonical PT lines."""
    for line in lines:
        value = zlib.adler32(line, value)
    return value


def halves(value: int) -> tuple[int, int]:
    """(A, B) of an Adler-32 value, as LOADED carries them (sum_a, sum_b)."""
    return value & 0xFFFF, value >> 16


def point_lines_checksum(lines: Iterable[bytes]) -> tuple[int, int]:
    """(A, B) over LF-terminated canonical PT lines, in order."""
    return halves(extend(ADLER_START, lines))


def normalise_line(line: bytes) -> bytes:
    """A received line as it is checksummed: single spaces, LF terminated."""
    return b" ".join(line.split()) + b"\n"
