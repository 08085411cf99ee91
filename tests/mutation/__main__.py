"""Mutation testing of the safety-critical modules: ``python -m tests.mutation [MODULE...]``.

Each module in ``modules.toml`` runs in a scratch copy of the tree (``build/mutation/NAME``)
with mutmut configured for that module and its test files only; the report counts, per
module, the mutants the tests killed, those that survived, and those listed in
``equivalent.toml`` (mutants that cannot change behaviour, each with its reason). The
score is killed / (all - equivalent). A listed equivalent whose change no longer matches
the mutant of that name (the code moved) counts as a survivor until the list is updated.

Not part of CI: a module takes minutes, all of them about an hour on two cores.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
PACKAGES = ["protocol", "drivers", "gateway", "sim_controller"]

# Log calls are not behaviour any check depends on: a mutated log message or level
# changes nothing a robot does. Journal writes and fault texts ARE mutated.
LOG_CALL = r"^\s*log\.(debug|info|warning|error|exception)\("

# mutmut exit codes that mean "a test failed" (killed) or "the test run hung" (a
# timeout kills too: a mutant that makes the engine hang is caught).
KILLED = {"killed", "timeout", "caught by type check"}


@dataclass
class Report:
    module: str
    total: int = 0
    killed: int = 0
    survived: int = 0
    equivalent: int = 0
    no_tests: int = 0
    stale_equivalents: list[str] = field(default_factory=list)
    survivors: list[str] = field(default_factory=list)
    error: str | None = None  # mutmut itself failed (its log says why)

    @property
    def score(self) -> float:
        tested = self.total - self.equivalent
        if self.error is not None:
            return 0.0
        return 100.0 if tested <= 0 else 100.0 * self.killed / tested


def _change(diff: str) -> str:
    """The changed lines of a mutmut diff, stripped: what an equivalent entry records."""
    out = []
    for line in diff.splitlines():
        if line.startswith(("---", "+++", "@@")):
            continue
        if line.startswith(("-", "+")):
            out.append(line[0] + " " + line[1:].strip())
    return "\n".join(out)


def _copy_tree(dest: Path) -> None:
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    try:
        listed = subprocess.run(
            ["git", "ls-files"], cwd=ROOT, check=True, capture_output=True, text=True
        ).stdout.splitlines()
    except (OSError, subprocess.CalledProcessError):
        listed = [
            str(p.relative_to(ROOT))
            for p in ROOT.rglob("*")
            if p.is_file() and not {"build", ".venv", ".git"} & set(p.relative_to(ROOT).parts)
        ]
    for rel in listed:
        src = ROOT / rel
        if src.is_file():
            target = dest / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, target)


def _configure(dest: Path, spec: dict[str, Any]) -> None:
    lines = [
        "",
        "[tool.mutmut]",
        f"source_paths = {json.dumps(PACKAGES)}",
        f"only_mutate = {json.dumps(spec['mutate'])}",
        f"pytest_add_cli_args_test_selection = {json.dumps(spec['tests'])}",
        # -n 0: in one process (the suite's addopts ask for xdist workers, whose coverage
        # mutmut's stats cannot see: it would find no test for any mutant)
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-q", "--timeout=120", "-n", "0"]',
        f"do_not_mutate_patterns = {json.dumps([LOG_CALL])}",
        "",
    ]
    with (dest / "pyproject.toml").open("a", encoding="utf-8") as f:
        f.write("\n".join(lines))


def _mutmut(
    dest: Path, *args: str, log: Path | None = None, env: dict[str, str] | None = None
) -> str:
    cmd = [sys.executable, "-m", "mutmut", *args]
    full_env = {**os.environ, **(env or {})}
    if log is None:
        return subprocess.run(
            cmd, cwd=dest, check=True, capture_output=True, text=True, env=full_env
        ).stdout
    with log.open("w", encoding="utf-8") as f:
        subprocess.run(cmd, cwd=dest, check=True, stdout=f, stderr=subprocess.STDOUT, env=full_env)
    return ""


def run_module(
    name: str,
    spec: dict[str, Any],
    equivalents: dict[str, dict[str, str]],
    jobs: int,
    report_only: bool = False,
) -> Report:
    dest = ROOT / "build" / "mutation" / name
    report = Report(module=name)
    if not report_only:
        _copy_tree(dest)
        _configure(dest, spec)
        try:
            _mutmut(
                dest,
                "run",
                "--max-children",
                str(jobs),
                log=dest / "mutmut-run.log",
                env=dict(spec.get("env", {})),
            )
        except subprocess.CalledProcessError:
            report.error = f"mutmut failed: see build/mutation/{name}/mutmut-run.log"
            return report
    survivors_text = []
    for line in _mutmut(dest, "results", "--all", "true").splitlines():
        key, _, status = line.strip().rpartition(": ")
        if not key:
            continue
        report.total += 1
        if status in KILLED:
            report.killed += 1
            continue
        if status == "no tests":
            report.no_tests += 1
        diff = _mutmut(dest, "show", key)
        listed = equivalents.get(key)
        if status == "survived" and listed is not None:
            if listed["change"].strip() == _change(diff):
                report.equivalent += 1
                continue
            report.stale_equivalents.append(key)
        report.survived += 1
        report.survivors.append(key)
        survivors_text.append(f"# {status}\n{diff}\n")
    (dest / "survivors.txt").write_text("\n".join(survivors_text), encoding="utf-8")
    return report


def main(argv: list[str] | None = None) -> int:
    modules = tomllib.loads((HERE / "modules.toml").read_text(encoding="utf-8"))
    parser = argparse.ArgumentParser(prog="python -m tests.mutation", description=__doc__)
    parser.add_argument(
        "modules",
        nargs="*",
        choices=[[], *modules],
        metavar="MODULE",
        help=f"modules to mutate (default all): {', '.join(modules)}",
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1, help="mutants run in parallel"
    )
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="report the last run's results again (after editing equivalent.toml)",
    )
    parser.add_argument(
        "--min-score",
        type=float,
        default=85.0,
        help="exit 1 when a module scores below this (percent)",
    )
    args = parser.parse_args(argv)
    entries = tomllib.loads((HERE / "equivalent.toml").read_text(encoding="utf-8"))
    equivalents = {e["name"]: e for e in entries.get("mutant", [])}
    reports = [
        run_module(n, modules[n], equivalents, args.jobs, args.report_only)
        for n in args.modules or modules
    ]
    if args.json:
        print(json.dumps([{**asdict(r), "score": round(r.score, 1)} for r in reports], indent=2))
    else:
        for r in reports:
            if r.error is not None:
                print(f"{r.module:10} {r.error}")
                continue
            print(
                f"{r.module:10} killed {r.killed:4}  survived {r.survived:4}  "
                f"equivalent {r.equivalent:4}  score {r.score:5.1f} %  "
                f"(survivors: build/mutation/{r.module}/survivors.txt)"
            )
            for key in r.stale_equivalents:
                print(f"  stale entry in equivalent.toml (the change differs): {key}")
    return 0 if all(r.score >= args.min_score for r in reports) else 1


if __name__ == "__main__":
    raise SystemExit(main())
