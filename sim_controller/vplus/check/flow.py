"""Reads that can happen before a set: an AUTO variable (or a by-value parameter never
passed) read on some path before any assignment; a CALL argument the callee reads before
it sets it; a constant element of an AUTO array read before it is set (a FOR with
constant bounds, or a callee's top-level FOR over its parameters, sets a range)."""

from __future__ import annotations

from dataclasses import dataclass, field

from sim_controller.vplus import syntax as s
from sim_controller.vplus.check.common import (
    Problem,
    Programs,
    const,
    const_index,
    declared,
    exprs,
    target_name,
)
from sim_controller.vplus.library import CONSTANTS, KEYWORDS


@dataclass
class Summary:
    """What a program does to its parameters: reads before a set, sets on every path."""

    reads_first: set[int] = field(default_factory=set)  # param positions
    sets: set[int] = field(default_factory=set)
    # array params whose elements first..last (param positions or constants) it sets
    ranges: list[tuple[int, int | float, int | float]] = field(default_factory=list)


Defined = set[str]  # names, and "name[k]" for constant elements

# Instructions that write their operands: HERE and READ their terms, SET and DECOMPOSE the
# left of their pairs; ATTACH and READ a logical unit.
WRITES_TERMS = ("here", "read")
WRITES_PAIRS = ("set", "decompose")
DECOMPOSE_ELEMENTS = 6  # DECOMPOSE a[k] = loc sets a[k] .. a[k+5]


def before_set(programs: Programs) -> list[Problem]:
    summaries: dict[str, Summary] = {}
    for _ in range(4):  # to a fixpoint over the call graph (programs here are shallow)
        for name, prog in programs.items():
            summaries[name] = _Flow(prog, programs, summaries).summary()
    out: list[Problem] = []
    for prog in programs.values():
        out += _Flow(prog, programs, summaries).problems()
    return out


def loop_elements(st: s.For) -> set[str]:
    """Arrays whose element [loop variable] the loop body sets unconditionally."""
    var = st.var.name if isinstance(st.var, s.Var) else None
    out = set()
    for b in st.body:
        if (
            isinstance(b, s.Assign)
            and isinstance(b.target, s.Index)
            and len(b.target.index) == 1
            and isinstance(b.target.index[0], s.Var)
            and b.target.index[0].name == var
        ):
            out.add(b.target.var.name)
    return out


def _meet(outs: list[Defined]) -> Defined | None:
    """What every one of the paths that fall through defines (None: none does)."""
    if not outs:
        return None
    res = outs[0]
    for o in outs[1:]:
        res = res & o
    return res


