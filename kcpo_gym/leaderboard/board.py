"""The board of a sweep: its runs aggregated (:func:`~.report.aggregate`) into
``leaderboard.json``/``.csv``/``.md``, the figures and ``leaderboard.html``, built in memory
(:func:`board_files`) and written (:func:`write_board`); :class:`Leaderboard`, a finished board;
:func:`show`, the markdown table of one on disk."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kcpo_gym.leaderboard.journal import TemporaryNames

__all__ = ["Leaderboard", "board_files", "show", "write_board"]


@dataclass
class Leaderboard:
    """A finished sweep: ``rows`` (the aggregate rows), ``runs`` (the run files), ``out_dir``,
    ``markdown`` (the table), ``sub_boards`` (its data-budget boards, ``{"budget/K<k>":
    Leaderboard}``)."""

    out_dir: Path
    board: dict[str, Any]
    runs: list[dict[str, Any]]
    markdown: str
    sub_boards: dict[str, Leaderboard] = field(default_factory=dict)

    @property
    def rows(self) -> list[dict[str, Any]]:
        return self.board["rows"]

    @property
    def failed(self) -> list[str]:
        """The names of the runs that failed (``runs/<name>.json`` holds each error), those of
        the sub-boards as ``budget/K<k>/<name>``."""
        from kcpo_gym.leaderboard.schema import run_name

        return [run_name(r["env_id"], r["policy"], r["horizon"], r["seed"])
                for r in self.runs if r.get("status") == "failed"] + \
            [f"{where}/{name}" for where, sub in self.sub_boards.items() for name in sub.failed]


def board_files(out: Path, runs: list[dict[str, Any]], protocol: dict[str, Any],
                figures: bool = True, html: bool = True, budget_dir: Path | None = None
                ) -> tuple[dict[str, Any], str, dict[str, bytes]]:
    """The board of ``runs`` (:func:`~.report.aggregate`), its markdown, and every file of it
    in memory, ``{path relative to out: bytes}``: ``leaderboard.json``/``.csv``/``.md``, the
    figures (``figures/*.png``, rendered in a scratch folder outside ``out``) and
    ``leaderboard.html`` (with the new figures, else those already in ``out``). The budget
    figure plots the data-budget sub-boards under ``budget_dir`` (default ``out``). Nothing
    under ``out`` is written."""
    import tempfile

    from kcpo_gym.leaderboard.report import aggregate, markdown_table, to_csv

    board = aggregate(runs, protocol)
    _attach_expert_timing(board, out)
    markdown = markdown_table(board)
    files = {"leaderboard.json": (json.dumps(board, indent=2, allow_nan=False) + "\n").encode(),
             "leaderboard.csv": to_csv(board).encode(),
             "leaderboard.md": markdown.encode()}
    pictures: dict[str, bytes] = {}
    if figures:
        from kcpo_gym.leaderboard.figures import write_figures

        with tempfile.TemporaryDirectory(prefix="kcpo-gym-figures-") as scratch:
            for path in write_figures(board, runs, scratch,
                                      board_dir=out if budget_dir is None else budget_dir):
                pictures[path.name] = path.read_bytes()
        files.update({f"figures/{name}": data for name, data in pictures.items()})
    elif html:
        pictures = {p.name: p.read_bytes() for p in sorted((out / "figures").glob("*.png"))}
    if html:
        from kcpo_gym.leaderboard.html import HTML_NAME, render_html

        files[HTML_NAME] = render_html(board, runs, dict(sorted(pictures.items()))).encode()
    return board, markdown, files


def _attach_expert_timing(board: dict[str, Any], out: Path) -> None:
    """The compiled MPC's step time of the board's ``expert_timing.json`` (if any,
    :mod:`~.compute`) as ``step_ms_compiled`` of each experts' row it timed, and its solver
    and platform as ``board["expert_timing"]``."""
    from kcpo_gym.leaderboard.compute import read_expert_timing

    timing = read_expert_timing(out)
    if timing is None:
        return
    timed = {(e["env_id"], e["dataset_id"]): e["step_ms"] for e in timing["entries"]}
    for e in board.get("experts", []):
        if (e["env_id"], e["dataset_id"]) in timed:
            e["step_ms_compiled"] = timed[(e["env_id"], e["dataset_id"])]
    platform = timing.get("platform") or {}
    cpu = platform.get("cpu_model")
    if cpu and platform.get("cpu_family"):
        cpu += (f" (family {platform['cpu_family']}, model {platform.get('cpu_model_number')},"
                f" {platform.get('cpu_count')} cores)")
    board["expert_timing"] = {"solver": timing.get("solver"), "protocol": timing.get("protocol"),
                              "cpu": cpu}


def write_board(out: Path, runs: list[dict[str, Any]], protocol: dict[str, Any],
                figures: bool = True, html: bool = True,
                journal: TemporaryNames | None = None) -> Leaderboard:
    """Aggregate ``runs`` and write ``leaderboard.json``/``.csv``/``.md`` (and the figures and
    ``leaderboard.html``) under ``out`` (:func:`board_files`; each file atomically, through
    ``journal``'s temporary names when given)."""
    from kcpo_gym.core.files import write_bytes

    board, markdown, files = board_files(out, runs, protocol, figures=figures, html=html)
    for name, data in files.items():
        if journal is None:
            write_bytes(out / name, data)
        else:
            journal.write(out / name, data)
    return Leaderboard(out, board, runs, markdown)


def show(out_dir: str | os.PathLike[str]) -> str:
    """The markdown table of the sweep in ``out_dir`` (from its ``leaderboard.json``, validated
    by :func:`~kcpo_gym.leaderboard.schema.validate_board`). A re-scoring that a kill
    interrupted there, or in a data-budget sub-board ``budget/K<k>/``, is finished or undone
    first (:func:`~kcpo_gym.leaderboard.journal.recover_pending`), so the table is of the
    whole old board or the whole new one."""
    from kcpo_gym.leaderboard.journal import recover_pending
    from kcpo_gym.leaderboard.report import markdown_table
    from kcpo_gym.leaderboard.schema import read_board

    out = Path(out_dir)
    for board_dir in (out, *sorted(out.glob("budget/K*"))):
        recover_pending(board_dir)
    return markdown_table(read_board(out_dir))
