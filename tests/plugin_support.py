"""Test helper: lay out a plug-in distribution as ``pip install --target`` would leave it."""

import textwrap
from pathlib import Path


def install_plugin(site: Path, package: str, source: str, entry_points: str) -> None:
    """Write ``site/<package>/__init__.py`` (``source``, dedented) and a ``<package>-0.1.dist-info``
    whose ``entry_points.txt`` is ``entry_points``; put ``site`` on ``sys.path`` to install it."""
    (site / package).mkdir(parents=True)
    (site / package / "__init__.py").write_text(textwrap.dedent(source))
    info = site / f"{package}-0.1.dist-info"
    info.mkdir()
    name = package.replace("_", "-")
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(entry_points)
