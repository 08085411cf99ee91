"""`cellsync vplus check` and `cellsync vplus export`, as an integrator runs them."""

from __future__ import annotations

import json
from pathlib import Path

from gateway import config
from tests.support import cellsync

SHIPPED = sorted(str(p) for p in Path("protocol/vplus").glob("*.v2"))
OLD = sorted(str(p) for p in (Path(__file__).parent / "old_vplus").glob("*.v2"))


def test_the_shipped_programs_check_clean() -> None:
    out = cellsync("vplus", "check", *SHIPPED)
    assert (out.returncode, out.stdout, out.stderr) == (0, "", "")


def test_the_old_programs_show_each_kind_of_defect_with_file_and_line() -> None:
    out = cellsync("vplus", "check", "--json", *OLD)
    assert out.returncode == 1
    found = json.loads(out.stdout)
    messages = [(Path(p["file"]).name, p["message"]) for p in found]
    assert ("cs_server.v2", "ok can be read before it is set") in messages
    assert ("cs_server.v2", "$tok[3] can be read before it is set") in messages
    assert any(m.startswith("array pt.x[] is extended at run time by task 1") for _, m in messages)
    assert any(m.startswith("global run.phase is written by task") for _, m in messages)
    assert any("129 characters" in m for _, m in messages)  # a 128-character line + LF
    text = cellsync("vplus", "check", *OLD).stdout.splitlines()
    assert all(line.split(":")[1].isdigit() for line in text)  # file:line: message


def test_syntax_only_accepts_programs_the_full_check_refuses(tmp_path: Path) -> None:
    other = tmp_path / "theirs.v2"
    other.write_text(
        ".PROGRAM their.prog()\n    AUTO value\n    CALL nowhere()\n    WELD 3\n.END\n"
    )
    assert cellsync("vplus", "check", "--syntax", str(other)).returncode == 0
    full = cellsync("vplus", "check", str(other))
    assert full.returncode == 1
    assert f"{other}:2: 'value' is a reserved word" in full.stdout
    assert f"{other}:3: CALL nowhere: no such program" in full.stdout
    assert f"{other}:4: WELD: unknown instruction" in full.stdout
    broken = tmp_path / "broken.v2"
    broken.write_text(".PROGRAM b()\n    IF x THEN\n.END\n")
    out = cellsync("vplus", "check", "--syntax", str(broken))
    assert out.returncode == 1 and out.stdout.startswith(f"{broken}:3: unexpected")
    assert "Traceback" not in out.stdout + out.stderr


def test_export_fills_one_robots_configuration_from_the_cell_file(tmp_path: Path) -> None:
    target = tmp_path / "r2.v2"
    out = cellsync("vplus", "export", "--robot", "r2", "-o", str(target), "--json")
    assert out.returncode == 0, out.stdout + out.stderr
    text = target.read_text()
    assert '$cs.robot = "r2"' in text and "cs.port = 47102" in text
    assert cellsync("vplus", "check", str(target)).returncode == 0
    bad = cellsync("vplus", "export", "--robot", "r9", "-o", str(tmp_path / "x.v2"))
    assert bad.returncode != 0 and "r9" in bad.stdout + bad.stderr


def test_export_writes_the_go_lines_and_their_kind(tmp_path: Path) -> None:
    sim = (Path(config.__file__).parent / "examples" / "sim-cell.toml").read_text()
    regular = tmp_path / "regular.toml"
    regular.write_text(sim.replace('go_inputs = [1001, 1002], go_kind = "fast"',
                                   'go_inputs = [1005, 1007], go_kind = "regular"'))  # fmt: skip
    for cell, want in ((None, ("1001", "1002", "-1")), (regular, ("1005", "1007", "0"))):
        target = tmp_path / "r1.v2"
        args = ["vplus", "export", "--robot", "r1", "-o", str(target)]
        out = cellsync(*args, *(["--config", str(cell)] if cell else []))
        assert out.returncode == 0, out.stdout + out.stderr
        text = target.read_text()
        a, b, fast = want
        assert f"cs.go.a = {a} " in text and f"cs.go.b = {b} " in text
        assert f"cs.go.fast = {fast} " in text and "cs.done.out = 1 " in text


def test_constructs_of_public_v_plus_code_parse_and_check() -> None:
    """Labels alone on a line, WAIT n, SIGNAL (n), ACCEL (1) a, d, LOCAL #points, 1E-03,
    $LNGB: forms that public V+ servers derived from Adept's code use."""
    sample = str(Path(__file__).parent / "public_constructs.v2")
    assert cellsync("vplus", "check", "--syntax", sample).returncode == 0
    out = cellsync("vplus", "check", sample)
    assert (out.returncode, out.stdout) == (0, "")
