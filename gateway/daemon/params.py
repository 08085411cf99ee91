"""Reading a control API request's params: each check names the key that is wrong.

Every request is validated completely by these before anything is sent to a controller.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from typing import Any

from gateway.errors import ApiCode, ApiError


def number(params: dict[str, Any], key: str) -> float:
    v = params.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ApiError(ApiCode.BAD_REQUEST, f"{key} must be a finite number, got {v!r}")
    return float(v)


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
    """The "robots" a request names (none: every robot), each one of this cell."""
    names = params.get("robots") or list(known)
    if not isinstance(names, list) or not all(isinstance(r, str) and r in known for r in names):
        raise ApiError(ApiCode.BAD_REQUEST, f"robots: some of {', '.join(known)}")
    return names
