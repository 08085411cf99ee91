"""packaging/cellsync.1, the man page, generated from the `cellsync` parser by
argparse-manpage (the test extra): run it after a change to the commands,

    .venv/bin/python packaging/manpage.py

and tests/test_packaging.py checks that the page is current. Its date is the release's
(RELEASED, also in CHANGELOG.md): the page is the same wherever it is made.
"""

from __future__ import annotations

import datetime
import os
import sys
from importlib import metadata
from pathlib import Path

RELEASED = datetime.date(2026, 12, 22)  # the version's release date (CHANGELOG.md)
PAGE = Path(__file__).with_name("cellsync.1")


def generate(out: Path) -> None:
    from argparse_manpage.cli import main

    epoch = datetime.datetime(*RELEASED.timetuple()[:3], tzinfo=datetime.UTC).timestamp()
    os.environ["SOURCE_DATE_EPOCH"] = str(int(epoch))
    argv = sys.argv
    sys.argv = [
        "argparse-manpage",
        "--module", "gateway.cli.main", "--function", "parser",
        "--project-name", "cellsync", "--prog", "cellsync",
        "--version", metadata.version("cellsync"),
        "--description", "synchronized motion for two Cobra s600 robots (not a safety device)",
        "--manual-title", "cellsync manual",
        "--output", str(out),
    ]
    try:
        main()
    finally:
        sys.argv = argv


if __name__ == "__main__":
    generate(Path(sys.argv[1]) if len(sys.argv) > 1 else PAGE)
