"""The one walk over the V+ syntax tree (syntax.children, walk, expressions) and the
visitors on it: a node kind or a field added to the tree is seen by every pass."""

from __future__ import annotations

import typing

import pytest

from sim_controller.vplus import syntax as s
from sim_controller.vplus.compiler import Compiler

NODES = [c for c in vars(s).values() if isinstance(c, type) and issubclass(c, s.Node)]
STATEMENTS = [c for c in NODES if issubclass(c, s.Stmt) and c is not s.Stmt]
EXPRESSIONS = [c for c in NODES if not issubclass(c, s.Stmt) and c is not s.Node]


@pytest.mark.parametrize("kind", STATEMENTS, ids=lambda c: c.__name__)
def test_the_compiler_compiles_every_statement_kind(kind: type) -> None:
    assert callable(getattr(Compiler, "st_" + kind.__name__, None))


@pytest.mark.parametrize("kind", EXPRESSIONS, ids=lambda c: c.__name__)
def test_the_compiler_evaluates_every_expression_kind(kind: type) -> None:
    assert callable(getattr(Compiler, "ex_" + kind.__name__, None))


PROGRAM = """\
.PROGRAM t.main(a, $b, c[])
    AUTO REAL i, grid[3]
    FOR i = 1 TO a STEP 2
        grid[i] = SHIFT(here BY i, 2, 0) + -i
        IF i > 2 THEN
            CALL t.sub(grid[], $b + $MID($b, 1, 2))
        ELSE
            TYPE /F8.3, i, "x"
        END
    END
    CASE a OF
      VALUE 1, 2:
        c[1] = (a)
      ANY
        GOTO 10
    END
10  WHILE a < 3 DO
        a = a + 1
    END
    DO
        a = a - 1
    UNTIL a <= 0
.END
.PROGRAM t.sub(x[], $y)
    RETURN
.END
"""


def _fields_with_nodes(node: object) -> list[object]:
    """Every node an object holds, looked into tuples: read from its attributes (not from
    dataclasses.fields, which the walk uses)."""
    out: list[object] = []

    def look(v: object) -> None:
        if isinstance(v, s.Node | s.Item | s.Param):
            out.append(v)
        elif isinstance(v, tuple):
            for x in v:
                look(x)

    for v in vars(node).values():
        look(v)
    return out


def test_children_are_every_node_in_every_field() -> None:
    prog = s.parse(PROGRAM, "t.v2").programs[0]
    seen = 0
    todo: list[object] = [prog]
    while todo:
        node = todo.pop()
        kids = list(s.children(node))
        assert kids == _fields_with_nodes(node), node
        seen += 1
        todo.extend(kids)
    assert seen > 60  # the program above reaches every kind of field


def test_walk_reaches_every_nested_statement_in_order() -> None:
    prog = s.parse(PROGRAM, "t.v2").programs[0]
    kinds = [type(st).__name__ for st in s.walk(prog.body)]
    assert kinds[:5] == ["Decl", "For", "Assign", "If", "CallStmt"]
    assert {"Instr", "Case", "Goto", "Label", "While", "DoUntil"} <= set(kinds)
    assert kinds.count("Assign") == 4  # grid[i], c[1], and one in each loop


def test_expressions_read_what_a_statement_reads_and_not_its_nested_bodies() -> None:
    prog = s.parse(PROGRAM, "t.v2").programs[0]
    for_loop = next(st for st in prog.body if isinstance(st, s.For))
    names = {e.name for e in s.expressions(for_loop) if isinstance(e, s.Var)}
    assert names == {"i", "a"}  # the loop's variable and bounds, not its body's reads
    decl = prog.body[0]
    assert list(s.expressions(decl)) == []  # a declaration defines; it reads nothing
    assign = for_loop.body[0]
    found = list(s.expressions(assign))
    index = next(e for e in found if isinstance(e, s.Index))
    assert index.var not in found  # an element's array name is not a scalar read
    assert typing.cast(s.Index, index).index[0] in found
