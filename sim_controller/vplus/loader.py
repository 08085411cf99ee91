"""Load .v2 files into a machine: parse, refuse what V+ would refuse, compile.

V+ refuses a program that uses a reserved word as a variable name [UG p.99]; so does the
loader (and ``cellsync vplus check`` reports it with the rest). A name defined as a program
twice, or a GOTO to a missing label, is refused too.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable, Iterator
from pathlib import Path

from sim_controller.vplus import syntax as s
from sim_controller.vplus.compiler import compile_program
from sim_controller.vplus.errors import VplusLoadError
from sim_controller.vplus.machine import Code, Machine

# V+ reserved words: its instruction, function and keyword names cannot name variables
# [UG p.99]. This is the part of the list that programs are likely to collide with (from
# the Reference Guide's index); NOT CONFIRMED to be complete, nor exact: `stop`, `delay`,
# `mode` and `status` are left out, as public V+ derived from Adept's own code uses them
# as variable names.
RESERVED = frozenset(
    """
    above abs accel align alter always and any appro appros asc atan2 attach base below
    brake break by call case close closei coarse com config cos cpoff cpon cycle.end
    decompose defined depart departs detach disable distance do drive duration else
    enable end error execute false fine flip for frame goto halt hand here if inrange
    int inverse joint kill last lefty len lock max min mmps mod move moves movet noflip
    nonull not null of off on open openi or pause pi pos power prompt read relax release
    return righty robot rx ry rz scale select set shift sig signal sign sin single speed
    sqr sqrt state step switch task then timer to tool trans true type until val value
    wait while write xor band bor bxor fract iostat
    """.split()  # noqa: SIM905 - a word list is easier to read and extend as text
)


def parse_file(path: Path) -> s.Module:
    return s.parse(path.read_text("latin-1"), str(path))


def declared_names(prog: s.Program) -> Iterator[tuple[str, int]]:
    """Names a program uses as variables: parameters, declarations, assignment targets."""
    for p in prog.params:
        yield p.var.name, prog.line
    for st in s.walk(prog.body):
        if isinstance(st, s.Decl):
            for v, _ in st.items:
                yield v.name, st.line
        elif isinstance(st, s.Assign | s.For):
            t = st.target if isinstance(st, s.Assign) else st.var
            v = t if isinstance(t, s.Var) else t.var
            yield v.name, st.line


def reserved_problems(prog: s.Program) -> Iterator[tuple[int, str]]:
    for name, line in declared_names(prog):
        bare = name.lstrip("$#")
        if bare in RESERVED:
            yield line, f"'{name}' is a reserved word and cannot name a variable"


# Compiled program sets by the modules they came from (held here, so that their ids stay
# theirs): a simulated cell starts controllers on the same programs again and again, and
# compiling them costs some 30 ms a controller. The code is shared: it finds its machine
# through each frame's task (compiler.compile_program).
_COMPILED: OrderedDict[
    tuple[int, ...], tuple[tuple[s.Module, ...], frozenset[str], dict[str, Code]]
] = OrderedDict()
COMPILED_SETS_KEPT = 16  # a test session's few distinct configurations, and then some


def load(machine: Machine, modules: Iterable[s.Module]) -> None:
    """Compile every program of ``modules`` into ``machine``; refuse the lot on a problem."""
    mods = tuple(modules)
    key = tuple(id(mod) for mod in mods)
    hit = _COMPILED.get(key)
    if hit is None:
        doubles, compiled = _compile(mods)
        _COMPILED[key] = (mods, doubles, compiled)
        while len(_COMPILED) > COMPILED_SETS_KEPT:
            _COMPILED.popitem(last=False)
    else:
        _COMPILED.move_to_end(key)
        _, doubles, compiled = hit
    machine.double_globals |= doubles
    machine.programs.update(compiled)


def _compile(modules: tuple[s.Module, ...]) -> tuple[frozenset[str], dict[str, Code]]:
    programs: dict[str, s.Program] = {}
    for mod in modules:
        for prog in mod.programs:
            if prog.name in programs:
                first = programs[prog.name]
                raise VplusLoadError(
                    prog.file,
                    prog.line,
                    f"{prog.name} is already defined ({first.file}:{first.line})",
                )
            for line, problem in reserved_problems(prog):
                raise VplusLoadError(prog.file, line, problem)
            programs[prog.name] = prog
    doubles: set[str] = set()
    for prog in programs.values():  # a GLOBAL DOUBLE is double in every program
        for st in s.walk(prog.body):
            if isinstance(st, s.Decl) and st.scope == "global" and st.type == "double":
                doubles |= {v.name for v, _ in st.items}
    frozen = frozenset(doubles)
    return frozen, {name: compile_program(frozen, prog) for name, prog in programs.items()}
