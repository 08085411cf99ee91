"""Syntax tree to ops: each program becomes a flat list of closures with jumps.

Structured statements (IF, WHILE, DO, FOR, CASE) compile to conditional jumps, so GOTO to a
step label works from anywhere in the program, as in V+. Variables are resolved when the
program is compiled: AUTO names and parameters live in the frame, LOCAL names in the task's
copy of the program, every other name is global [UG p.99]. Instructions and functions are
looked up in library.py by name; an unknown one compiles to an op that stops the task with
"*Unknown instruction*" when it is reached (the checker reports it before that).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from sim_controller.vplus import facts, library
from sim_controller.vplus import syntax as s
from sim_controller.vplus.errors import VplusLoadError, VplusRuntimeError
from sim_controller.vplus.machine import Code, Frame, Ref
from sim_controller.vplus.ops import Ev, Op
from sim_controller.vplus.values import PPoint, Trans, boolean, checked_string, single, truth


def undefined(name: str) -> VplusRuntimeError:
    return VplusRuntimeError(facts.UNDEFINED_VALUE, f"*Undefined value* {name}")


def coerce(name: str, v: Any) -> Any:
    """A value as variable ``name`` may hold it (its type is in its sigil or its use)."""
    c = name[0]
    if c == "$":
        if v.__class__ is not str:
            raise VplusRuntimeError(facts.ILLEGAL_VALUE, f"*Illegal value* for {name}")
        return checked_string(v)
    if c == "#":
        if v.__class__ is not PPoint:
            raise VplusRuntimeError(facts.ILLEGAL_VALUE, f"*Illegal value* for {name}")
        return v
    if v.__class__ is float:
        return single(v)
    if v.__class__ is Trans or v.__class__ is int:
        return float(v) if v.__class__ is int else v
    raise VplusRuntimeError(facts.ILLEGAL_VALUE, f"*Illegal value* for {name}")


def _double(name: str, v: Any) -> Any:
    """A value as a DOUBLE variable holds it: a real in double precision."""
    if v.__class__ is float or v.__class__ is int:
        return float(v)
    return coerce(name, v)


class Scope:
    """Where a program's names live."""

    def __init__(self, double_globals: frozenset[str], prog: s.Program) -> None:
        self.auto: set[str] = {p.var.name for p in prog.params}
        self.params = set(self.auto)
        self.local: set[str] = set()
        # names declared DOUBLE: reals kept in double precision, not single [UG p.100]
        self.doubles: set[str] = set(double_globals)
        for st in s.walk(prog.body):
            if isinstance(st, s.Decl):
                names = {v.name for v, _ in st.items}
                if st.scope == "auto":
                    self.auto |= names
                elif st.scope == "local":
                    self.local |= names
                if st.type == "double":
                    self.doubles |= names

    def container(self, name: str) -> Callable[[Frame], dict[str, Any]]:
        if name in self.auto:
            return _frame_vars
        if name in self.local:
            return _frame_locals
        return _machine_globals


def _machine_globals(f: Frame) -> dict[str, Any]:
    return f.task.machine.globals


def _frame_vars(f: Frame) -> dict[str, Any]:
    return f.vars


def _frame_locals(f: Frame) -> dict[str, Any]:
    return f.locals


