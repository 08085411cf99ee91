"""Taught positions: where the robots stood, under a name, in the state directory.

One JSON file (taught.json), rewritten atomically on every change, so a crash leaves the
old file or the new one, never half of one. What `cellsync teach` records and lists.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from gateway.errors import ApiCode, ApiError

_NAME = re.compile(r"[A-Za-z0-9_-]+\Z")  # a name is one word of letters, digits, - and _


class TaughtPositions:
    def __init__(self, path: Path) -> None:
        self.path = path

    @staticmethod
    def check_name(name: object) -> str:
        if not (isinstance(name, str) and _NAME.match(name)):
            raise ApiError(ApiCode.BAD_REQUEST, f"name: letters, digits, '-' and '_', got {name!r}")
        return name

    def all(self) -> dict[str, Any]:
        """Every name: {robot: {"pose", "joints", "at"}}."""
        try:
            data: dict[str, Any] = json.loads(self.path.read_text())
        except FileNotFoundError:
            return {}
        return data

    def record(self, name: str, robots: dict[str, Any]) -> None:
        """Keep ``robots`` (robot -> its pose, joints and time) under ``name``."""
        taught = self.all()
        taught[name] = robots
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(taught, indent=1, sort_keys=True))
        tmp.replace(self.path)  # atomic: a crash leaves the old file or the new
