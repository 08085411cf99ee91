"""Reading a control API request's params: each check names the key that is wrong.

Every request is validated completely by these before anything is sent to a controller.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from typing import Any

from gateway.errors import ApiCode, ApiError

# SQLite's INTEGER: a journal id outside it is no id at all.
MAX_ID = 2**63 - 1


def number(params: dict[str, Any], key: str) -> float:
    v = params.get(key)
    try:
        ok = not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)
    except OverflowError:  # an integer beyond any float
        ok = False
    if not ok:
        shown = repr(v) if not isinstance(v, int) or abs(v) < 10**20 else "an integer that large"
        raise ApiError(ApiCode.BAD_REQUEST, f"{key} must be a finite number, got {shown}")
    return float(v)  # type: ignore[arg-type]


def identifier(params: dict[str, Any], key: str) -> int:
    """A journal id: a positive integer SQLite can hold."""
    v = params.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_ID:
        shown = repr(v) if not isinstance(v, int) or abs(v) < 10**20 else "an integer that large"
        raise ApiError(ApiCode.BAD_REQUEST, f"{key}: a run id (1 or more), got {shown}")
    return v


def positive(params: dict[str, Any], key: str) -> float:
    v = number(params, key)
    if not v > 0:
        raise ApiError(ApiCode.BAD_REQUEST, f"{key} must be positive, got {v}")
    return v


def vector(params: dict[str, Any], key: str, n: int) -> tuple[float, ...]:
    v = params.get(key)
    if not isinstance(v, list) or len(v) != n:
        raise ApiError(ApiCode.BAD_REQUEST, f"{key}: a list of {n} numbers, got {v!r}")
    return tuple(number({f"{key}[{i}]": x}, f"{key}[{i}]") for i, x in enumerate(v))


def robots(params: dict[str, Any], known: Collection[str]) -> list[str]:
    """The "robots" a request names, each one of this cell; absent, null or [] is every
    robot (0, false or "" is not: they are refused, never read as "all")."""
    names = params.get("robots")
    if names is None or names == []:
        return list(known)
    if not isinstance(names, list) or not all(isinstance(r, str) and r in known for r in names):
        raise ApiError(
            ApiCode.BAD_REQUEST, f"robots: a list of some of {', '.join(known)}, got {names!r}"
        )
    return names
