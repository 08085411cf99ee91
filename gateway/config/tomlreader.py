"""Reading a parsed TOML document with every problem collected, each naming its key.

Validation collects instead of stopping at the first error, so that an integrator fixes a
file in one pass. Unknown keys are problems too: a misspelt key that is silently ignored
leaves a default in force that nobody chose.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from gateway.errors import ConfigError

T = TypeVar("T")


def read(
    source: str | Path,
    read_doc: Callable[[Reader, dict[str, Any]], T | None],
    text: str | None = None,
) -> T:
    """A TOML file (or ``text`` under the name ``source``) read by ``read_doc``; ConfigError
    with every problem it found, each naming its key."""
    doc = read_toml(source) if text is None else parse_toml(text, str(source))
    r = Reader()
    built = read_doc(r, doc)
    if r.problems:
        raise ConfigError(str(source), r.problems)
    assert built is not None  # a reader returns None only with a problem recorded
    return built


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a document; ConfigError (naming the file) if unreadable or invalid."""
    return parse_toml(read_text(path), str(path))


def read_text(path: str | Path) -> str:
    """A configuration file's text; ConfigError (naming the file) if it cannot be read."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), [f"cannot read: {exc.strerror}"]) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), [f"not UTF-8 text: byte {exc.start}: {exc.reason}"]) from None


def parse_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, [f"not valid TOML: {exc}"]) from None
    except RecursionError:  # arrays or tables nested thousands deep: no cell file is
        raise ConfigError(source, ["not a cell or move file: nested too deeply"]) from None


class Reader:
    def __init__(self) -> None:
        self.problems: list[str] = []

    def fail(self, key: str, what: str) -> None:
        self.problems.append(f"{key}: {what}")

    def table(self, data: Any, key: str, allowed: set[str]) -> dict[str, Any]:
        if not isinstance(data, dict):
            self.fail(key, f"must be a table, got {_kind(data)}")
            return {}
        for extra in sorted(set(data) - allowed):
            self.fail(
                f"{key}.{extra}" if key else extra, "unknown key" + _did_you_mean(extra, allowed)
            )
        return data

    def get(
        self,
        t: dict[str, Any],
        key: str,
        path: str,
        default: Any = ...,
    ) -> Any:
        if key in t:
            return t[key]
        if default is ...:
            self.fail(path, "is required")
            return None
        return default

    def string(self, t: dict[str, Any], key: str, path: str, default: Any = ...) -> str:
        v = self.get(t, key, path, default)
        if v is None:
            return ""
        if not isinstance(v, str) or not v:
            self.fail(path, f"must be a non-empty string, got {_kind(v)}")
            return ""
        return v

    def boolean(self, t: dict[str, Any], key: str, path: str, default: bool) -> bool:
        v = self.get(t, key, path, default)
        if not isinstance(v, bool):
            self.fail(path, f"must be true or false, got {_kind(v)}")
            return default
        return v

    def number(
        self,
        t: dict[str, Any],
        key: str,
        path: str,
        default: Any = ...,
        lo: float = -math.inf,
        hi: float = math.inf,
        positive: bool = False,
    ) -> float:
        v = self.get(t, key, path, default)
        return self.check_number(v, path, lo, hi, positive)

    def check_number(
        self,
        v: Any,
        path: str,
        lo: float = -math.inf,
        hi: float = math.inf,
        positive: bool = False,
    ) -> float:
        if v is None:
            return math.nan
        if isinstance(v, bool) or not isinstance(v, int | float):
            self.fail(path, f"must be a number, got {_kind(v)}")
            return math.nan
        f = float(v)
        if not math.isfinite(f):
            self.fail(path, f"must be finite, got {v}")
        elif positive and f <= 0:
            self.fail(path, f"must be greater than 0, got {v}")
        elif not lo <= f <= hi:
            self.fail(path, f"must be within {lo:g}..{hi:g}, got {v}")
        return f

    def integer(
        self,
        t: dict[str, Any],
        key: str,
        path: str,
        default: Any = ...,
        lo: int = 0,
        hi: int = 2**31,
    ) -> int:
        v = self.get(t, key, path, default)
        if v is None:
            return 0
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(path, f"must be an integer, got {_kind(v)}")
            return 0
        if not lo <= v <= hi:
            self.fail(path, f"must be within {lo}..{hi}, got {v}")
        return v

    def vector(
        self,
        t: dict[str, Any],
        key: str,
        path: str,
        n: int,
        default: Any = ...,
        positive: bool = False,
    ) -> tuple[float, ...]:
        v = self.get(t, key, path, default)
        if v is None:
            return (math.nan,) * n
        if not isinstance(v, list | tuple) or len(v) != n:
            self.fail(path, f"must be a list of {n} numbers, got {_kind(v)}")
            return (math.nan,) * n
        return tuple(
            self.check_number(x, f"{path}[{i}]", positive=positive) for i, x in enumerate(v)
        )

    def choice(
        self, t: dict[str, Any], key: str, path: str, choices: tuple[str, ...], default: Any = ...
    ) -> str:
        v = self.string(t, key, path, default)
        if v and v not in choices:
            self.fail(path, f"must be one of {', '.join(choices)}, got {v!r}")
        return v


def table_list(r: Reader, top: dict[str, Any], key: str, required: bool = True) -> list[Any]:
    """An array of tables ([[key]]): a problem if it is missing (unless not required) or is
    anything else."""
    v = r.get(top, key, key, ... if required else None)
    if v is None:
        return []
    if not isinstance(v, list):
        r.fail(key, f"must be a list of [[{key}]] tables")
        return []
    return v


def _did_you_mean(key: str, allowed: set[str]) -> str:
    """``; did you mean 'alpha'?`` for a key one slip away from a known one (difflib's
    ratio, the threshold its get_close_matches uses by default), else nothing."""
    close = difflib.get_close_matches(str(key), sorted(allowed), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def _kind(v: Any) -> str:
    if isinstance(v, dict):
        return "a table"
    if isinstance(v, list):
        return f"a list of {len(v)}"
    return f"{type(v).__name__} {v!r}"
