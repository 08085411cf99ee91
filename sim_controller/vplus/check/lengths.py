"""Strings that can exceed 128 characters [UG p.100]: string constants, and string
expressions whose longest value (from the lengths of constants, $MID with a constant
length, $ENCODE formats, and each variable's longest assignment) is over 128; an
``IF LEN(a)+LEN(b) > n THEN ... ELSE`` guard bounds a+b in its ELSE."""

from __future__ import annotations

from sim_controller.vplus import facts
from sim_controller.vplus import syntax as s
from sim_controller.vplus.check.common import (
    Problem,
    Programs,
    base_name,
    const,
    local_names,
    target_name,
)

UNKNOWN_LEN = facts.MAX_STRING  # what any string may hold
ERROR_TEXT_LEN = 40  # NOT CONFIRMED: the longest $ERROR text
UNROLLED_LOOPS = 16  # a FOR of constant count up to this many runs is followed run by run
ROUNDS = 16  # rounds to the least fixpoint over calls and globals (each only raises)
# Functions whose result has a fixed length: $CHR one character, $INTB two bytes.
FIXED_LENGTH = {"$chr": 1, "$intb": 2, "$error": ERROR_TEXT_LEN}

Lengths = dict[str, int]  # a string variable's longest value here
Guard = tuple[str, str, int] | None  # (a, b, n): LEN(a)+LEN(b) <= n holds here


def string_lengths(programs: Programs) -> list[Problem]:
    # "program:$param" -> the longest argument passed; the longest value it leaves there;
    # a global string's longest value anywhere. Each round reads the last round's.
    params: dict[str, int] = {}
    outs: dict[str, int] = {}
    globs: dict[str, int] = {}
    consts = _constant_globals(programs)
    found: list[Problem] = []
    for _ in range(ROUNDS):
        found = []
        new = _Round(params, outs, globs)
        for prog in programs.values():
            _Lengths(prog, programs, new, found, consts).run()
        if (new.params, new.outs, new.globs) == (params, outs, globs):
            break
        params, outs, globs = new.params, new.outs, new.globs
    return found


class _Round:
    def __init__(self, params: dict[str, int], outs: dict[str, int], globs: dict[str, int]) -> None:
        self.old_params, self.old_outs, self.old_globs = params, outs, globs
        self.params: dict[str, int] = {}
        self.outs: dict[str, int] = {}
        self.globs: dict[str, int] = {}


def _constant_globals(programs: Programs) -> dict[str, float]:
    """Globals assigned exactly once, a constant (cs.maxline = 128): usable as bounds."""
    seen: dict[str, list[float | None]] = {}
    for prog in programs.values():
        local = local_names(prog)
        for st in s.walk(prog.body):
            if (
                isinstance(st, s.Assign)
                and isinstance(st.target, s.Var)
                and st.target.name not in local
            ):
                seen.setdefault(st.target.name, []).append(const(st.value))
    return {k: v[0] for k, v in seen.items() if len(v) == 1 and v[0] is not None}


