"""Structural checks of the V+ programs until the simulator can execute them.

Each program is balanced (.PROGRAM/.END, IF/WHILE/FOR/CASE ... END, DO ... UNTIL), every
CALLed or EXECUTEd program exists, every program says what it does, and the request
dispatcher handles every verb the gateway sends.
"""

from __future__ import annotations

import re
from importlib import resources

import pytest

from protocol import messages as m

FILES = sorted(
    (f.name, f.read_text("utf-8"))
    for f in resources.files("protocol").joinpath("vplus").iterdir()
    if f.name.endswith(".v2")
)


def _programs() -> dict[str, list[str]]:
    progs: dict[str, list[str]] = {}
    for fname, text in FILES:
        current: str | None = None
        for raw in text.splitlines():
            line = raw.split(";", 1)[0].strip() if not raw.strip().startswith(";") else ""
            head = re.match(r"\.PROGRAM\s+([a-z][a-z0-9._]*)\s*\(", raw.strip(), re.IGNORECASE)
            if head:
                assert current is None, f"{fname}: .PROGRAM {head[1]} inside {current}"
                current = head[1]
                assert current not in progs, f"{current} defined twice"
                progs[current] = [raw]
                continue
            if raw.strip() == ".END":
                assert current is not None, f"{fname}: .END without .PROGRAM"
                progs[current].append(raw)
                current = None
                continue
            if current is None:
                assert not line, f"{fname}: code outside a program: {raw!r}"
            else:
                progs[current].append(raw)
        assert current is None, f"{fname}: {current} has no .END"
    return progs


PROGRAMS = _programs()


def _code(lines: list[str]) -> list[str]:
    out = []
    for raw in lines[1:-1]:
        s = raw.strip()
        if not s or s.startswith(";"):
            continue
        s = re.sub(r'"[^"]*"', '""', s)  # strings cannot open blocks
        out.append(s.split(";", 1)[0].strip())
    return out


def test_the_programs_exist() -> None:
    assert {"cs.main", "cs.super", "cs.server", "cs.motion", "cs.dispatch", "cs.segment"} <= set(
        PROGRAMS
    )


@pytest.mark.parametrize("name", sorted(PROGRAMS))
def test_blocks_balance(name: str) -> None:
    stack: list[str] = []
    for s in _code(PROGRAMS[name]):
        s = re.sub(r"^\d+\s+", "", s)  # a step label
        word = s.split(" ", 1)[0].upper() if s else ""
        if word == "IF" and s.upper().rstrip().endswith("THEN"):
            stack.append("IF")
        elif word in ("WHILE", "FOR", "CASE") or (word == "DO" and s.upper() == "DO"):
            stack.append(word)
        elif word == "ELSE":
            assert stack and stack[-1] == "IF", f"{name}: ELSE outside IF"
        elif word == "END":
            assert stack, f"{name}: END without a block"
            stack.pop()
        elif word == "UNTIL":
            assert stack and stack[-1] == "DO", f"{name}: UNTIL without DO"
            stack.pop()
    assert not stack, f"{name}: unclosed {stack}"


@pytest.mark.parametrize("name", sorted(PROGRAMS))
def test_every_call_names_a_program_and_declarations_come_first(name: str) -> None:
    seen_code = False
    for s in _code(PROGRAMS[name]):
        for callee in re.findall(r"\b(?:CALL|EXECUTE\s+\d+|REACTE)\s+([a-z][a-z0-9._]*)", s, re.I):
            assert callee in PROGRAMS, f"{name} calls undefined {callee}"
        word = s.split(" ", 1)[0].upper()
        if word in ("AUTO", "LOCAL", "GLOBAL"):
            assert not seen_code, f"{name}: {word} after the first executable line"
        else:
            seen_code = True


@pytest.mark.parametrize("name", sorted(PROGRAMS))
def test_every_program_says_what_it_does(name: str) -> None:
    body = "\n".join(PROGRAMS[name][:6])
    helpers = {"cs.ok"}  # one-line helpers whose name says it
    assert "ABSTRACT:" in body or name in helpers, f"{name} has no ABSTRACT comment"


def test_every_gateway_verb_is_dispatched() -> None:
    text = "\n".join(PROGRAMS["cs.dispatch"] + PROGRAMS["cs.jog"])
    for cls in m.GATEWAY_MESSAGES:
        assert f'"{cls.VERB}"' in text, f"cs.dispatch does not handle {cls.VERB}"


def test_the_segment_loop_breaks_before_it_signals_done() -> None:
    seg = _code(PROGRAMS["cs.segment"])
    moves = next(i for i, s in enumerate(seg) if s.startswith("MOVES"))
    brk = next(i for i, s in enumerate(seg) if s == "BREAK")
    signal = next(i for i, s in enumerate(seg) if s.startswith("SIGNAL"))
    assert moves < brk < signal


def test_lines_fit_a_vplus_editor() -> None:
    for fname, text in FILES:
        for n, line in enumerate(text.splitlines(), 1):
            assert line.isascii(), f"{fname}:{n} is not ASCII"
