"""Sphinx configuration of the kcpo-gym site (``make docs``: ``sphinx-build -W --keep-going``).

Markdown pages through MyST-Parser, the API and the env pages from the docstrings through autodoc
and napoleon, the furo theme. Nothing here reaches the network: intersphinx is off.
"""

from __future__ import annotations

import re
import sys

from sphinx.pycode import ModuleAnalyzer
from sphinx.util.docstrings import prepare_docstring

import kcpo_gym

project = "kcpo-gym"
author = "the kcpo-gym authors"
copyright = "the kcpo-gym authors, MIT licence"
release = version = kcpo_gym.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.viewcode",
]
source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build"]

# MyST: ```{eval-rst} blocks for the autodoc directives, anchors for the pages' sections (links
# such as datasets.md#ids), $...$ maths off (a dollar sign in a command line stays a dollar sign).
myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3

autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
add_module_names = False
# literal blocks of the docstrings (``::``) are equations and shapes, not Python
highlight_language = "text"
napoleon_google_docstring = True
napoleon_numpy_docstring = False

html_theme = "furo"
html_title = f"kcpo-gym {release}"

# The env docstrings are sectioned as Gymnasium's (``## Action Space`` ...): render each such line
# as a rubric, so a page reads as Gymnasium's env pages do.
_SECTION = re.compile(r"^(\s*)## (.+?)\s*$")


def _sections_to_rubrics(app, what, name, obj, options, lines: list[str]) -> None:
    out: list[str] = []
    for line in lines:
        match = _SECTION.match(line)
        if match:
            indent, title = match.groups()
            out += [f"{indent}.. rubric:: {title}", ""]
        else:
            out.append(line)
    lines[:] = out


# A constant a package re-exports (``kcpo_gym.data.FORMAT`` from ``kcpo_gym/data/schema.py``)
# has its ``#:`` comment in the module that defines it, which autodoc does not read: it would
# print the docstring of the value's type (``str(object='') -> str ...``). Take the comment from
# whichever kcpo_gym module defines the name, so the page follows the code when a constant moves.
def _defining_comment(app, what, name, obj, options, lines: list[str]) -> None:
    if what not in ("data", "attribute") or not isinstance(type(obj).__doc__, str):
        return
    type_doc = [line.strip() for line in prepare_docstring(type(obj).__doc__) if line.strip()]
    if [line.strip() for line in lines if line.strip()] != type_doc:
        return
    attr = name.rsplit(".", 1)[-1]
    comment: list[str] = []
    for module_name, module in sorted(sys.modules.items()):
        if module is None or not module_name.startswith("kcpo_gym"):
            continue
        if getattr(module, attr, None) is not obj:
            continue
        try:
            docs = ModuleAnalyzer.for_module(module_name).find_attr_docs()
        except Exception:  # a module without source: no comment to take
            continue
        if ("", attr) in docs:
            comment = list(docs[("", attr)])
            break
    lines[:] = comment


def setup(app):
    # before napoleon (priority 500), which would rewrite the type's docstring first
    app.connect("autodoc-process-docstring", _defining_comment, priority=400)
    app.connect("autodoc-process-docstring", _sections_to_rubrics)