class _Lengths:
    """The longest value of each string along a program's statements (flow-sensitive:
    ``$s = $s + x`` in a FOR of constant count grows by that count, in any other loop
    without bound). Each kind of statement that changes a length has its ``_st_``
    method; the others leave every length as it was."""

    def __init__(
        self,
        prog: s.Program,
        programs: Programs,
        r: _Round,
        found: list[Problem],
        consts: dict[str, float],
    ) -> None:
        self.prog, self.programs, self.r = prog, programs, r
        self.found, self.consts = found, consts
        self.local = local_names(prog)

    def run(self) -> None:
        start = {
            # from the bottom: rounds raise it to the longest any caller passes
            p.var.name: self.r.old_params.get(f"{self.prog.name}:{p.var.name}", 0)
            for p in self.prog.params
            if p.var.name.startswith("$")
        }
        end = self._block(self.prog.body, start, None)
        for p in self.prog.params:
            if p.var.name.startswith("$"):
                key = f"{self.prog.name}:{p.var.name}"
                self.r.outs[key] = max(self.r.outs.get(key, 0), end.get(p.var.name, UNKNOWN_LEN))

    def _block(self, body: tuple[s.Stmt, ...], st: Lengths, guard: Guard) -> Lengths:
        for x in body:
            method = s.dispatch(self, "_st_", x, None)
            if method is not None:
                st = method(x, st, guard)
        return st

    def _st_Assign(self, x: s.Assign, st: Lengths, guard: Guard) -> Lengths:
        if not target_name(x.target).startswith("$"):
            return st
        n = self._len(x.value, st, guard, x.line)
        st = dict(st)
        base = base_name(x.target)
        if base in self.local:
            st[base] = n if isinstance(x.target, s.Var) else max(n, st.get(base, 0))
        else:
            self.r.globs[base] = max(self.r.globs.get(base, 0), n)
        return st

    def _st_CallStmt(self, x: s.CallStmt, st: Lengths, guard: Guard) -> Lengths:
        callee = self.programs.get(x.program)
        for i, a in enumerate(x.args):
            param = (
                callee.params[i].var.name if callee is not None and i < len(callee.params) else None
            )
            key = f"{x.program}:{param}"
            if isinstance(a, s.ArrayRef):
                if a.var.name.startswith("$") and param is not None:
                    st = self._passed_array(a.var.name, key, st)
                continue
            if isinstance(a, s.Node):
                n = self._len(a, st, guard, x.line) if _is_string(a) else 0
                if param is not None and param.startswith("$"):
                    self.r.params[key] = max(self.r.params.get(key, 0), n)
                    if isinstance(a, s.Var) and a.name in self.local:
                        st = {**st, a.name: self.r.old_outs.get(key, 0)}
        return st

    def _passed_array(self, name: str, key: str, st: Lengths) -> Lengths:
        """A whole string array passed by reference: the callee's parameter holds what it
        holds; what the callee may leave in it comes back."""
        have = st.get(name, 0) if name in self.local else self.r.old_globs.get(name, UNKNOWN_LEN)
        self.r.params[key] = max(self.r.params.get(key, 0), have)
        if name in self.local:
            return {**st, name: max(have, self.r.old_outs.get(key, 0))}
        return st

    def _st_Instr(self, x: s.Instr, st: Lengths, guard: Guard) -> Lengths:
        for it in x.items:
            for t in it.terms if it else ():
                if isinstance(t, s.Binary | s.Func) and _is_string(t):
                    self._len(t, st, guard, x.line)
                if x.name == "read" and isinstance(t, s.Var) and t.name in self.local:
                    st = {**st, t.name: facts.READ_CHUNK}
        return st

    def _st_If(self, x: s.If, st: Lengths, guard: Guard) -> Lengths:
        then = self._block(x.then, dict(st), guard)
        orelse = self._block(x.orelse, dict(st), _len_guard(x.cond, self.consts) or guard)
        return _join(then, orelse)

    def _st_For(self, x: s.For, st: Lengths, guard: Guard) -> Lengths:
        lo, hi = const(x.start), const(x.stop)
        count = int(hi - lo + 1) if lo is not None and hi is not None and hi >= lo else None
        return self._loop(x.body, st, guard, count)

    def _st_While(self, x: s.While, st: Lengths, guard: Guard) -> Lengths:
        return self._loop(x.body, st, guard, None)

    def _st_DoUntil(self, x: s.DoUntil, st: Lengths, guard: Guard) -> Lengths:
        return self._loop(x.body, st, guard, None)

    def _st_Case(self, x: s.Case, st: Lengths, guard: Guard) -> Lengths:
        outs = [self._block(b, dict(st), guard) for _, b in x.clauses]
        outs.append(self._block(x.otherwise, dict(st), guard) if x.otherwise else st)
        res = outs[0]
        for o in outs[1:]:
            res = _join(res, o)
        return res

    def _loop(
        self, body: tuple[s.Stmt, ...], st: Lengths, guard: Guard, count: int | None
    ) -> Lengths:
        if count is not None and count <= UNROLLED_LOOPS:
            cur = dict(st)
            for _ in range(count):
                cur = _join(cur, self._block(body, dict(cur), guard))
            return cur
        once = _join(st, self._block(body, dict(st), guard))
        twice = _join(once, self._block(body, dict(once), guard))
        # what still grows has no bound: as long as V+ allows, and past it
        return {k: (v if v <= once.get(k, v) else facts.MAX_STRING + 1) for k, v in twice.items()}

    def _len(self, e: s.Expr, st: Lengths, guard: Guard, line: int) -> int:
        n = _Length(st, self.r.old_globs, guard, self.local).of(e)
        if n > facts.MAX_STRING:
            text = f"a string here can reach {n} characters (V+ holds 128)"
            self.found.append(Problem(self.prog.file, line, text))
            return facts.MAX_STRING
        return n


def _join(a: Lengths, b: Lengths) -> Lengths:
    return {k: max(a.get(k, 0), b.get(k, 0)) for k in a.keys() | b.keys()}


