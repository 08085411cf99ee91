"""``cellsync vplus check``: what can be known about V+ programs without running them.

Each problem is (file, line, message). The analyses, one module each:

- syntax: the grammar (grammar.lark); with ``syntax_only`` nothing else is checked, for
  programs written by others that use instructions this simulator does not know;
- simple.py, one program at a time: reserved words used as variable names [UG p.99];
  CALL, EXECUTE and REACTE of programs that do not exist; GOTO to a missing label;
  instructions and functions the simulator does not know;
- flow.py: reads that can happen before a set;
- lengths.py: strings that can exceed 128 characters [UG p.100];
- tasks.py: globals written by more than one task, arrays extended at run time by one
  task while another reads them [UG p.105].

Every analysis walks the tree through syntax.walk and syntax.expressions (one traversal,
over the nodes' dataclass fields), and dispatches on a statement's class.
"""

from __future__ import annotations

import re

from sim_controller.vplus import syntax as s
from sim_controller.vplus.check import flow, lengths, simple
from sim_controller.vplus.check import tasks as task_sharing
from sim_controller.vplus.check.common import Problem
from sim_controller.vplus.errors import VplusError
from sim_controller.vplus.loader import RESERVED

SHARED = re.compile(r";\s*shared:\s*(.+)$", re.IGNORECASE | re.MULTILINE)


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
            problems += simple.reserved(prog)
            problems += simple.missing(prog, programs)
            problems += simple.unknown_words(prog, programs)
    problems += flow.before_set(programs)
    problems += lengths.string_lengths(programs)
    problems += task_sharing.tasks(programs, shared)
    return sorted(set(problems))


__all__ = ["RESERVED", "Problem", "check_texts"]
