"""The policies' core modules import one way: ``checkpoint`` → ``registry`` → ``base`` →
``serialization`` (the checkpoint format needs the class registry, never the reverse, and
``Policy.save`` writes through ``serialization``, which knows no policy class). Each imports
on its own in a fresh interpreter, and their import graph, function-level imports included, has
no cycle."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "kcpo_gym" / "policies"
CORE = ("base", "checkpoint", "registry", "serialization")


def _type_checking_only(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imported_core(module: str) -> set[str]:
    """The core modules ``module`` imports anywhere (top level or inside a function), leaving
    out the annotation-only ``if TYPE_CHECKING:`` blocks."""
    tree = ast.parse((PACKAGE / f"{module}.py").read_text(encoding="utf-8"))
    skipped = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If)
               and _type_checking_only(block) for stmt in block.body for n in ast.walk(stmt)}
    found = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == "kcpo_gym.policies":
                found |= {a.name for a in node.names}
            elif node.module.startswith("kcpo_gym.policies."):
                found.add(node.module.split(".")[2])
        elif isinstance(node, ast.ImportFrom) and node.level == 1:
            found |= {node.module} if node.module else {a.name for a in node.names}
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".")[2] for a in node.names
                      if a.name.startswith("kcpo_gym.policies.")}
    return (found & set(CORE)) - {module}


def test_the_core_import_graph_runs_one_way():
    graph = {m: imported_core(m) for m in CORE}
    assert graph == {"serialization": set(), "base": {"serialization"},
                     "registry": {"base"}, "checkpoint": {"base", "registry", "serialization"}}
    # and, whatever edges come later, no cycle: a topological order exists
    order, left = [], dict(graph)
    while left:
        ready = [m for m, deps in left.items() if deps <= set(order)]
        assert ready, f"an import cycle among {sorted(left)}: {left}"
        order += sorted(ready)
        for m in ready:
            del left[m]


def test_the_cycle_check_sees_a_function_level_import(tmp_path, monkeypatch):
    (tmp_path / "base.py").write_text("def save():\n    from kcpo_gym.policies import checkpoint\n")
    (tmp_path / "checkpoint.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
        "    from kcpo_gym.policies.registry import policy_class\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", tmp_path)
    assert imported_core("base") == {"checkpoint"}
    assert imported_core("checkpoint") == set()


@pytest.mark.parametrize("module", CORE)
def test_each_core_module_imports_in_a_fresh_interpreter(module):
    done = subprocess.run([sys.executable, "-c", f"import kcpo_gym.policies.{module}"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
