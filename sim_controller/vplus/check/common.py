"""What the analyses share: a problem, the walks they make, constants read from the tree."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

from sim_controller.vplus import syntax as s
from sim_controller.vplus.library import CONSTANTS


@dataclass(frozen=True, order=True)
class Problem:
    file: str
    line: int
    message: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.message}"


Programs = dict[str, s.Program]

# What a statement reads (syntax.expressions: the one walk, over the nodes' fields).
exprs = s.expressions


def calls(prog: s.Program) -> Iterator[tuple[str, int, str]]:
    """(kind, line, program) for every CALL, EXECUTE and REACTE."""
    for st in s.walk(prog.body):
        if isinstance(st, s.CallStmt):
            yield "CALL", st.line, st.program
        elif isinstance(st, s.Instr) and st.name in ("execute", "reacte"):
            for it in st.items:
                for t in it.terms if it else ():
                    if isinstance(t, s.Func) or (isinstance(t, s.Var) and t.name not in CONSTANTS):
                        yield st.name.upper(), st.line, t.name


def declared(prog: s.Program, scopes: tuple[str, ...]) -> set[str]:
    """The names a program declares in these scopes ("auto", "local", "global")."""
    out: set[str] = set()
    for st in s.walk(prog.body):
        if isinstance(st, s.Decl) and st.scope in scopes:
            out |= {v.name for v, _ in st.items}
    return out


def local_names(prog: s.Program) -> set[str]:
    """A program's own variables: its parameters, its AUTO and LOCAL declarations."""
    return {p.var.name for p in prog.params} | declared(prog, ("auto", "local"))


def base_name(t: s.Var | s.Index) -> str:
    """The variable a target names (an element's array)."""
    return t.name if isinstance(t, s.Var) else t.var.name


def target_name(t: s.Var | s.Index) -> str:
    """A target as the flow analysis keys it: a variable, or ``name[]`` for an array."""
    return t.name if isinstance(t, s.Var) else t.var.name + "[]"


def const(e: object) -> float | None:
    """A constant expression's value (a number, negated or in parentheses), or None."""
    if isinstance(e, s.Num):
        return e.value
    if isinstance(e, s.Unary) and e.op == "-" and isinstance(e.operand, s.Num):
        return -e.operand.value
    if isinstance(e, s.Paren):
        return const(e.inner)
    return None


def const_index(x: s.Index) -> int | None:
    if len(x.index) != 1:
        return None
    c = const(x.index[0])
    return int(c) if c is not None else None
