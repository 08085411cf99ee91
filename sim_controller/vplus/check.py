"""``cellsync vplus check``: what can be known about V+ programs without running them.

Each problem is (file, line, message). The checks, each in its own function:

- syntax: the grammar (grammar.lark); with ``syntax_only`` nothing else is checked, for
  programs written by others that use instructions this simulator does not know;
- reserved words used as variable names [UG p.99];
- CALL, EXECUTE and REACTE of programs that do not exist; GOTO to a missing label;
- reads that can happen before a set: an AUTO variable (or a by-value parameter never
  passed) read on some path before any assignment; a CALL argument the callee reads
  before it sets it; a constant element of an AUTO array read before it is set (a FOR
  with constant bounds, or a callee's top-level FOR over its parameters, sets a range);
- strings that can exceed 128 characters [UG p.100]: string constants, and string
  expressions whose longest value (from the lengths of constants, $MID with a constant
  length, $ENCODE formats, and each variable's longest assignment) is over 128; an
  ``IF LEN(a)+LEN(b) > n THEN ... ELSE`` guard bounds a+b in its ELSE;
- globals written by more than one task (tasks from EXECUTE; the programs a task
  CALLs), unless listed in a ``;shared: name, ...`` comment with the reason, and arrays
  extended at run time by one task while another reads them, unless sized at start-up
  (written by the entry program's CALLs before its first EXECUTE) [UG p.105].
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass, field

from sim_controller.vplus import facts
from sim_controller.vplus import syntax as s
from sim_controller.vplus.errors import VplusError
from sim_controller.vplus.library import CONSTANTS, FUNCTIONS, INSTRUCTIONS, KEYWORDS
from sim_controller.vplus.loader import RESERVED, reserved_problems


@dataclass(frozen=True, order=True)
class Problem:
    file: str
    line: int
    message: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.message}"


SHARED = re.compile(r";\s*shared:\s*(.+)$", re.IGNORECASE | re.MULTILINE)
UNKNOWN_LEN = facts.MAX_STRING  # what any string may hold
ERROR_TEXT_LEN = 40  # NOT CONFIRMED: the longest $ERROR text


def check_texts(texts: dict[str, str], syntax_only: bool = False) -> list[Problem]:
    """Check files given as {name: text}; problems sorted by file and line."""
    modules: list[s.Module] = []
    problems: list[Problem] = []
    shared: set[str] = set()
    for name, text in texts.items():
        try:
            modules.append(s.parse(text, name))
        except VplusError as exc:
            problems.append(Problem(exc.file, exc.line, exc.reason))
        for m in SHARED.finditer(text):
            shared |= {w.strip().lower() for w in m.group(1).split(":")[0].split(",") if w.strip()}
    if syntax_only:
        return sorted(problems)
    programs = {p.name: p for mod in modules for p in mod.programs}
    for mod in modules:
        for prog in mod.programs:
            for line, msg in reserved_problems(prog):
                problems.append(Problem(prog.file, line, msg))
            problems += _missing(prog, programs)
            problems += _unknown_words(prog, programs)
    problems += _before_set(programs)
    problems += _string_lengths(programs)
    problems += _tasks(programs, shared)
    return sorted(set(problems))


# ---------------------------------------------------------------- walking


def _exprs(node: object) -> Iterator[object]:
    """Every expression node under ``node`` (a statement, expression or item)."""
    if isinstance(node, list | tuple):
        for x in node:
            yield from _exprs(x)
        return
    if isinstance(node, s.Item):
        yield from _exprs(node.terms)
        if node.pair:
            yield from _exprs(node.pair)
        return
    if isinstance(node, s.Stmt) and not isinstance(node, s.Instr | s.Assign | s.CallStmt):
        for name in ("cond", "subject", "start", "stop", "step", "var"):
            v = getattr(node, name, None)
            if v is not None:
                yield from _exprs(v)
        if isinstance(node, s.Case):
            for vals, _ in node.clauses:
                yield from _exprs(vals)
        return
    if isinstance(node, s.Instr):
        if node.dev:
            yield from _exprs([d for d in node.dev if d is not None])
        yield from _exprs([i for i in node.items if i is not None])
        return
    if isinstance(node, s.Assign):
        yield from _exprs(node.target)
        yield from _exprs(node.value)
        return
    if isinstance(node, s.CallStmt):
        yield from _exprs([a for a in node.args if a is not None])
        return
    if not isinstance(node, s.Node):
        return
    yield node
    if isinstance(node, s.Index):  # its name is not a read of a scalar
        yield from _exprs(node.index)
        return
    if isinstance(node, s.ArrayRef):
        return
    for name in ("index", "args", "base", "by", "operand", "left", "right", "inner"):
        v = getattr(node, name, None)
        if v is not None:
            yield from _exprs(v)


def _calls(prog: s.Program) -> Iterator[tuple[str, int, str]]:
    """(kind, line, program) for every CALL, EXECUTE and REACTE."""
    for st in s.walk(prog.body):
        if isinstance(st, s.CallStmt):
            yield "CALL", st.line, st.program
        elif isinstance(st, s.Instr) and st.name in ("execute", "reacte"):
            for it in st.items:
                for t in it.terms if it else ():
                    if isinstance(t, s.Func) or (isinstance(t, s.Var) and t.name not in CONSTANTS):
                        yield st.name.upper(), st.line, t.name


def _missing(prog: s.Program, programs: dict[str, s.Program]) -> list[Problem]:
    out = []
    for kind, line, name in _calls(prog):
        if name not in programs:
            out.append(Problem(prog.file, line, f"{kind} {name}: no such program"))
    labels = {st.number for st in s.walk(prog.body) if isinstance(st, s.Label)}
    for st in s.walk(prog.body):
        if isinstance(st, s.Goto | s.IfGoto) and st.label not in labels:
            out.append(Problem(prog.file, st.line, f"GOTO {st.label}: no such step label"))
    return out


def _unknown_words(prog: s.Program, programs: dict[str, s.Program]) -> list[Problem]:
    """Instructions and functions the simulator cannot run (V+ may know them)."""
    out = []
    for st in s.walk(prog.body):
        if isinstance(st, s.Instr) and st.name not in INSTRUCTIONS:
            out.append(Problem(prog.file, st.line, f"{st.name.upper()}: unknown instruction"))
        if isinstance(st, s.Instr) and st.name == "execute":
            continue  # its program() is a program, not a function
        for e in _exprs(st):
            if isinstance(e, s.Func) and e.name not in FUNCTIONS:
                out.append(Problem(prog.file, e.line, f"{e.name.upper()}(): unknown function"))
    return out


# ---------------------------------------------------------------- reads before a set


@dataclass
class Summary:
    """What a program does to its parameters: reads before a set, sets on every path."""

    reads_first: set[int] = field(default_factory=set)  # param positions
    sets: set[int] = field(default_factory=set)
    # array params whose elements first..last (param positions or constants) it sets
    ranges: list[tuple[int, int | float, int | float]] = field(default_factory=list)


Defined = set[str]  # names, and "name[k]" for constant elements


def _before_set(programs: dict[str, s.Program]) -> list[Problem]:
    summaries: dict[str, Summary] = {}
    for _ in range(4):  # to a fixpoint over the call graph (programs here are shallow)
        for name, prog in programs.items():
            summaries[name] = _Flow(prog, programs, summaries).summary()
    out: list[Problem] = []
    for prog in programs.values():
        out += _Flow(prog, programs, summaries).problems()
    return out


class _Flow:
    """Definite assignment through one program's statements (structured; a GOTO target
    keeps only what every path to it defined, the fall-through and earlier GOTOs)."""

    def __init__(
        self, prog: s.Program, programs: dict[str, s.Program], summaries: dict[str, Summary]
    ) -> None:
        self.prog = prog
        self.programs = programs
        self.summaries = summaries
        self.params = [p.var.name for p in prog.params]
        self.auto: set[str] = set()
        for st in s.walk(prog.body):
            if isinstance(st, s.Decl) and st.scope == "auto":
                self.auto |= {v.name for v, _ in st.items}
        self.tracked = self.auto | set(self.params)
        self.found: list[Problem] = []
        self.first_reads: set[str] = set()
        self.goto_defs: dict[int, Defined] = {}
        self._end_defs = set()
        self._ranges = []

    def summary(self) -> Summary:
        d = self._block(self.prog.body, set(), collect=False, top=True)
        sm = Summary()
        for i, p in enumerate(self.params):
            if p in self.first_reads:
                sm.reads_first.add(i)
            if p in (d or set()) or p in self._end_defs:
                sm.sets.add(i)
        sm.ranges = self._ranges
        return sm

    def problems(self) -> list[Problem]:
        start = {p for p in self.params}  # a parameter holds what the caller passed
        self._block(self.prog.body, start, collect=True, top=True)
        return self.found

    # -- the walk

    _end_defs: Defined
    _ranges: list[tuple[int, int | float, int | float]]

    def _block(
        self, body: tuple[s.Stmt, ...], d: Defined | None, collect: bool, top: bool = False
    ) -> Defined | None:
        """Definitions after ``body``; None when it cannot fall through (RETURN, GOTO)."""
        if top:
            self._end_defs = set()
            self._ranges = []
        returned: list[Defined] = []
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
            d = self._stmt(st, d, collect, top)
            if d is None and isinstance(st, s.Return):
                returned.append(set())
        if top and d is not None:
            self._end_defs = d
        return d

    def _stmt(self, st: s.Stmt, d: Defined, collect: bool, top: bool) -> Defined | None:
        if isinstance(st, s.Return):
            if top:
                pass
            self._end_defs = self._end_defs & d if self._end_defs else set(d)
            return None
        if isinstance(st, s.Goto):
            prev = self.goto_defs.get(st.label)
            self.goto_defs[st.label] = set(d) if prev is None else prev & d
            return None
        if isinstance(st, s.IfGoto):
            self._reads(st.cond, d, collect, st.line)
            prev = self.goto_defs.get(st.label)
            self.goto_defs[st.label] = set(d) if prev is None else prev & d
            return d
        if isinstance(st, s.If):
            self._reads(st.cond, d, collect, st.line)
            a = self._block(st.then, set(d), collect)
            b = self._block(st.orelse, set(d), collect)
            if a is None:
                return b
            if b is None:
                return a
            return a & b
        if isinstance(st, s.While):
            self._reads(st.cond, d, collect, st.line)
            self._block(st.body, set(d), collect)
            return d
        if isinstance(st, s.DoUntil):
            after = self._block(st.body, set(d), collect)
            if after is None:
                return None
            self._reads(st.cond, after, collect, st.cond.line)
            return after
        if isinstance(st, s.For):
            for e in (st.start, st.stop, st.step):
                if e is not None:
                    self._reads(e, d, collect, st.line)
            loop_var = _target_name(st.var)
            inner = self._block(st.body, d | {loop_var}, collect)
            lo, hi = _const(st.start), _const(st.stop)
            step = 1.0 if st.step is None else _const(st.step)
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
            sets = _loop_elements(st)
            if lo is not None and hi is not None and runs_once:
                for arr in sets:
                    out |= {f"{arr}[{k}]" for k in range(int(lo), int(hi) + 1)}
            if top:
                starts = self._param_or_const(st.start)
                stops = self._param_or_const(st.stop)
                if starts is not None and stops is not None:
                    for arr in sets:
                        if arr in self.params:
                            self._ranges.append((self.params.index(arr), starts, stops))
            return out
        if isinstance(st, s.Case):
            self._reads(st.subject, d, collect, st.line)
            outs: list[Defined] = []
            for vals, body in st.clauses:
                for v in vals:
                    self._reads(v, d, collect, st.line)
                r = self._block(body, set(d), collect)
                if r is not None:
                    outs.append(r)
            r = self._block(st.otherwise, set(d), collect) if st.otherwise is not None else d
            if r is not None:
                outs.append(r)
            if not outs:
                return None
            res = outs[0]
            for o in outs[1:]:
                res = res & o
            return res
        if isinstance(st, s.Assign):
            self._reads(st.value, d, collect, st.line)
            if isinstance(st.target, s.Index):
                for e in st.target.index:
                    self._reads(e, d, collect, st.line)
                k = _const_index(st.target)
                name = st.target.var.name
                return d | ({f"{name}[{k}]"} if k is not None else set()) | {name + "[]"}
            return d | {st.target.name}
        if isinstance(st, s.CallStmt):
            return self._call(st, d, collect)
        if isinstance(st, s.Instr):
            return self._instr(st, d, collect)
        return d

    def _param_or_const(self, e: s.Expr) -> int | float | None:
        c = _const(e)
        if c is not None:
            return c
        if isinstance(e, s.Var) and e.name in self.params:
            return self.params.index(e.name)  # an int: a parameter's position
        return None

    def _call(self, st: s.CallStmt, d: Defined, collect: bool) -> Defined:
        target = self.programs.get(st.program)
        sm = self.summaries.get(st.program, Summary())
        out = set(d)
        for i, a in enumerate(st.args):
            if a is None:
                continue
            if isinstance(a, s.ArrayRef):
                continue
            by_ref = isinstance(a, s.Var | s.Index) and not (
                isinstance(a, s.Var) and a.name in CONSTANTS
            )
            if (by_ref and i in sm.reads_first) or not by_ref:
                self._reads(a, d, collect, st.line)
            elif isinstance(a, s.Index):
                for e in a.index:
                    self._reads(e, d, collect, st.line)
            if by_ref and i in sm.sets:
                out.add(_target_name(a))  # type: ignore[arg-type]
        for pos, lo, hi in sm.ranges:  # the callee's FOR over an array parameter
            if pos >= len(st.args) or not isinstance(st.args[pos], s.ArrayRef):
                continue
            arr = st.args[pos].var.name  # type: ignore[union-attr]
            bounds: list[float | None] = []
            for b in (lo, hi):
                if isinstance(b, float):
                    bounds.append(b)
                else:
                    arg = st.args[b] if b < len(st.args) else None
                    c = _const(arg) if isinstance(arg, s.Num | s.Unary | s.Paren) else None
                    bounds.append(c)
            b0, b1 = bounds
            if b0 is not None and b1 is not None and b0 <= b1:
                out |= {f"{arr}[{k}]" for k in range(int(b0), int(b1) + 1)}
        if target is None:
            return out
        return out

    def _instr(self, st: s.Instr, d: Defined, collect: bool) -> Defined:
        out = set(d)
        writes: list[s.Expr] = []
        if st.name in ("here", "read") or st.name in ("set", "decompose"):
            pass
        for it in st.items:
            if it is None:
                continue
            if it.pair is not None:
                left, right = it.pair
                self._reads(right, d, collect, st.line)
                if st.name in ("set", "decompose"):
                    writes.append(left)
                continue
            for t in it.terms:
                if st.name in ("here", "read") and isinstance(t, s.Var | s.Index):
                    writes.append(t)
                elif isinstance(t, s.Var) and t.name in KEYWORDS:
                    continue
                elif st.name in ("execute", "reacte") and isinstance(t, s.Var | s.Func):
                    if isinstance(t, s.Func):
                        for a in t.args:
                            if a is not None:
                                self._reads(a, d, collect, st.line)
                    continue
                else:
                    self._reads(t, d, collect, st.line)
        dev = list(st.dev or ())
        if st.name in ("attach", "read") and dev:
            writes.append(dev[0] if st.name == "attach" else None)  # type: ignore[arg-type]
            if st.name == "read" and len(dev) > 1 and dev[1] is not None:
                writes.append(dev[1])
                dev = [dev[0], *dev[2:]]
            elif st.name == "attach":
                dev = dev[1:]
        for e in dev:
            if e is not None:
                self._reads(e, d, collect, st.line)
        for w in writes:
            if w is None:
                continue
            if isinstance(w, s.Index) and st.name == "decompose":
                k = _const_index(w)
                name = w.var.name
                if k is not None:
                    out |= {f"{name}[{k + i}]" for i in range(6)}
                out.add(name + "[]")
            elif isinstance(w, s.Var | s.Index):
                out.add(_target_name(w))
        return out

    def _reads(self, e: object, d: Defined, collect: bool, line: int) -> None:
        for x in _exprs(e):
            if isinstance(x, s.Var) and x.name in self.tracked and x.name not in d:
                if x.name in self.params:
                    self.first_reads.add(x.name)
                    continue
                if collect:
                    text = f"{x.name} can be read before it is set"
                    self.found.append(Problem(self.prog.file, x.line or line, text))
            elif isinstance(x, s.Index) and x.var.name in self.auto:
                k = _const_index(x)
                key = f"{x.var.name}[{k}]"
                if k is not None and key not in d and collect:
                    self.found.append(
                        Problem(
                            self.prog.file, x.line or line, f"{key} can be read before it is set"
                        )
                    )


def _target_name(t: s.Var | s.Index) -> str:
    return t.name if isinstance(t, s.Var) else t.var.name + "[]"


def _const(e: s.Expr | None) -> float | None:
    if isinstance(e, s.Num):
        return e.value
    if isinstance(e, s.Unary) and e.op == "-" and isinstance(e.operand, s.Num):
        return -e.operand.value
    if isinstance(e, s.Paren):
        return _const(e.inner)
    return None


def _const_index(x: s.Index) -> int | None:
    if len(x.index) != 1:
        return None
    c = _const(x.index[0])
    return int(c) if c is not None else None


def _loop_elements(st: s.For) -> set[str]:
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


# ---------------------------------------------------------------- string lengths

Lengths = dict[str, int]  # a string variable's longest value here


def _string_lengths(programs: dict[str, s.Program]) -> list[Problem]:
    # "program:$param" -> the longest argument passed; the longest value it leaves there;
    # a global string's longest value anywhere. Each round reads the last round's.
    params: dict[str, int] = {}
    outs: dict[str, int] = {}
    globs: dict[str, int] = {}
    consts = _constant_globals(programs)
    found: list[Problem] = []
    for _ in range(16):  # to the least fixpoint over calls and globals (rounds only raise)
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


def _constant_globals(programs: dict[str, s.Program]) -> dict[str, float]:
    """Globals assigned exactly once, a constant (cs.maxline = 128): usable as bounds."""
    seen: dict[str, list[float | None]] = {}
    for prog in programs.values():
        local = {p.var.name for p in prog.params}
        for st in s.walk(prog.body):
            if isinstance(st, s.Decl) and st.scope in ("auto", "local"):
                local |= {v.name for v, _ in st.items}
        for st in s.walk(prog.body):
            if (
                isinstance(st, s.Assign)
                and isinstance(st.target, s.Var)
                and st.target.name not in local
            ):
                seen.setdefault(st.target.name, []).append(_const(st.value))
    return {k: v[0] for k, v in seen.items() if len(v) == 1 and v[0] is not None}


class _Lengths:
    """The longest value of each string along a program's statements (flow-sensitive:
    ``$s = $s + x`` in a FOR of constant count grows by that count, in any other loop
    without bound)."""

    def __init__(
        self,
        prog: s.Program,
        programs: dict[str, s.Program],
        r: _Round,
        found: list[Problem],
        consts: dict[str, float],
    ) -> None:
        self.prog, self.programs, self.r = prog, programs, r
        self.found, self.consts = found, consts
        self.local = {p.var.name for p in prog.params}
        for st in s.walk(prog.body):
            if isinstance(st, s.Decl) and st.scope in ("auto", "local"):
                self.local |= {v.name for v, _ in st.items}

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
            st = self._stmt(x, st, guard)
        return st

    def _stmt(self, x: s.Stmt, st: Lengths, guard: Guard) -> Lengths:
        if isinstance(x, s.Assign):
            name = _target_name(x.target)
            if name.startswith("$"):
                n = self._len(x.value, st, guard, x.line)
                st = dict(st)
                base = x.target.name if isinstance(x.target, s.Var) else x.target.var.name
                if base in self.local:
                    st[base] = n if isinstance(x.target, s.Var) else max(n, st.get(base, 0))
                else:
                    self.r.globs[base] = max(self.r.globs.get(base, 0), n)
            return st
        if isinstance(x, s.CallStmt):
            callee = self.programs.get(x.program)
            for i, a in enumerate(x.args):
                if isinstance(a, s.ArrayRef) and a.var.name.startswith("$"):
                    if callee is not None and i < len(callee.params):
                        key = f"{callee.name}:{callee.params[i].var.name}"
                        name = a.var.name
                        have = (
                            st.get(name, 0)
                            if name in self.local
                            else self.r.old_globs.get(name, UNKNOWN_LEN)
                        )
                        self.r.params[key] = max(self.r.params.get(key, 0), have)
                        if name in self.local:  # what the callee may leave in it
                            st = {**st, name: max(have, self.r.old_outs.get(key, 0))}
                    continue
                if isinstance(a, s.Node) and not isinstance(a, s.ArrayRef):
                    n = self._len(a, st, guard, x.line) if _is_string(a) else 0
                    if callee is not None and i < len(callee.params):
                        key = f"{callee.name}:{callee.params[i].var.name}"
                        if callee.params[i].var.name.startswith("$"):
                            self.r.params[key] = max(self.r.params.get(key, 0), n)
                            if isinstance(a, s.Var) and a.name in self.local:
                                st = {**st, a.name: self.r.old_outs.get(key, 0)}
            return st
        if isinstance(x, s.Instr):
            for it in x.items:
                for t in it.terms if it else ():
                    if isinstance(t, s.Binary | s.Func) and _is_string(t):
                        self._len(t, st, guard, x.line)
                    if x.name == "read" and isinstance(t, s.Var) and t.name in self.local:
                        st = {**st, t.name: facts.READ_CHUNK}
            return st
        if isinstance(x, s.If):
            then = self._block(x.then, dict(st), guard)
            orelse = self._block(x.orelse, dict(st), _len_guard(x.cond, self.consts) or guard)
            return _join(then, orelse)
        if isinstance(x, s.For):
            lo, hi = _const(x.start), _const(x.stop)
            count = int(hi - lo + 1) if lo is not None and hi is not None and hi >= lo else None
            return self._loop(x.body, st, guard, count)
        if isinstance(x, s.While | s.DoUntil):
            return self._loop(x.body, st, guard, None)
        if isinstance(x, s.Case):
            outs = [self._block(b, dict(st), guard) for _, b in x.clauses]
            outs.append(self._block(x.otherwise, dict(st), guard) if x.otherwise else st)
            res = outs[0]
            for o in outs[1:]:
                res = _join(res, o)
            return res
        return st

    def _loop(
        self, body: tuple[s.Stmt, ...], st: Lengths, guard: Guard, count: int | None
    ) -> Lengths:
        if count is not None and count <= 16:
            cur = dict(st)
            for _ in range(count):
                cur = _join(cur, self._block(body, dict(cur), guard))
            return cur
        once = _join(st, self._block(body, dict(st), guard))
        twice = _join(once, self._block(body, dict(once), guard))
        # what still grows has no bound: as long as V+ allows, and past it
        return {k: (v if v <= once.get(k, v) else facts.MAX_STRING + 1) for k, v in twice.items()}

    def _len(self, e: s.Expr, st: Lengths, guard: Guard, line: int) -> int:
        n = _length(e, st, self.r.old_globs, guard, self.local)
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


Guard = tuple[str, str, int] | None  # (a, b, n): LEN(a)+LEN(b) <= n holds here


def _len_guard(cond: s.Expr, consts: dict[str, float]) -> Guard:
    """``LEN(a)+LEN(b) > n`` (n a constant, or a global set once to one), alone or OR-ed
    with other conditions: in its ELSE, a+b holds at most n."""
    if isinstance(cond, s.Paren):
        return _len_guard(cond.inner, consts)
    if isinstance(cond, s.Binary) and cond.op == "OR":
        return _len_guard(cond.left, consts) or _len_guard(cond.right, consts)
    bound = None
    if isinstance(cond, s.Binary) and cond.op == ">":
        if isinstance(cond.right, s.Num):
            bound = cond.right.value
        elif isinstance(cond.right, s.Var) and cond.right.name in consts:
            bound = consts[cond.right.name]
    if bound is not None and isinstance(cond, s.Binary):
        left = cond.left
        if isinstance(left, s.Binary) and left.op == "+":
            names = []
            for side in (left.left, left.right):
                if (
                    isinstance(side, s.Func)
                    and side.name == "len"
                    and isinstance(side.args[0], s.Var)
                ):
                    names.append(side.args[0].name)
            if len(names) == 2:
                return (names[0], names[1], int(bound))
    return None


def _length(e: s.Expr, st: Lengths, globs: dict[str, int], guard: Guard, local: set[str]) -> int:
    def var_len(name: str) -> int:
        if name in local:
            return st.get(name, UNKNOWN_LEN)
        return globs.get(name, UNKNOWN_LEN)

    if isinstance(e, s.Str):
        return len(e.value)
    if isinstance(e, s.Paren):
        return _length(e.inner, st, globs, guard, local)
    if isinstance(e, s.Var):
        return var_len(e.name)
    if isinstance(e, s.Index):
        return var_len(e.var.name)
    if isinstance(e, s.Binary) and e.op == "+":
        if (
            guard is not None
            and isinstance(e.left, s.Var)
            and isinstance(e.right, s.Var)
            and ({e.left.name, e.right.name} == {guard[0], guard[1]})
        ):
            return guard[2]
        return _length(e.left, st, globs, guard, local) + _length(e.right, st, globs, guard, local)
    if isinstance(e, s.Func):
        args = e.args
        if e.name == "$mid" and len(args) == 3:
            cap = _const(args[2])
            n3 = args[2]
            if cap is None and isinstance(n3, s.Func) and n3.name == "min":
                caps = [_const(a) for a in n3.args if a is not None]
                cap = min((c for c in caps if c is not None), default=None)
            whole = _length(args[0], st, globs, guard, local)  # type: ignore[arg-type]
            return whole if cap is None else min(int(cap), whole)
        if e.name == "$mid" and args:
            return _length(args[0], st, globs, guard, local)  # type: ignore[arg-type]
        if e.name == "$chr":
            return 1
        if e.name == "$intb":
            return 2
        if e.name == "$error":
            return ERROR_TEXT_LEN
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


def _format_width(fmt: str) -> int:
    """The longest text of one value in a format: /Fw.d and /Iw (w > 0) are w wide (V+
    fills a field too narrow with asterisks); /I0 at most 11 (a 32-bit integer); /D 13."""
    w, _, _ = fmt[1:].partition(".")
    width = int(w) if w.isdigit() else 0
    if width > 0:
        return width
    return 11 if fmt.startswith("I") else 13


# ---------------------------------------------------------------- tasks and globals


def _tasks(programs: dict[str, s.Program], shared: set[str]) -> list[Problem]:
    called = {name for p in programs.values() for _, _, name in _calls(p)}
    entries = [p for n, p in programs.items() if n not in called]
    startup: set[str] = set()
    runs: dict[int, set[str]] = {}  # task -> programs it may run
    for entry in entries:
        pre = True
        for st in entry.body:
            if isinstance(st, s.Instr) and st.name == "execute":
                pre = False
            if isinstance(st, s.CallStmt) and pre:
                startup |= _reach(st.program, programs)
    for p in programs.values():
        for st in s.walk(p.body):
            if isinstance(st, s.Instr) and st.name == "execute":
                terms = [t for it in st.items if it for t in it.terms]
                task = int(terms[0].value) if len(terms) == 2 and isinstance(terms[0], s.Num) else 0
                target = terms[-1].name if terms and isinstance(terms[-1], s.Func | s.Var) else ""
                runs.setdefault(task, set()).update(_reach(target, programs))
    writers: dict[str, dict[int, tuple[str, int]]] = {}
    grown: dict[str, dict[int, tuple[str, int]]] = {}
    readers: dict[str, dict[int, tuple[str, int]]] = {}
    for task, progs in runs.items():
        for name in progs:
            prog = programs.get(name)
            if prog is None:
                continue
            local = {pp.var.name for pp in prog.params}
            for st in s.walk(prog.body):
                if isinstance(st, s.Decl) and st.scope in ("auto", "local"):
                    local |= {v.name for v, _ in st.items}
            for st in s.walk(prog.body):
                for w in _global_writes(st, local):
                    writers.setdefault(w, {}).setdefault(task, (prog.file, st.line))
                    if isinstance(st, s.Assign) and isinstance(st.target, s.Index):
                        grown.setdefault(w, {}).setdefault(task, (prog.file, st.line))
                for e in _exprs(st):
                    if isinstance(e, s.Index) and e.var.name not in local:
                        readers.setdefault(e.var.name, {}).setdefault(task, (prog.file, st.line))
    sized = set()
    for name in startup:
        prog = programs.get(name)
        if prog is not None:
            for st in s.walk(prog.body):
                if isinstance(st, s.Assign) and isinstance(st.target, s.Index):
                    sized.add(st.target.var.name)
    out: list[Problem] = []
    for var, tasks in writers.items():
        if len(tasks) > 1 and var not in shared:
            (f1, l1), (f2, l2) = list(tasks.values())[:2]
            t1, t2 = list(tasks)[:2]
            text = (
                f"global {var} is written by task {t1} ({f1}:{l1}) and task {t2}; list it "
                "in a ';shared:' comment if meant"
            )
            out.append(Problem(f2, l2, text))
    for var, tasks in grown.items():
        other = {t: w for t, w in readers.get(var, {}).items() if t not in tasks}
        if other and var not in sized:
            t, (f, ln) = next(iter(tasks.items()))
            rt = next(iter(other))
            text = (
                f"array {var}[] is extended at run time by task {t} while task {rt} reads "
                "it: size it at start-up"
            )
            out.append(Problem(f, ln, text))
    return out


def _reach(name: str, programs: dict[str, s.Program]) -> set[str]:
    seen: set[str] = set()
    todo = [name]
    while todo:
        n = todo.pop()
        if n in seen or n not in programs:
            continue
        seen.add(n)
        for kind, _, callee in _calls(programs[n]):
            if kind in ("CALL", "REACTE"):
                todo.append(callee)
    return seen


def _global_writes(st: s.Stmt, local: set[str]) -> Iterator[str]:
    if isinstance(st, s.Assign):
        name = st.target.name if isinstance(st.target, s.Var) else st.target.var.name
        if name not in local:
            yield name
    elif isinstance(st, s.Instr) and st.name in ("here", "set", "decompose"):
        for it in st.items:
            if it is None:
                continue
            targets = [it.pair[0]] if it.pair else list(it.terms)
            for t in targets:
                if isinstance(t, s.Var | s.Index):
                    name = t.name if isinstance(t, s.Var) else t.var.name
                    if name not in local and name not in KEYWORDS:
                        yield name


__all__ = ["RESERVED", "Problem", "check_texts"]
