"""The published boards, shipped with the package: a board's name resolves to its directory.

In ``core`` (it knows only where the package data lies), so that every layer may look a board
up: ``policies`` (``kcpo-gym zoo stage`` quotes the paper board's rows) as well as
``leaderboard`` (``--baseline paper-T10``), which re-exports it as
:mod:`kcpo_gym.leaderboard.published`.

The repository's ``leaderboards/`` boards (run files, ``leaderboard.json``/``.csv``/``.md`` and
the self-contained ``leaderboard.html``, and the same of ``mpc-T10-v1``'s data-budget sub-boards
``budget/K<k>/``; the PNG figures stay out of the wheel: the page inlines them) are package data
under ``kcpo_gym/_leaderboards`` (in the checkout a link to ``leaderboards``). So ``--baseline
paper-T10`` works from a wheel installed anywhere, as ``--baseline leaderboards/paper-T10`` does
in a checkout.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["PUBLISHED_BOARDS", "boards_dir", "board_dir", "resolve_board"]

#: The names of the published boards.
PUBLISHED_BOARDS = ("paper-T10", "mpc-T10", "mpc-T10-v1", "mpc-boxes-T10-v0")

_PACKAGE_DIR = Path(__file__).resolve().parent.parent  # .../kcpo_gym


def boards_dir() -> Path:
    """The package's folder of published boards, ``kcpo_gym/_leaderboards``."""
    return _PACKAGE_DIR / "_leaderboards"


def board_dir(name: str) -> Path:
    """The shipped directory of the published board ``name`` (e.g. ``"paper-T10"``);
    ``ValueError`` naming the published boards for anything else."""
    if name not in PUBLISHED_BOARDS:
        raise ValueError(f"board {name!r}: not a published board ({', '.join(PUBLISHED_BOARDS)})")
    return boards_dir() / name


def resolve_board(board: str | os.PathLike[str]) -> str | os.PathLike[str]:
    """``board`` itself when it is an existing directory, else the shipped directory of the
    published board of that name, else ``board`` unchanged (the reader then names what is
    wrong)."""
    if Path(os.fspath(board)).is_dir():
        return board
    name = os.fspath(board).rstrip("/")
    if name in PUBLISHED_BOARDS and (boards_dir() / name).is_dir():
        return boards_dir() / name
    return board