class Compiler:
    def __init__(self, double_globals: frozenset[str], prog: s.Program) -> None:
        self.lib = library
        self.prog = prog
        self.scope = Scope(double_globals, prog)
        self.code = Code(prog.name, prog.file, prog.params)
        self.labels: dict[int, int] = {}
        # (op index, label, line, the op that jumps to the label's index)
        self.gotos: list[tuple[int, int, int, Callable[[int], Op]]] = []
        self._hidden = 0

    # ---------------------------------------------------------------- output

    def emit(self, op: Op, line: int) -> int:
        self.code.ops.append(op)
        self.code.lines.append(line)
        return len(self.code.ops) - 1

    def here(self) -> int:
        return len(self.code.ops)

    def patch(self, at: int, op: Op) -> None:
        self.code.ops[at] = op

    def hidden(self) -> str:
        self._hidden += 1
        return f" h{self._hidden}"  # a space: no V+ name can collide with it

    def compile(self) -> Code:
        self.block(self.prog.body)
        self.emit(_ret, self.prog.end_line)
        for at, label, line, make in self.gotos:
            if label not in self.labels:
                raise VplusLoadError(self.prog.file, line, f"GOTO {label}: no such step label")
            self.patch(at, make(self.labels[label]))
        return self.code

    # ---------------------------------------------------------------- statements

    def block(self, body: tuple[s.Stmt, ...]) -> None:
        for st in body:
            self.stmt(st)

    def stmt(self, st: s.Stmt) -> None:
        s.dispatch(self, "st_", st)(st)

    def st_Label(self, st: s.Label) -> None:
        if st.number in self.labels:
            raise VplusLoadError(self.prog.file, st.line, f"step label {st.number} twice")
        self.labels[st.number] = self.here()

    def st_Decl(self, st: s.Decl) -> None:
        for var, dims in st.items:
            if len(dims) > facts.MAX_ARRAY_DIMS:
                raise VplusLoadError(self.prog.file, st.line, f"{var.name}: more than 3 dimensions")
            if st.scope == "auto":
                name = var.name
                if dims:
                    self.emit(_declare_array(name), st.line)
                else:
                    self.emit(_forget(name), st.line)

    def st_Assign(self, st: s.Assign) -> None:
        value = self.expr(st.value)
        store = self.store(st.target)

        def op(f: Frame) -> None:
            store(f, value(f))

        self.emit(op, st.line)

    def st_Goto(self, st: s.Goto) -> None:
        at = self.emit(_nop, st.line)
        self.gotos.append((at, st.label, st.line, _jump))

    def st_Return(self, st: s.Return) -> None:
        self.emit(_ret, st.line)

    def st_If(self, st: s.If) -> None:
        cond = self.expr(st.cond)
        at = self.emit(_nop, st.line)
        self.block(st.then)
        if st.orelse:
            skip = self.emit(_nop, st.line)
            self.patch(at, _jump_unless(cond, self.here()))
            self.block(st.orelse)
            self.patch(skip, _jump(self.here()))
        else:
            self.patch(at, _jump_unless(cond, self.here()))

    def st_IfGoto(self, st: s.IfGoto) -> None:
        cond = self.expr(st.cond)
        at = self.emit(_nop, st.line)

        def jump_if(target: int) -> Op:
            def op(f: Frame) -> None:
                if truth(cond(f)):
                    f.pc = target

            return op

        self.gotos.append((at, st.label, st.line, jump_if))

    def st_While(self, st: s.While) -> None:
        cond = self.expr(st.cond)
        top = self.emit(_nop, st.line)
        self.block(st.body)
        self.emit(_jump(top), st.line)
        self.patch(top, _jump_unless(cond, self.here()))

    def st_DoUntil(self, st: s.DoUntil) -> None:
        top = self.here()
        self.block(st.body)
        cond = self.expr(st.cond)
        self.emit(_jump_unless(cond, top), st.cond.line)

    def st_For(self, st: s.For) -> None:
        start, stop = self.expr(st.start), self.expr(st.stop)
        step = self.expr(st.step) if st.step is not None else (lambda f: 1.0)
        store, load = self.store(st.var), self.expr(st.var)
        h_stop, h_step = self.hidden(), self.hidden()

        def init(f: Frame) -> None:
            f.vars[h_stop] = _real(stop(f))
            inc = _real(step(f))
            if inc == 0:
                raise VplusRuntimeError(facts.ILLEGAL_VALUE, "*Illegal value*: STEP 0")
            f.vars[h_step] = inc
            store(f, _real(start(f)))

        self.emit(init, st.line)
        test = self.emit(_nop, st.line)
        self.block(st.body)

        def advance(f: Frame) -> None:
            store(f, _real(load(f)) + f.vars[h_step])

        self.emit(advance, st.line)
        self.emit(_jump(test), st.line)
        end = self.here()

        def check(f: Frame) -> None:
            v, lim, inc = _real(load(f)), f.vars[h_stop], f.vars[h_step]
            if (inc > 0 and v > lim) or (inc < 0 and v < lim):
                f.pc = end

        self.patch(test, check)

    def st_Case(self, st: s.Case) -> None:
        subject = self.expr(st.subject)
        h = self.hidden()

        def hold(f: Frame) -> None:
            f.vars[h] = subject(f)

        self.emit(hold, st.line)
        ends: list[int] = []
        for values, body in st.clauses:
            evs = [self.expr(v) for v in values]
            at = self.emit(_nop, st.line)
            self.block(body)
            ends.append(self.emit(_nop, st.line))
            self.patch(at, _case_test(h, evs, self.here()))
        if st.otherwise is not None:
            self.block(st.otherwise)
        for at in ends:
            self.patch(at, _jump(self.here()))

    def st_CallStmt(self, st: s.CallStmt) -> None:
        name = st.program
        passers = [self.passer(a) for a in st.args]

        def op(f: Frame) -> None:
            code = f.task.machine.programs.get(name)
            if code is None:
                raise VplusRuntimeError(facts.UNKNOWN_INSTRUCTION, f"*Program not found* {name}")
            args = tuple(p(f) if p is not None else None for p in passers)
            frames = f.task.frames
            if len(frames) >= facts.MAX_CALL_DEPTH:
                raise VplusRuntimeError(facts.TOO_MANY_CALLS, "*Too many subroutine calls*")
            frames.append(code.enter(f.task, args))

        self.emit(op, st.line)

    def st_Instr(self, st: s.Instr) -> None:
        build = self.lib.INSTRUCTIONS.get(st.name)
        if build is None:
            self.emit(_unknown(st.name), st.line)
            return
        self.emit(build(self, st), st.line)

    # ---------------------------------------------------------------- arguments

    def passer(self, a: s.Expr | s.ArrayRef | None) -> Ev | None:
        """How a CALL argument is passed: a variable or an array by reference, any other
        expression by value [UG: CALL]."""
        if a is None:
            return None
        if isinstance(a, s.ArrayRef):
            get = self.scope.container(a.var.name)
            name = a.var.name

            def arr(f: Frame) -> Any:
                c = get(f)
                v = c.get(name)
                if v is None:
                    v = c[name] = {}
                if v.__class__ is Ref:
                    return v.get()
                return v

            return arr
        if isinstance(a, s.Var) and a.name not in self.lib.CONSTANTS:
            return self.ref(a)
        if isinstance(a, s.Index):
            return self.ref(a)
        return self.expr(a)

    def ref(self, target: s.Var | s.Index) -> Ev:
        if isinstance(target, s.Var):
            get = self.scope.container(target.name)
            name = target.name

            def var_ref(f: Frame) -> Ref:
                c = get(f)
                v = c.get(name)
                if v.__class__ is Ref:
                    return v
                return Ref(c, name)

            return var_ref
        array = self.array(target.var)
        key = self.key(target.index)

        def el_ref(f: Frame) -> Ref:
            return Ref(array(f, True), key(f))

        return el_ref

    # ---------------------------------------------------------------- variables

    def array(self, var: s.Var) -> Callable[[Frame, bool], dict[Any, Any]]:
        get = self.scope.container(var.name)
        name = var.name

        def arr(f: Frame, create: bool) -> dict[Any, Any]:
            c = get(f)
            v = c.get(name)
            if v is None:
                if not create:
                    raise undefined(name + "[]")
                v = c[name] = {}
            elif v.__class__ is Ref:
                v = v.get()
            if v.__class__ is not dict:
                raise VplusRuntimeError(facts.ILLEGAL_VALUE, f"*Illegal value* {name} is no array")
            return v

        return arr

    def key(self, index: tuple[s.Expr, ...]) -> Ev:
        evs = [self.expr(e) for e in index]
        if len(evs) == 1:
            e0 = evs[0]

            def k1(f: Frame) -> int:
                return _index(e0(f))

            return k1

        def kn(f: Frame) -> tuple[int, ...]:
            return tuple(_index(e(f)) for e in evs)

        return kn

    def store(self, target: s.Var | s.Index) -> Callable[[Frame, Any], None]:
        if isinstance(target, s.Var):
            name = target.name
            if name in self.lib.CONSTANTS:
                raise VplusLoadError(self.prog.file, target.line, f"cannot assign to {name}")
            real_var = name[0] not in "$#"
            double = name in self.scope.doubles
            if name in self.scope.auto and name not in self.scope.params:
                if real_var and double:

                    def set_auto_double(f: Frame, v: Any) -> None:
                        f.vars[name] = _double(name, v)

                    return set_auto_double
                if real_var:

                    def set_auto(f: Frame, v: Any) -> None:
                        if v.__class__ is float:
                            f.vars[name] = single(v)
                        else:
                            f.vars[name] = coerce(name, v)

                    return set_auto

                def set_auto_any(f: Frame, v: Any) -> None:
                    f.vars[name] = coerce(name, v)

                return set_auto_any
            get = self.scope.container(name)

            store = _double if double and real_var else coerce

            def set_var(f: Frame, v: Any) -> None:
                c = get(f)
                cur = c.get(name)
                if cur.__class__ is Ref:
                    cur.set(store(name, v))
                else:
                    c[name] = store(name, v)

            return set_var
        array = self.array(target.var)
        key = self.key(target.index)
        vname = target.var.name
        if self._is_global(vname):
            one = self.expr(target.index[0]) if len(target.index) == 1 else None

            def set_global_el(f: Frame, v: Any) -> None:
                # the common case (a global array that exists, one index) inline: a
                # controller's start sizes six 2,000-point arrays element by element
                arr = f.task.machine.globals.get(vname)
                if arr.__class__ is not dict:
                    arr = array(f, True)  # made, found through a reference, or an error
                k = _index(one(f)) if one is not None else key(f)
                if k not in arr:
                    readers = f.task.machine.array_readers.get(vname)
                    if readers and (len(readers) > 1 or f.task.number not in readers):
                        # "extending a global array from one task while another task reads
                        # it can crash the system" [UG p.105]: the simulator stops the writer
                        raise VplusRuntimeError(
                            facts.ARRAY_INDEX,
                            f"*Array extended while another task uses it* {vname}[{k}]",
                        )
                arr[k] = coerce(vname, v)

            return set_global_el

        def set_el(f: Frame, v: Any) -> None:
            array(f, True)[key(f)] = coerce(vname, v)

        return set_el

    def _is_global(self, name: str) -> bool:
        return name not in self.scope.auto and name not in self.scope.local

    # ---------------------------------------------------------------- expressions

    def expr(self, e: s.Expr | s.Format | None) -> Ev:
        if e is None:
            raise VplusLoadError(self.prog.file, 0, "an expression is missing")
        ev: Ev = s.dispatch(self, "ex_", e)(e)
        return ev

    def ex_Num(self, e: s.Num) -> Ev:
        v = e.value
        return lambda f: v

    def ex_Str(self, e: s.Str) -> Ev:
        v = e.value
        if len(v) > facts.MAX_STRING:
            raise VplusLoadError(self.prog.file, e.line, "string constant over 128 characters")
        return lambda f: v

    def ex_Paren(self, e: s.Paren) -> Ev:
        return self.expr(e.inner)

    def ex_Format(self, e: s.Format) -> Ev:
        raise VplusLoadError(self.prog.file, e.line, f"format /{e.spec} outside an I/O item")

    def ex_Var(self, e: s.Var) -> Ev:
        name = e.name
        if name in self.lib.CONSTANTS:
            v = self.lib.CONSTANTS[name]
            return lambda f: v
        if name in self.scope.auto and name not in self.scope.params:

            def read_auto(f: Frame) -> Any:
                try:
                    return f.vars[name]
                except KeyError:
                    raise undefined(name) from None

            return read_auto
        get = self.scope.container(name)
        if name in self.scope.params:

            def read_param(f: Frame) -> Any:
                try:
                    v = get(f)[name]
                except KeyError:
                    raise undefined(name) from None
                if v.__class__ is Ref:
                    return v.get()
                return v

            return read_param

        def read(f: Frame) -> Any:
            try:
                return get(f)[name]
            except KeyError:
                raise undefined(name) from None

        return read

    def ex_Index(self, e: s.Index) -> Ev:
        array = self.array(e.var)
        key = self.key(e.index)
        name = e.var.name
        # a global array's readers (each machine's own), for the extension check in store()
        is_global = self._is_global(name)

        def read(f: Frame) -> Any:
            if is_global:
                readers = f.task.machine.array_readers.get(name)
                if readers is None:
                    readers = f.task.machine.array_readers[name] = set()
                readers.add(f.task.number)
            k = key(f)
            try:
                return array(f, False)[k]
            except KeyError:
                raise undefined(f"{name}[{k}]") from None

        return read

    def ex_Func(self, e: s.Func) -> Ev:
        build = self.lib.FUNCTIONS.get(e.name)
        if build is None:
            name = e.name

            def unknown(f: Frame) -> Any:
                raise VplusRuntimeError(facts.UNKNOWN_INSTRUCTION, f"*Unknown function* {name}")

            return unknown
        return build(self, e)

    def ex_Shift(self, e: s.Shift) -> Ev:
        return self.lib.shift(self, e)

    def ex_Compose(self, e: s.Compose) -> Ev:
        return self.lib.compose(self, e)

    def ex_Unary(self, e: s.Unary) -> Ev:
        a = self.expr(e.operand)
        op = e.op
        if op == "-":
            return lambda f: -_real(a(f))
        if op == "+":
            return lambda f: _real(a(f))
        if op == "NOT":
            return lambda f: boolean(not truth(a(f)))
        return lambda f: float(~_int(a(f)))  # COM

    def ex_Binary(self, e: s.Binary) -> Ev:
        a, b = self.expr(e.left), self.expr(e.right)
        fn = _BINARY[e.op]
        fast = _FAST.get(e.op)
        if fast is not None:  # reals, the common case, without the type dispatch

            def ev(f: Frame) -> Any:
                x, y = a(f), b(f)
                if x.__class__ is float and y.__class__ is float:
                    return fast(x, y)
                return fn(x, y)

            return ev
        return lambda f: fn(a(f), b(f))

    def ex_ArrayRef(self, e: s.ArrayRef) -> Ev:
        raise VplusLoadError(self.prog.file, e.line, f"{e.var.name}[] outside a CALL")


