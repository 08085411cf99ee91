"""The checks of one program at a time: missing programs and labels, reserved words used
as names, instructions and functions the simulator does not know."""

from __future__ import annotations

from sim_controller.vplus import syntax as s
from sim_controller.vplus.check.common import Problem, Programs, calls, exprs
from sim_controller.vplus.library import FUNCTIONS, INSTRUCTIONS
from sim_controller.vplus.loader import reserved_problems


def reserved(prog: s.Program) -> list[Problem]:
    """Reserved words used as variable names [UG p.99] (the loader refuses them too)."""
    return [Problem(prog.file, line, msg) for line, msg in reserved_problems(prog)]


def missing(prog: s.Program, programs: Programs) -> list[Problem]:
    """CALL, EXECUTE and REACTE of programs that do not exist; GOTO to a missing label."""
    out = []
    for kind, line, name in calls(prog):
        if name not in programs:
            out.append(Problem(prog.file, line, f"{kind} {name}: no such program"))
    labels = {st.number for st in s.walk(prog.body) if isinstance(st, s.Label)}
    for st in s.walk(prog.body):
        if isinstance(st, s.Goto | s.IfGoto) and st.label not in labels:
            out.append(Problem(prog.file, st.line, f"GOTO {st.label}: no such step label"))
    return out


def unknown_words(prog: s.Program, programs: Programs) -> list[Problem]:
    """Instructions and functions the simulator cannot run (V+ may know them)."""
    out = []
    for st in s.walk(prog.body):
        if isinstance(st, s.Instr) and st.name not in INSTRUCTIONS:
            out.append(Problem(prog.file, st.line, f"{st.name.upper()}: unknown instruction"))
        if isinstance(st, s.Instr) and st.name == "execute":
            continue  # its program() is a program, not a function
        for e in exprs(st):
            if isinstance(e, s.Func) and e.name not in FUNCTIONS:
                out.append(Problem(prog.file, e.line, f"{e.name.upper()}(): unknown function"))
    return out
