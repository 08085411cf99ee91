"""Globals written by more than one task (tasks from EXECUTE; the programs a task CALLs),
unless listed in a ``;shared: name, ...`` comment with the reason, and arrays extended at
run time by one task while another reads them, unless sized at start-up (written by the
entry program's CALLs before its first EXECUTE) [UG p.105]."""

from __future__ import annotations

from collections.abc import Iterator

from sim_controller.vplus import syntax as s
from sim_controller.vplus.check.common import (
    Problem,
    Programs,
    base_name,
    calls,
    exprs,
    local_names,
)
from sim_controller.vplus.library import KEYWORDS

Where = tuple[str, int]  # file, line
ByTask = dict[str, dict[int, Where]]  # a global -> the first place each task touches it


def tasks(programs: Programs, shared: set[str]) -> list[Problem]:
    startup = _startup(programs)
    writers: ByTask = {}
    grown: ByTask = {}
    readers: ByTask = {}
    for task, progs in _task_programs(programs).items():
        for prog in (programs[n] for n in progs if n in programs):
            _accesses(prog, task, writers, grown, readers)
    sized = {
        st.target.var.name
        for name in startup
        if name in programs
        for st in s.walk(programs[name].body)
        if isinstance(st, s.Assign) and isinstance(st.target, s.Index)
    }
    out: list[Problem] = []
    for var, by in writers.items():
        if len(by) > 1 and var not in shared:
            (f1, l1), (f2, l2) = list(by.values())[:2]
            t1, t2 = list(by)[:2]
            text = (
                f"global {var} is written by task {t1} ({f1}:{l1}) and task {t2}; list it "
                "in a ';shared:' comment if meant"
            )
            out.append(Problem(f2, l2, text))
    for var, by in grown.items():
        other = {t: w for t, w in readers.get(var, {}).items() if t not in by}
        if other and var not in sized:
            t, (f, ln) = next(iter(by.items()))
            rt = next(iter(other))
            text = (
                f"array {var}[] is extended at run time by task {t} while task {rt} reads "
                "it: size it at start-up"
            )
            out.append(Problem(f, ln, text))
    return out


def _startup(programs: Programs) -> set[str]:
    """The programs the entry programs (those nobody calls) CALL before their first
    EXECUTE: what runs before any other task does."""
    called = {name for p in programs.values() for _, _, name in calls(p)}
    out: set[str] = set()
    for entry in (p for n, p in programs.items() if n not in called):
        for st in entry.body:
            if isinstance(st, s.Instr) and st.name == "execute":
                break
            if isinstance(st, s.CallStmt):
                out |= _reach(st.program, programs)
    return out


def _task_programs(programs: Programs) -> dict[int, set[str]]:
    """Each task an EXECUTE starts -> the programs it may run."""
    runs: dict[int, set[str]] = {}
    for p in programs.values():
        for st in s.walk(p.body):
            if isinstance(st, s.Instr) and st.name == "execute":
                terms = [t for it in st.items if it for t in it.terms]
                task = int(terms[0].value) if len(terms) == 2 and isinstance(terms[0], s.Num) else 0
                target = terms[-1].name if terms and isinstance(terms[-1], s.Func | s.Var) else ""
                runs.setdefault(task, set()).update(_reach(target, programs))
    return runs


def _accesses(prog: s.Program, task: int, writers: ByTask, grown: ByTask, readers: ByTask) -> None:
    """Where task ``task`` writes globals in ``prog``, extends global arrays, reads them."""
    local = local_names(prog)
    here = (prog.file, 0)
    for st in s.walk(prog.body):
        here = (prog.file, st.line)
        for w in _global_writes(st, local):
            writers.setdefault(w, {}).setdefault(task, here)
            if isinstance(st, s.Assign) and isinstance(st.target, s.Index):
                grown.setdefault(w, {}).setdefault(task, here)
        for e in exprs(st):
            if isinstance(e, s.Index) and e.var.name not in local:
                readers.setdefault(e.var.name, {}).setdefault(task, here)


def _reach(name: str, programs: Programs) -> set[str]:
    seen: set[str] = set()
    todo = [name]
    while todo:
        n = todo.pop()
        if n in seen or n not in programs:
            continue
        seen.add(n)
        for kind, _, callee in calls(programs[n]):
            if kind in ("CALL", "REACTE"):
                todo.append(callee)
    return seen


def _global_writes(st: s.Stmt, local: set[str]) -> Iterator[str]:
    if isinstance(st, s.Assign):
        name = base_name(st.target)
        if name not in local:
            yield name
    elif isinstance(st, s.Instr) and st.name in ("here", "set", "decompose"):
        for it in st.items:
            if it is None:
                continue
            targets = [it.pair[0]] if it.pair else list(it.terms)
            for t in targets:
                if isinstance(t, s.Var | s.Index):
                    name = base_name(t)
                    if name not in local and name not in KEYWORDS:
                        yield name