def _is_string(e: s.Expr) -> bool:
    if isinstance(e, s.Str):
        return True
    if isinstance(e, s.Var):
        return e.name.startswith("$")
    if isinstance(e, s.Index):
        return e.var.name.startswith("$")
    if isinstance(e, s.Func):
        return e.name.startswith("$")
    if isinstance(e, s.Binary) and e.op == "+":
        return _is_string(e.left) or _is_string(e.right)
    if isinstance(e, s.Paren):
        return _is_string(e.inner)
    return False


def _len_guard(cond: s.Expr, consts: dict[str, float]) -> Guard:
    """``LEN(a)+LEN(b) > n`` (n a constant, or a global set once to one), alone or OR-ed
    with other conditions: in its ELSE, a+b holds at most n."""
    if isinstance(cond, s.Paren):
        return _len_guard(cond.inner, consts)
    if not isinstance(cond, s.Binary):
        return None
    if cond.op == "OR":
        return _len_guard(cond.left, consts) or _len_guard(cond.right, consts)
    bound = None
    if cond.op == ">":
        if isinstance(cond.right, s.Num):
            bound = cond.right.value
        elif isinstance(cond.right, s.Var) and cond.right.name in consts:
            bound = consts[cond.right.name]
    left = cond.left
    if bound is None or not (isinstance(left, s.Binary) and left.op == "+"):
        return None
    names = [
        side.args[0].name
        for side in (left.left, left.right)
        if isinstance(side, s.Func) and side.name == "len" and isinstance(side.args[0], s.Var)
    ]
    return (names[0], names[1], int(bound)) if len(names) == 2 else None


class _Length:
    """The longest value of a string expression, given each variable's (``st`` for the
    program's own, ``globs`` for globals) and the guard in force."""

    def __init__(self, st: Lengths, globs: dict[str, int], guard: Guard, local: set[str]) -> None:
        self.st, self.globs, self.guard, self.local = st, globs, guard, local

    def var(self, name: str) -> int:
        if name in self.local:
            return self.st.get(name, UNKNOWN_LEN)
        return self.globs.get(name, UNKNOWN_LEN)

    def of(self, e: s.Expr | s.ArrayRef | s.Format | None) -> int:
        if isinstance(e, s.Str):
            return len(e.value)
        if isinstance(e, s.Paren):
            return self.of(e.inner)
        if isinstance(e, s.Var):
            return self.var(e.name)
        if isinstance(e, s.Index):
            return self.var(e.var.name)
        if isinstance(e, s.Binary) and e.op == "+":
            return self._sum(e)
        if isinstance(e, s.Func):
            return self._func(e)
        return UNKNOWN_LEN

    def _sum(self, e: s.Binary) -> int:
        g = self.guard
        if (
            g is not None
            and isinstance(e.left, s.Var)
            and isinstance(e.right, s.Var)
            and ({e.left.name, e.right.name} == {g[0], g[1]})
        ):
            return g[2]
        return self.of(e.left) + self.of(e.right)

    def _func(self, e: s.Func) -> int:
        args = e.args
        if e.name in FIXED_LENGTH:
            return FIXED_LENGTH[e.name]
        if e.name == "$mid" and len(args) == 3:
            return self._mid(args[0], args[2])
        if e.name == "$mid" and args:
            return self.of(args[0])
        if e.name == "$encode":
            total = 0
            fmt = "D"
            for a in args:
                if isinstance(a, s.Format):
                    fmt = a.spec
                elif isinstance(a, s.Str):
                    total += len(a.value)
                elif a is not None:
                    total += _format_width(fmt)
            return total
        return UNKNOWN_LEN

    def _mid(self, whole: s.Expr | None, count: s.Expr | None) -> int:
        """$MID(whole, start, count): at most count characters (a constant, or the least
        constant of a MIN)."""
        cap = const(count)
        if cap is None and isinstance(count, s.Func) and count.name == "min":
            caps = [const(a) for a in count.args if a is not None]
            cap = min((c for c in caps if c is not None), default=None)
        n = self.of(whole)
        return n if cap is None else min(int(cap), n)


def _format_width(fmt: str) -> int:
    """The longest text of one value in a format: /Fw.d and /Iw (w > 0) are w wide (V+
    fills a field too narrow with asterisks); /I0 at most 11 (a 32-bit integer); /D 13."""
    w, _, _ = fmt[1:].partition(".")
    width = int(w) if w.isdigit() else 0
    if width > 0:
        return width
    return 11 if fmt.startswith("I") else 13