# ---------------------------------------------------------------- op helpers


def _nop(f: Frame) -> None:
    return None


def _ret(f: Frame) -> None:
    f.task.frames.pop()


def _jump(target: int) -> Op:
    def op(f: Frame) -> None:
        f.pc = target

    return op


def _jump_unless(cond: Ev, target: int) -> Op:
    def op(f: Frame) -> None:
        v = cond(f)
        if v.__class__ is float:
            if v == 0.0:
                f.pc = target
        elif not truth(v):
            f.pc = target

    return op


def _case_test(h: str, evs: list[Ev], target: int) -> Op:
    def op(f: Frame) -> None:
        v = f.vars[h]
        for e in evs:
            if _eq(v, e(f)):
                return
        f.pc = target

    return op


def _declare_array(name: str) -> Op:
    def op(f: Frame) -> None:
        if name not in f.vars:
            f.vars[name] = {}

    return op


def _forget(name: str) -> Op:
    return _nop


def _unknown(name: str) -> Op:
    def op(f: Frame) -> None:
        raise VplusRuntimeError(facts.UNKNOWN_INSTRUCTION, f"*Unknown instruction* {name.upper()}")

    return op


def _index(v: Any) -> int:
    i = _real(v)
    if i < 0 or i != i or i > 2**31:
        raise VplusRuntimeError(facts.ARRAY_INDEX, f"*Illegal array index* {i:g}")
    return int(i)


