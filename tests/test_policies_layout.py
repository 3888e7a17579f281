"""The policies' core modules import one way: ``checkpoint`` → ``registry`` → ``base`` →
``serialization`` (the checkpoint format needs the class registry, never the reverse, and
``Policy.save`` writes through ``serialization``, which knows no policy class). Each imports
on its own in a fresh interpreter, and their import graph, function-level imports included, has
no cycle. And the whole package keeps ARCHITECTURE.md's layers: no module imports a layer to
its right (``core ◄ envs ◄ control ◄ data ◄ experts ◄ policies ◄ leaderboard ◄ cli``)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "kcpo_gym" / "policies"
CORE = ("base", "checkpoint", "registry", "serialization")
#: ARCHITECTURE.md's layers, left to right: each imports only the layers to its left (and its
#: own). ``cli`` is the package's top level: ``kcpo_gym/__init__.py``, ``cli.py``, ``demo.py``.
LAYERS = ("core", "envs", "control", "data", "experts", "policies", "leaderboard", "cli")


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


def _imported_modules(tree: ast.AST, module: str, is_package: bool) -> list[tuple[str, int]]:
    """Every ``kcpo_gym`` module that ``tree`` (the module ``module``) imports anywhere, relative
    imports resolved, with its line; the annotation-only ``if TYPE_CHECKING:`` blocks left out.
    ``from kcpo_gym import x`` names ``kcpo_gym.x``."""
    skipped = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If)
               and _type_checking_only(block) for stmt in block.body for n in ast.walk(stmt)}
    package = module.split(".") if is_package else module.split(".")[:-1]
    found = []
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
            found += ([(f"{base}.{a.name}", node.lineno) for a in node.names]
                      if base == "kcpo_gym" else [(base, node.lineno)])
    return [(name, line) for name, line in found if name.startswith("kcpo_gym.")]


def layer_of(module: str) -> str | None:
    """The layer of a ``kcpo_gym`` module (``None``: the package root itself, or a name that is
    no module, such as ``kcpo_gym.__version__``: everything imports the root first anyway)."""
    parts = module.split(".")
    if len(parts) < 2 or parts[0] != "kcpo_gym":
        return None
    if parts[1] in LAYERS[:-1]:
        return parts[1]
    return "cli" if parts[1] in ("cli", "demo") else None


def upward_imports(package_dir: Path) -> list[str]:
    """``"<file>:<line> (<layer>) imports <module> (<layer>)"`` for every import in the package
    at ``package_dir`` (named ``kcpo_gym``) of a layer to the importer's right."""
    rank = {layer: i for i, layer in enumerate(LAYERS)}
    bad = []
    for path in sorted(package_dir.rglob("*.py")):
        rel = path.relative_to(package_dir.parent).with_suffix("")
        is_package = rel.name == "__init__"
        module = ".".join(rel.parts[:-1] if is_package else rel.parts)
        mine = layer_of(module) or "cli"  # the root __init__ is the top level
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for name, line in _imported_modules(tree, module, is_package):
            theirs = layer_of(name)
            if theirs is not None and rank[theirs] > rank[mine]:
                bad.append(f"{rel.as_posix()}.py:{line} ({mine}) imports {name} ({theirs})")
    return bad


def test_no_module_imports_a_layer_to_its_right():
    package = ROOT / "kcpo_gym"
    assert {p.name for p in package.iterdir() if (p / "__init__.py").is_file()} == set(
        LAYERS[:-1]), "a package folder that ARCHITECTURE.md's layers do not name"
    assert upward_imports(package) == []


def test_the_layer_check_sees_an_upward_import(tmp_path):
    package = tmp_path / "kcpo_gym"
    for folder in ("core", "policies", "data"):
        (package / folder).mkdir(parents=True)
        (package / folder / "__init__.py").write_text("")
    (package / "__init__.py").write_text("from kcpo_gym import leaderboard\n")
    (package / "core" / "paths.py").write_text("from kcpo_gym import __version__\n")
    (package / "policies" / "cli.py").write_text(
        "import kcpo_gym.core.paths\n\ndef stage():\n"
        "    from kcpo_gym.leaderboard.published import board_dir\n")
    (package / "data" / "x.py").write_text(
        "from typing import TYPE_CHECKING\nfrom .. import experts\nif TYPE_CHECKING:\n"
        "    from kcpo_gym.policies import Policy\n")
    assert upward_imports(package) == [
        "kcpo_gym/data/x.py:2 (data) imports kcpo_gym.experts (experts)",
        "kcpo_gym/policies/cli.py:4 (policies) imports kcpo_gym.leaderboard.published "
        "(leaderboard)",
    ]
