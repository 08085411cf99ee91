"""The mutation runner's configuration stays true: every module and test file it names
exists, every equivalent mutant has its change and reason, and a mutmut diff is reduced
to the change an entry records."""

from __future__ import annotations

import tomllib
from pathlib import Path

from tests.mutation.__main__ import HERE, ROOT, _change


def test_every_module_and_test_file_named_exists() -> None:
    modules = tomllib.loads((HERE / "modules.toml").read_text())
    assert {"lockstep", "planner", "codec", "download", "journal"} <= set(modules)
    for name, spec in modules.items():
        for path in [*spec["mutate"], *spec["tests"]]:
            assert (ROOT / path).exists(), f"{name}: {path}"


def test_every_equivalent_mutant_says_what_it_changes_and_why() -> None:
    entries = tomllib.loads((HERE / "equivalent.toml").read_text()).get("mutant", [])
    names = [e["name"] for e in entries]
    assert len(names) == len(set(names))
    modules = tomllib.loads((HERE / "modules.toml").read_text())
    files = {p for spec in modules.values() for p in spec["mutate"]}
    for e in entries:
        assert set(e) == {"name", "change", "reason"}, e["name"]
        assert len(e["reason"]) > 20, e["name"]
        lines = e["change"].strip().splitlines()
        assert lines and all(line[:2] in ("- ", "+ ") for line in lines), e["name"]
        module_path = e["name"].split(".x")[0].replace(".", "/") + ".py"
        assert module_path in files, e["name"]
        assert Path(ROOT / module_path).exists()


def test_a_diff_is_reduced_to_its_changed_lines() -> None:
    diff = (
        "--- protocol/fields.py\n+++ protocol/fields.py\n@@ -1,3 +1,3 @@\n"
        " def f():\n-    return a < b\n+    return a <= b\n"
    )
    assert _change(diff) == "- return a < b\n+ return a <= b"