def _real(v: Any) -> float:
    if v.__class__ is float:
        return v
    if v.__class__ is int:
        return float(v)
    raise VplusRuntimeError(facts.ILLEGAL_VALUE, "*Illegal value*: a real was expected")


def _int(v: Any) -> int:
    return int(_real(v))


def _eq(a: Any, b: Any) -> bool:
    if a.__class__ is str or b.__class__ is str:
        if a.__class__ is not b.__class__:
            raise VplusRuntimeError(facts.ILLEGAL_VALUE, "*Illegal value*: string and real")
        return bool(a == b)
    return _real(a) == _real(b)


def _add(a: Any, b: Any) -> Any:
    if a.__class__ is str:
        if b.__class__ is not str:
            raise VplusRuntimeError(facts.ILLEGAL_VALUE, "*Illegal value*: string + real")
        return checked_string(a + b)
    return _real(a) + _real(b)


def _div(a: Any, b: Any) -> float:
    d = _real(b)
    if d == 0:
        raise VplusRuntimeError(facts.ILLEGAL_VALUE, "*Division by zero*")
    return _real(a) / d


def _mod(a: Any, b: Any) -> float:
    d = _real(b)
    if d == 0:
        raise VplusRuntimeError(facts.ILLEGAL_VALUE, "*Division by zero*")
    return math.fmod(_real(a), d)  # NOT CONFIRMED: the sign follows the dividend


