"""The shapes compiled code takes, shared by the compiler and the instruction library.

An evaluator (Ev) computes an expression's value in a frame; an op runs one statement and
returns None, or a Block when the task must wait. Builder is what a library entry may ask
of the compiler while it compiles its instruction or function.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from sim_controller.vplus import syntax as s
from sim_controller.vplus.machine import Block, Frame, Ref

Ev = Callable[[Frame], Any]
Op = Callable[[Frame], Block | None]


class Builder(Protocol):
    prog: s.Program

    def expr(self, e: s.Expr | s.Format | None) -> Ev: ...

    def store(self, target: s.Var | s.Index) -> Callable[[Frame, Any], None]: ...

    def ref(self, target: s.Var | s.Index) -> Callable[[Frame], Ref]: ...

    def array(self, var: s.Var) -> Callable[[Frame, bool], dict[Any, Any]]: ...

    def key(self, index: tuple[s.Expr, ...]) -> Ev: ...

    def hidden(self) -> str: ...
