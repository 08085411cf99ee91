"""The layer rule, checked on the source: imports flow one way.

protocol <- drivers <- gateway; sim_controller uses protocol only; inside gateway:
cli -> simcell -> daemon -> run -> geometry -> config -> errors (and cli -> vplus ->
config), and no import cycles (a module-level or a lazy import counts the same). Only
gateway.simcell imports the simulator, and gateway.vplus its V+ checker and parser. protocol is sans-I/O and geometry pure computation: neither imports asyncio.
"""

from __future__ import annotations

import ast
import functools
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("protocol", "drivers", "gateway", "sim_controller")
# What each gateway layer may import of the gateway (besides itself).
GATEWAY_LAYERS = {
    "errors": set(),
    "config": {"errors"},
    "geometry": {"errors", "config"},
    "run": {"errors", "config", "geometry"},
    "daemon": {"errors", "config", "geometry", "run"},
    "simcell": {"errors", "config", "geometry", "run", "daemon"},  # the bench is a client
    "vplus": {"errors", "config"},  # the V+ programs as files: check, export
    "cli": {"errors", "config", "geometry", "run", "daemon", "simcell", "vplus"},
}
TOP_LEVEL = {
    "protocol": set(),
    "drivers": {"protocol"},
    "sim_controller": {"protocol"},
    "gateway": {"protocol", "drivers", "sim_controller"},
}


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


MODULES = modules()


def imports(name: str, path: Path) -> set[str]:
    """Every module this one imports, anywhere in it (lazy imports too), made absolute."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parts, base] if base else parts)
            subs = {f"{base}.{a.name}" for a in node.names} & MODULES.keys()
            # "from pkg import mod" imports the module; anything else is the package's own
            found.update(subs or {base})
    return found


@functools.cache
def graph(name: str) -> set[str]:
    """What ``name`` imports, parsed when a test first asks (not at collection: every
    worker collects this file, one runs its tests)."""
    return imports(name, MODULES[name])


def layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if parts[0] == "gateway" and len(parts) > 1 else parts[0]


@pytest.mark.parametrize("name", sorted(MODULES))
def test_imports_flow_one_way(name: str) -> None:
    top = name.split(".")[0]
    ours = {m for m in graph(name) if m.split(".")[0] in PACKAGES}
    foreign = {m.split(".")[0] for m in ours} - {top} - TOP_LEVEL[top]
    assert not foreign, f"{name} imports {sorted(foreign)}"
    simulator = {m for m in ours if m.split(".")[0] == "sim_controller"}
    if top == "gateway" and layer(name) == "vplus":
        tools = {m for m in simulator if not m.startswith("sim_controller.vplus.check")}
        tools -= {"sim_controller.vplus", "sim_controller.vplus.syntax"}
        assert not tools, f"{name} imports the simulator beyond the V+ checker: {sorted(tools)}"
    elif top == "gateway" and simulator:
        assert layer(name) == "simcell", f"{name} imports the simulator"
    if top == "gateway" and layer(name) in GATEWAY_LAYERS:
        used = {layer(m) for m in ours if m.startswith("gateway.")} - {layer(name), "gateway"}
        above = used - GATEWAY_LAYERS[layer(name)]
        assert not above, f"{name} ({layer(name)}) imports the {sorted(above)} layer"


def test_every_gateway_module_is_in_a_layer() -> None:
    flat = [n for n in MODULES if n.startswith("gateway.") and layer(n) not in GATEWAY_LAYERS]
    assert flat == []


@pytest.mark.parametrize("name", sorted(n for n in MODULES if layer(n) in ("protocol", "geometry")))
def test_protocol_and_geometry_do_no_io_loop(name: str) -> None:
    assert not {"asyncio", "socket", "selectors"} & graph(name), f"{name} imports an I/O loop"


def test_no_import_cycles() -> None:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph(v) & MODULES.keys()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(MODULES):
        if v not in index:
            visit(v)
    assert cycles == []


@pytest.mark.parametrize("name", sorted(n for n in MODULES if n.startswith("sim_controller.vplus")))
def test_the_interpreter_imports_nothing_of_the_python_model(name: str) -> None:
    # the V+ interpreter and the Python reference model are two implementations of the
    # same programs: one borrowing from the other would make their agreement say less
    assert not {m for m in graph(name) if m.startswith("sim_controller.python")}, name


@pytest.mark.parametrize(
    "name", sorted(n for n in MODULES if n.startswith("sim_controller.python"))
)
def test_the_python_model_imports_nothing_of_the_interpreter_but_its_facts(name: str) -> None:
    # the facts (sim_controller/vplus/facts.py) are the manuals' numbers both follow
    borrowed = {m for m in graph(name) if m.startswith("sim_controller.vplus")}
    assert borrowed <= {"sim_controller.vplus", "sim_controller.vplus.facts"}, name