def _cmp(fn: Callable[[Any, Any], bool]) -> Callable[[Any, Any], float]:
    def op(a: Any, b: Any) -> float:
        if a.__class__ is str and b.__class__ is str:
            return boolean(fn(a, b))
        return boolean(fn(_real(a), _real(b)))

    return op


_BINARY: dict[str, Callable[[Any, Any], Any]] = {
    "+": _add,
    "-": lambda a, b: _real(a) - _real(b),
    "*": lambda a, b: _real(a) * _real(b),
    "/": _div,
    "MOD": _mod,
    "==": lambda a, b: boolean(_eq(a, b)),
    "<>": lambda a, b: boolean(not _eq(a, b)),
    "<": _cmp(lambda a, b: a < b),
    ">": _cmp(lambda a, b: a > b),
    "<=": _cmp(lambda a, b: a <= b),
    "=<": _cmp(lambda a, b: a <= b),
    ">=": _cmp(lambda a, b: a >= b),
    "=>": _cmp(lambda a, b: a >= b),
    # NOT CONFIRMED: AND and OR evaluate both operands (no short circuit), so a read of an
    # undefined value on either side stops the task, whichever side decides the result.
    "AND": lambda a, b: boolean(truth(a) & truth(b)),
    "OR": lambda a, b: boolean(truth(a) | truth(b)),
    "XOR": lambda a, b: boolean(truth(a) ^ truth(b)),
    "BAND": lambda a, b: float(_int(a) & _int(b)),
    "BOR": lambda a, b: float(_int(a) | _int(b)),
    "BXOR": lambda a, b: float(_int(a) ^ _int(b)),
}


_FAST: dict[str, Callable[[float, float], float]] = {
    "+": lambda x, y: x + y,
    "-": lambda x, y: x - y,
    "*": lambda x, y: x * y,
    "==": lambda x, y: -1.0 if x == y else 0.0,
    "<>": lambda x, y: -1.0 if x != y else 0.0,
    "<": lambda x, y: -1.0 if x < y else 0.0,
    ">": lambda x, y: -1.0 if x > y else 0.0,
    "<=": lambda x, y: -1.0 if x <= y else 0.0,
    ">=": lambda x, y: -1.0 if x >= y else 0.0,
    "AND": lambda x, y: -1.0 if x != 0 and y != 0 else 0.0,
    "OR": lambda x, y: -1.0 if x != 0 or y != 0 else 0.0,
}


def compile_program(double_globals: frozenset[str], prog: s.Program) -> Code:
    """``prog`` compiled: code that finds its machine through each frame's task (never
    bound to one), so that every machine loading the same programs can share it."""
    return Compiler(double_globals, prog).compile()