class _Flow:
    """Definite assignment through one program's statements (structured; a GOTO target
    keeps only what every path to it defined, the fall-through and earlier GOTOs). Each
    kind of statement has its method, ``_st_`` + its class (as syntax.dispatch names
    them); a kind with none defines nothing and reads nothing."""

    def __init__(self, prog: s.Program, programs: Programs, summaries: dict[str, Summary]) -> None:
        self.prog = prog
        self.programs = programs
        self.summaries = summaries
        self.params = [p.var.name for p in prog.params]
        self.auto = declared(prog, ("auto",))
        self.tracked = self.auto | set(self.params)
        self.found: list[Problem] = []
        self.first_reads: set[str] = set()
        self.goto_defs: dict[int, Defined] = {}
        self._end_defs: Defined = set()
        self._ranges: list[tuple[int, int | float, int | float]] = []
        self._collect = False  # this pass reports problems (problems()), or only summarises

    def summary(self) -> Summary:
        self._collect = False
        d = self._block(self.prog.body, set(), top=True)
        sm = Summary()
        for i, p in enumerate(self.params):
            if p in self.first_reads:
                sm.reads_first.add(i)
            if p in (d or set()) or p in self._end_defs:
                sm.sets.add(i)
        sm.ranges = self._ranges
        return sm

    def problems(self) -> list[Problem]:
        start = set(self.params)  # a parameter holds what the caller passed
        self._collect = True
        self._block(self.prog.body, start, top=True)
        return self.found

    # -- the walk

    def _block(
        self, body: tuple[s.Stmt, ...], d: Defined | None, top: bool = False
    ) -> Defined | None:
        """Definitions after ``body``; None when it cannot fall through (RETURN, GOTO)."""
        if top:
            self._end_defs = set()
            self._ranges = []
        for st in body:
            if isinstance(st, s.Label):
                incoming = self.goto_defs.get(st.number)
                if d is None:
                    d = set(incoming) if incoming is not None else set()
                elif incoming is not None:
                    d = d & incoming
                continue
            if d is None:
                continue  # unreachable after RETURN/GOTO, until a label
            method = s.dispatch(self, "_st_", st, None)
            d = method(st, d, top) if method is not None else d
        if top and d is not None:
            self._end_defs = d
        return d

    def _st_Return(self, st: s.Return, d: Defined, top: bool) -> Defined | None:
        self._end_defs = self._end_defs & d if self._end_defs else set(d)
        return None

    def _st_Goto(self, st: s.Goto, d: Defined, top: bool) -> Defined | None:
        self._jump(st.label, d)
        return None

    def _st_IfGoto(self, st: s.IfGoto, d: Defined, top: bool) -> Defined | None:
        self._reads(st.cond, d, st.line)
        self._jump(st.label, d)
        return d

    def _jump(self, label: int, d: Defined) -> None:
        prev = self.goto_defs.get(label)
        self.goto_defs[label] = set(d) if prev is None else prev & d

    def _st_If(self, st: s.If, d: Defined, top: bool) -> Defined | None:
        self._reads(st.cond, d, st.line)
        a = self._block(st.then, set(d))
        b = self._block(st.orelse, set(d))
        return _meet([x for x in (a, b) if x is not None])

    def _st_While(self, st: s.While, d: Defined, top: bool) -> Defined | None:
        self._reads(st.cond, d, st.line)
        self._block(st.body, set(d))
        return d

    def _st_DoUntil(self, st: s.DoUntil, d: Defined, top: bool) -> Defined | None:
        after = self._block(st.body, set(d))
        if after is None:
            return None
        self._reads(st.cond, after, st.cond.line)
        return after

    def _st_For(self, st: s.For, d: Defined, top: bool) -> Defined | None:
        for e in (st.start, st.stop, st.step):
            if e is not None:
                self._reads(e, d, st.line)
        loop_var = target_name(st.var)
        inner = self._block(st.body, d | {loop_var})
        lo, hi = const(st.start), const(st.stop)
        step = 1.0 if st.step is None else const(st.step)
        runs_once = (
            lo is not None
            and hi is not None
            and step is not None
            and ((step > 0 and lo <= hi) or (step < 0 and lo >= hi))
        )
        out = d | {loop_var}
        if runs_once and inner is not None:
            out |= inner
        # elements a[i] set in the body for i = lo..hi (constant bounds)
        sets = loop_elements(st)
        if lo is not None and hi is not None and runs_once:
            for arr in sets:
                out |= {f"{arr}[{k}]" for k in range(int(lo), int(hi) + 1)}
        if top:
            self._param_ranges(st, sets)
        return out

    def _param_ranges(self, st: s.For, sets: set[str]) -> None:
        """A top-level FOR over array parameters: the elements it sets, by parameter
        positions or constants (a caller's CALL sets them)."""
        starts = self._param_or_const(st.start)
        stops = self._param_or_const(st.stop)
        if starts is None or stops is None:
            return
        for arr in sets:
            if arr in self.params:
                self._ranges.append((self.params.index(arr), starts, stops))

    def _st_Case(self, st: s.Case, d: Defined, top: bool) -> Defined | None:
        self._reads(st.subject, d, st.line)
        outs: list[Defined] = []
        for vals, body in st.clauses:
            for v in vals:
                self._reads(v, d, st.line)
            r = self._block(body, set(d))
            if r is not None:
                outs.append(r)
        r = self._block(st.otherwise, set(d)) if st.otherwise is not None else d
        if r is not None:
            outs.append(r)
        return _meet(outs)

    def _st_Assign(self, st: s.Assign, d: Defined, top: bool) -> Defined | None:
        self._reads(st.value, d, st.line)
        if isinstance(st.target, s.Index):
            for e in st.target.index:
                self._reads(e, d, st.line)
            k = const_index(st.target)
            name = st.target.var.name
            return d | ({f"{name}[{k}]"} if k is not None else set()) | {name + "[]"}
        return d | {st.target.name}

    def _param_or_const(self, e: s.Expr) -> int | float | None:
        c = const(e)
        if c is not None:
            return c
        if isinstance(e, s.Var) and e.name in self.params:
            return self.params.index(e.name)  # an int: a parameter's position
        return None

    def _st_CallStmt(self, st: s.CallStmt, d: Defined, top: bool) -> Defined | None:
        sm = self.summaries.get(st.program, Summary())
        out = set(d)
        for i, a in enumerate(st.args):
            if a is None or isinstance(a, s.ArrayRef):
                continue
            by_ref = isinstance(a, s.Var | s.Index) and not (
                isinstance(a, s.Var) and a.name in CONSTANTS
            )
            if (by_ref and i in sm.reads_first) or not by_ref:
                self._reads(a, d, st.line)
            elif isinstance(a, s.Index):
                for e in a.index:
                    self._reads(e, d, st.line)
            if by_ref and i in sm.sets and isinstance(a, s.Var | s.Index):
                out.add(target_name(a))
        for pos, lo, hi in sm.ranges:  # the callee's FOR over an array parameter
            out |= _range_set(st, pos, lo, hi)
        return out

    def _st_Instr(self, st: s.Instr, d: Defined, top: bool) -> Defined | None:
        writes = self._item_writes(st, d)
        writes += self._device_writes(st, d)
        out = set(d)
        for w in writes:
            if isinstance(w, s.Index) and st.name == "decompose":
                k = const_index(w)
                name = w.var.name
                if k is not None:
                    out |= {f"{name}[{k + i}]" for i in range(DECOMPOSE_ELEMENTS)}
                out.add(name + "[]")
            elif isinstance(w, s.Var | s.Index):
                out.add(target_name(w))
        return out

    def _item_writes(self, st: s.Instr, d: Defined) -> list[s.Expr]:
        """An instruction's items: what they read is checked; what they write, returned."""
        writes: list[s.Expr] = []
        for it in st.items:
            if it is None:
                continue
            if it.pair is not None:
                left, right = it.pair
                self._reads(right, d, st.line)
                if st.name in WRITES_PAIRS:
                    writes.append(left)
                continue
            for t in it.terms:
                if st.name in WRITES_TERMS and isinstance(t, s.Var | s.Index):
                    writes.append(t)
                elif isinstance(t, s.Var) and t.name in KEYWORDS:
                    continue
                elif st.name in ("execute", "reacte") and isinstance(t, s.Var | s.Func):
                    # a program's name, and the arguments it is given
                    for a in t.args if isinstance(t, s.Func) else ():
                        if a is not None:
                            self._reads(a, d, st.line)
                else:
                    self._reads(t, d, st.line)
        return writes

    def _device_writes(self, st: s.Instr, d: Defined) -> list[s.Expr]:
        """An instruction's (unit, ...) list: ATTACH sets its unit; READ its status
        variable (its second); the rest are read."""
        dev = list(st.dev or ())
        writes: list[s.Expr] = []
        if st.name == "attach" and dev:
            if dev[0] is not None:
                writes.append(dev[0])
            dev = dev[1:]
        elif st.name == "read" and len(dev) > 1 and dev[1] is not None:
            writes.append(dev[1])
            dev = [dev[0], *dev[2:]]
        for e in dev:
            if e is not None:
                self._reads(e, d, st.line)
        return writes

    def _reads(self, e: object, d: Defined, line: int) -> None:
        collect = self._collect
        for x in exprs(e):
            if isinstance(x, s.Var) and x.name in self.tracked and x.name not in d:
                if x.name in self.params:
                    self.first_reads.add(x.name)
                    continue
                if collect:
                    text = f"{x.name} can be read before it is set"
                    self.found.append(Problem(self.prog.file, x.line or line, text))
            elif isinstance(x, s.Index) and x.var.name in self.auto:
                k = const_index(x)
                key = f"{x.var.name}[{k}]"
                if k is not None and key not in d and collect:
                    text = f"{key} can be read before it is set"
                    self.found.append(Problem(self.prog.file, x.line or line, text))


def _range_set(st: s.CallStmt, pos: int, lo: int | float, hi: int | float) -> Defined:
    """The elements a callee's FOR over its array parameter ``pos`` sets, where this CALL
    passes a whole array there and constants for the bounds (a bound given as a float is
    a constant, as an int a parameter's position)."""
    arg = st.args[pos] if pos < len(st.args) else None
    if not isinstance(arg, s.ArrayRef):
        return set()
    bounds: list[float | None] = []
    for b in (lo, hi):
        if isinstance(b, float):
            bounds.append(b)
        else:
            given = st.args[b] if b < len(st.args) else None
            bounds.append(const(given) if isinstance(given, s.Num | s.Unary | s.Paren) else None)
    b0, b1 = bounds
    if b0 is None or b1 is None or b0 > b1:
        return set()
    return {f"{arg.var.name}[{k}]" for k in range(int(b0), int(b1) + 1)}
