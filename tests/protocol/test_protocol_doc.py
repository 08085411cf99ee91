"""PROTOCOL.md is a contract: every example parses, and its tables match the code."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import protocol
from protocol import codec
from protocol import messages as m
from protocol.checksum import point_lines_checksum
from protocol.messages import ErrorCode, Role, StateFlag

DOC = Path(protocol.__file__).with_name("PROTOCOL.md").read_text("utf-8")
EXAMPLES = [
    (Role.GATEWAY if d == "G" else Role.CONTROLLER, line)
    for d, line in re.findall(r"^([GC])> (.*)$", DOC, re.MULTILINE)
]


def test_the_spec_has_examples() -> None:
    assert len(EXAMPLES) > 30


@pytest.mark.parametrize(("sender", "line"), EXAMPLES, ids=[line for _, line in EXAMPLES])
def test_every_example_parses_from_its_sender(sender: Role, line: str) -> None:
    msg = codec.decode(line.encode("ascii"), sender)
    assert msg.SENDER is sender


def test_every_verb_has_an_example_and_its_exact_fields_in_the_reference() -> None:
    shown = {codec.decode(line.encode(), s).VERB for s, line in EXAMPLES}
    for cls in m.ALL_MESSAGES:
        assert cls.VERB in shown, f"{cls.VERB} has no example"
        row = f"`{cls.VERB} {' '.join(codec.field_kinds(cls))}`"
        assert row in DOC, f"the reference does not show {row}"


def test_the_loaded_example_carries_the_true_checksum_of_the_pt_examples() -> None:
    pts = [line for s, line in EXAMPLES if line.startswith("PT 42 ")]
    loaded = next(line for _, line in EXAMPLES if line.startswith("LOADED 4 42 "))
    msg = codec.decode(loaded.encode(), Role.CONTROLLER)
    assert isinstance(msg, m.Loaded)
    assert msg.count == len(pts)
    assert (msg.sum_a, msg.sum_b) == point_lines_checksum(p.encode() + b"\n" for p in pts)


def test_the_error_code_table_is_the_enum() -> None:
    rows = dict(re.findall(r"^\| (\d+) \| ([A-Z_]+) \|", DOC, re.MULTILINE))
    documented = {int(k): v for k, v in rows.items()}
    assert documented == {c.value: c.name for c in ErrorCode if c is not ErrorCode.NONE}


def test_the_flags_table_is_the_enum() -> None:
    rows = re.findall(r"^\| (\d+) \| (\d+) \| ([A-Z]+) \|", DOC, re.MULTILINE)
    assert {name: int(value) for _, value, name in rows} == {f.name: f.value for f in StateFlag}
    assert all(int(v) == 1 << int(b) for b, v, _ in rows)


def test_the_line_cap_in_the_spec_is_the_codec_cap() -> None:
    assert f"**{m.MAX_LINE} bytes**" in DOC
