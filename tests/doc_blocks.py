"""The tested parts of the project's Markdown, README.md and the docs/ pages alike: python blocks
found by their tag (``# readme: <tag>`` in the README, ``# docs: <tag>`` on a docs page), run as
written; and the pages' text, which each generated table must appear in."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"

PYTHON_BLOCK = re.compile(r"```python\n(.*?)```", flags=re.S)
TAG = re.compile(r"# (readme|docs): (\w+)\n")


def docs_pages() -> list[Path]:
    """Every Markdown source of the site (not the build output)."""
    return sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.relative_to(DOCS).parts)


def text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def python_blocks(path: Path) -> list[str]:
    return PYTHON_BLOCK.findall(text(path))


def tags(path: Path) -> list[str]:
    """The tags of the page's python blocks, in order; ``None`` for an untagged block."""
    out = []
    for code in python_blocks(path):
        match = TAG.match(code)
        out.append(match.group(2) if match else None)
    return out


def block(path: Path, tag: str) -> str:
    for code in python_blocks(path):
        match = TAG.match(code)
        if match and match.group(2) == tag:
            return code
    raise AssertionError(f"{path.relative_to(ROOT)} has no python block tagged {tag!r}")


def run(path: Path, tag: str, upto: str | None = None) -> dict:
    """Execute the block (up to the first line starting with ``upto``) and return its names."""
    code = block(path, tag)
    if upto is not None:
        code = code.split(f"\n{upto}")[0] + "\n"
    ns: dict = {}
    exec(compile(code, f"{path.relative_to(ROOT)}[{tag}]", "exec"), ns)
    return ns


def between(path: Path, start: str, end: str) -> str:
    """The text between two marker lines (each present once, ``start`` first)."""
    body = text(path)
    assert body.count(start) == 1 and body.count(end) == 1, (path, start, end)
    i, j = body.index(start), body.index(end)
    assert i < j, (path, start, end)
    return body[i + len(start):j]
