"""What ships with the package besides the code: the man page made from the parser, the
changelog's entry for this version, the install script's shape."""

from __future__ import annotations

import re
import runpy
import subprocess
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGING = ROOT / "packaging"


def test_the_man_page_is_the_parsers_current_one(tmp_path: Path) -> None:
    generate = runpy.run_path(str(PACKAGING / "manpage.py"))["generate"]
    fresh = tmp_path / "cellsync.1"
    generate(fresh)
    shipped = (PACKAGING / "cellsync.1").read_text()
    # (after a change to the commands: .venv/bin/python packaging/manpage.py)
    assert fresh.read_text() == shipped
    for command in ("demo", "serve", "status", "jog", "run", "vplus"):
        assert f"\\fBcellsync\\fR \\fI\\,{command}\\/\\fR" in shipped, command


def test_the_man_page_renders_without_a_warning() -> None:
    out = subprocess.run(
        ["groff", "-man", "-Tutf8", "-ww", "-z", str(PACKAGING / "cellsync.1")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0 and out.stderr == "", out.stderr


def test_the_changelog_has_this_version_and_the_man_pages_date() -> None:
    text = (ROOT / "CHANGELOG.md").read_text()
    version = metadata.version("cellsync")
    entry = re.search(rf"^## {re.escape(version)} \((\d{{4}}-\d{{2}}-\d{{2}})\)$", text, re.M)
    assert entry is not None, f"CHANGELOG.md has no entry for {version}"
    released = runpy.run_path(str(PACKAGING / "manpage.py"))["RELEASED"]
    assert entry.group(1) == released.isoformat()


def test_the_install_script_is_valid_bash_and_installs_the_shipped_unit() -> None:
    script = PACKAGING / "install.sh"
    assert subprocess.run(["bash", "-n", str(script)], check=False).returncode == 0
    text = script.read_text()
    assert 'install -m 0644 "$here/cellsync.service" "$unit"' in text
    unit = (PACKAGING / "cellsync.service").read_text()
    assert "ExecStart=/usr/bin/cellsync serve --config /etc/cellsync/cell.toml" in unit
    assert 'ln -sfn /opt/cellsync/bin/cellsync "$root/usr/bin/cellsync"' in text
