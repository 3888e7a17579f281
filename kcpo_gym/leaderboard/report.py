"""Aggregate run files into ``leaderboard.json``, ``leaderboard.csv`` and ``leaderboard.md``.

Per (env, policy, horizon) and metric, over seeds: ``mean``, ``std`` (sample standard deviation,
0 for one seed), ``median`` and ``ci95``, a percentile bootstrap over seeds (10 000 resamples,
generator seed 0, so the interval is reproducible; one seed gives ``[x, x]``), computed on the
``n`` seeds with a finite value; ``n_null`` counts the others (a null score, a failed run). A row
also counts its failed runs (``n_failed``).

**Closed-loop cells** (:data:`CLOSED_LOOP_CELLS`: success, the score, the median and IQM of the
relative cost, per box, and the ``mismatch_`` twins) also carry ``interval``: the two-level
stratified bootstrap of :mod:`~kcpo_gym.leaderboard.statistics` (seeds, then episodes within
each seed) over the runs' per-episode records (:func:`episode_values`: success per episode,
the per-episode normalized score :func:`episode_scores`, the relative cost against the data's
expert on the same episode); a board of runs from before per-episode records gets a null
interval with that reason, and its tables fall back to mean ± std. A row with the
``closed_loop_curve`` track gets ``closed_loop_curve``: per box scale, success and median
relative cost with intervals, the data's expert's success there and ``expert_fails`` (under
:data:`EXPERT_FAILS_BELOW`: relative cost not scored, null with its reason).

**Box families** (a board whose protocol names them, the ``closed_loop_families`` track): per
row and family ``<f>`` (tag :func:`~.tracks.family_tag`), ``success_family_<f>``,
``rel_cost_{median,iqm}_family_<f>`` (against the data's MPC on the same start and box,
:func:`~.references.box_references`; not scored where the MPC fails) and ``gap_family_<f>``,
the generalization gap: success on ``train`` minus success on the family, its interval by
:func:`~.statistics.stratified_gap` (seeds, then each family's episodes within each seed);
each a metric of the row with its stratified interval, so the marks are the dense board's.
``row["families"]`` lists the MPC's success per family; ``board["families_aggregate"]`` per
policy and family across envs: the IQM of the relative cost over envs × seeds × episodes and
the success, stratified by env (:func:`families_aggregate`). :func:`families_table` prints
them under the main table. A board without families has none of these keys.

The tables lead with the closed-loop columns (success, median relative cost, score), print
every cell by :func:`cell_text` as ``value [lo, hi]`` (the stratified interval, else the mean
and its ci95 over seeds: the interval its mark is decided on; every number by
:func:`format_number`, to the digits its interval supports), with ``(n=k)`` wherever a cell
has fewer seeds than the row, and mark each column per env by :func:`column_marks`: bold on
the leader where its interval is disjoint from every other row's, else ``≈`` on the leader and
every row whose interval overlaps the leader's. The paper's published numbers stand beside a
board on its kind of data (boxddp, T = 10). Where the board has a closed-loop track,
``experts`` lists per env the expert its data came from (for ``mpc`` data, the H-step MPC) on
the same scale: its closed-loop score and success, in-dist and OOD, and its ms per control step
(:func:`experts`), and the markdown prints them under the table.
:func:`budget_table` is the data-budget table of a dense board with ``budget/K<k>/``
sub-boards.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from kcpo_gym.leaderboard.presets import BUDGET_SEEDS
from kcpo_gym.leaderboard.references import EXPERT_FAILS_BELOW
from kcpo_gym.leaderboard.schema import BOARD_FORMAT, BOARD_VERSION, SCALAR_METRICS
from kcpo_gym.leaderboard.statistics import (
    RESAMPLES,
    interval_record,
    record_values,
    stratified_bootstraps,
    stratified_bootstraps_across,
    stratified_gap,
)

__all__ = ["CLOSED_LOOP_CELLS", "EXPERT_FAILS_BELOW", "MARKS_LEGEND", "PAPER_REFERENCE",
           "SEED_RESAMPLES", "aggregate", "bootstrap_ci95", "box_board_section", "box_board_words",
           "box_headline_table", "budget_paragraph", "budget_runs",
           "budget_summary", "budget_table", "budget_words", "cell_interval", "cell_text",
           "closed_loop_table", "column_marks", "column_words", "comparison_table",
           "dense_board_words", "episode_scores", "episode_values", "experts", "families_aggregate",
           "families_table", "format_number", "markdown_table", "paper_reference", "summarise",
           "to_csv"]

#: The paper's published numbers: final-epoch test imitation MSE over 10 seeds, in-dist / OOD
#: (its data and dynamics differ from ours, so they are a reference, not a target).
PAPER_REFERENCE: list[dict[str, Any]] = [
    {"env_id": env, "policy": policy, "mse_test": ind, "mse_test_ood": ood}
    for env, row in {
        "KCPO/Pendulum-v0": {"kcpo": (7.9e-4, 1.47e-2), "rnn": (8.1e-4, 5.4e-2),
                             "reflexnet": (2.8e-3, 4.6e-2), "riccatinet": (3.1e-2, 4.6e-2)},
        "KCPO/CartpoleSwingUp-v0": {"kcpo": (0.045, 1.31), "rnn": (0.025, 2.77),
                                    "reflexnet": (0.059, 3.11), "riccatinet": (0.44, 3.08)},
        "KCPO/Reacher-v0": {"kcpo": (0.0115, 0.0064), "rnn": (0.0110, 0.0075),
                            "reflexnet": (0.0121, 0.0096), "riccatinet": (0.071, 0.019)},
        "KCPO/DifferentialDrive-v0": {"kcpo": (17.4, 16.4), "rnn": (0.44, 107),
                                      "reflexnet": (0.23, 107), "riccatinet": (154, 250)},
    }.items()
    for policy, (ind, ood) in row.items()
]

def paper_reference(protocol: dict[str, Any]) -> list[dict[str, Any]]:
    """:data:`PAPER_REFERENCE` for a board on the paper's kind of data (the boxddp family at
    T = 10), else ``[]``: beside a board trained on other data its numbers compare nothing."""
    same = protocol.get("data", "boxddp") == "boxddp" and protocol.get("horizon") == 10
    return PAPER_REFERENCE if same else []


#: Metrics where higher is better (the rest: lower is better).
HIGHER_IS_BETTER = ("closed_loop_score_test", "closed_loop_score_ood", "success_test",
                    "success_ood", "mismatch_closed_loop_score_test",
                    "mismatch_closed_loop_score_ood", "mismatch_success_test",
                    "mismatch_success_ood")
#: The closed-loop cells that get a stratified interval (:mod:`~.statistics`), per box and
#: prefix (``""``, ``"mismatch_"``): cell base name -> (per-episode value, statistic).
CLOSED_LOOP_CELLS: dict[str, tuple[str, str]] = {
    "success": ("success", "mean"),
    "rel_cost_median": ("rel_cost", "median"),
    "rel_cost_iqm": ("rel_cost", "iqm"),
    "closed_loop_score": ("score", "mean"),
}
#: The closed-loop columns, in the tables' order: success and relative cost lead, then score.
CLOSED_LOOP_METRICS = ("success_test", "success_ood", "rel_cost_median_test",
                       "rel_cost_median_ood", "closed_loop_score_test", "closed_loop_score_ood")
#: The columns of the markdown table.
TABLE_METRICS = (*CLOSED_LOOP_METRICS, "mse_test", "mse_test_ood", "max_violation",
                 "inference_ms", "step_ms", "train_s")
#: The boxes of a run's closed-loop record: references box -> metric tag.
_BOXES = (("test", "test"), ("test_ood", "ood"))


#: Resamples of the percentile bootstrap over seeds (:func:`bootstrap_ci95`).
SEED_RESAMPLES = 10_000


def bootstrap_ci95(values: Iterable[float], resamples: int = SEED_RESAMPLES) -> list[float]:
    """Percentile bootstrap 95% interval of the mean (generator seed 0)."""
    x = np.asarray(list(values), dtype=np.float64)
    if x.size == 1:
        return [float(x[0]), float(x[0])]
    rng = np.random.default_rng(0)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(axis=1)
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]


def summarise(values: Iterable[float | None]) -> dict[str, Any]:
    """``{"mean", "std", "median", "ci95", "n", "n_null"}`` of the finite values among
    ``values`` (``n`` of them; ``n_null`` are None or not finite). With no finite value the
    statistics are None."""
    given = list(values)
    x = np.asarray([v for v in given if v is not None and math.isfinite(v)], dtype=np.float64)
    n_null = len(given) - int(x.size)
    if x.size == 0:
        return {"mean": None, "std": None, "median": None, "ci95": [None, None], "n": 0,
                "n_null": n_null}
    return {"mean": float(x.mean()), "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
            "median": float(np.median(x)), "ci95": bootstrap_ci95(x), "n": int(x.size),
            "n_null": n_null}


def aggregate(runs: Iterable[dict[str, Any]], protocol: dict[str, Any]) -> dict[str, Any]:
    """The ``leaderboard.json`` object (layout in :mod:`~kcpo_gym.leaderboard.schema`)."""
    groups: dict[tuple[str, str, int], list[dict[str, Any]]] = defaultdict(list)
    for run in runs:
        groups[(run["env_id"], run["policy"], run["horizon"])].append(run)
    rows = []
    lookup = _reference_lookup()
    box_lookup = _box_lookup()
    for (env_id, policy, horizon), members in sorted(groups.items()):
        members.sort(key=lambda r: r["seed"])
        failed = [r["seed"] for r in members if r.get("status", "ok") == "failed"]
        row: dict[str, Any] = {"env_id": env_id, "policy": policy, "horizon": horizon,
                               "n_seeds": len(members), "seeds": [r["seed"] for r in members],
                               "n_failed": len(failed), "failed_seeds": failed,
                               "reused": sorted({bool(r.get("reused_from")) for r in members}
                                                ) == [True],
                               "metrics": {}}
        for name in SCALAR_METRICS:
            if any(name in r["metrics"] for r in members):
                row["metrics"][name] = summarise(r["metrics"].get(name) for r in members)
        for name, record in _closed_loop_cells(members, lookup).items():
            if name not in row["metrics"]:
                row["metrics"][name] = summarise(r["metrics"].get(name) for r in members)
            row["metrics"][name]["interval"] = record
        curves = [r["metrics"].get("ood_curve") for r in members]
        if curves and all(curves):
            row["ood_curve"] = [
                {"label": p["label"], "scale": p["scale"], "box": p["box"],
                 "mse": summarise(c[i]["mse"] for c in curves)}
                for i, p in enumerate(curves[0])]
        closed_loop_curve = _closed_loop_curve(members, lookup, box_lookup)
        if closed_loop_curve is not None:
            row["closed_loop_curve"] = closed_loop_curve
        families = _family_cells(members, box_lookup)
        if families is not None:
            row["metrics"].update(families[0])
            row["families"] = families[1]
        rows.append(row)
    runs = [r for g in groups.values() for r in g]
    board = {"format": BOARD_FORMAT, "format_version": BOARD_VERSION, "protocol": protocol,
             "rows": rows, "reference": paper_reference(protocol)}
    if "closed_loop" in protocol.get("tracks", ()):
        board["experts"] = experts(runs)
    if any("families" in row for row in rows):
        board["families_aggregate"] = families_aggregate(runs, box_lookup)
    return board


def experts(runs: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (env, dataset) of the runs: the closed-loop numbers of the expert that made the data
    (:mod:`~kcpo_gym.leaderboard.references`' ``expert``), on the runs' scale: ``{"env_id",
    "dataset_id", "expert", "closed_loop_score_test", "closed_loop_score_ood", "success_test",
    "success_ood", "step_ms"}``. ``step_ms`` is the median of the runs' ``expert_step_ms``:
    the expert timed in each run's process beside the policy (the ``timing`` track), so both
    are measured alike; None where no run timed it."""
    from kcpo_gym.leaderboard.references import closed_loop_score, references

    runs = list(runs)
    # the finished runs' data only: a run whose data (or references) could not be had failed
    seen = sorted({(r["env_id"], r["dataset_id"]) for r in runs
                   if r.get("dataset_id") and r.get("status", "ok") == "ok"})
    out = []
    for env_id, dataset_id in seen:
        refs = references(dataset_id)
        if refs["env_id"] != env_id:
            continue
        item: dict[str, Any] = {"env_id": env_id, "dataset_id": dataset_id}
        mpc_h = refs.get("mpc_horizon")
        receding = "/mpc-" in dataset_id
        item["expert"] = f"MPC H={mpc_h}" if receding else f"Box-DDP T={refs['horizon']}"
        for box, tag in (("test", "test"), ("test_ood", "ood")):
            entry = refs["boxes"][box]
            item[f"closed_loop_score_{tag}"] = closed_loop_score(entry["J_expert"], entry)[0]
            item[f"success_{tag}"] = entry["success"]["expert"]
        timed = [r["metrics"]["expert_step_ms"] for r in runs
                 if (r["env_id"], r["dataset_id"]) == (env_id, dataset_id)
                 and r["metrics"].get("expert_step_ms") is not None]
        item["step_ms"] = float(np.median(timed)) if timed else None
        out.append(item)
    return out


def format_number(x: float | None, spread: float | None = None) -> str:
    """The one number format of the tables, the CSV's neighbours and the page.

    With ``spread`` (the half-width of the value's interval, or its std), the value is printed
    to the precision the spread supports: two significant digits of the spread set the last
    printed digit (``0.4331`` with spread ``0.06703`` -> ``"0.433"``; ``0.28`` with
    ``0.3421`` -> ``"0.28"``; ``-188`` with ``422`` -> ``"-190"``; the spread itself with
    itself -> ``"0.067"``, ``"0.34"``, ``"420"``). Magnitudes from 1e4 up or under 1e-3 are
    printed in e-notation with the same digits. Without a spread (or a zero one), four
    significant digits. None prints ``"–"``, an infinity ``"∞"`` (``"-∞"``)."""
    if x is None:
        return "–"
    x = float(x)
    if math.isinf(x):
        return "∞" if x > 0 else "-∞"
    if math.isnan(x):
        raise ValueError("x: NaN is no number to print")
    if spread is None or not math.isfinite(spread) or spread <= 0:
        if x == 0:
            return "0"
        if abs(x) >= 1e4 or abs(x) < 1e-3:
            return f"{x:.2e}"
        return f"{x:.4g}"
    place = math.floor(math.log10(spread)) - 1  # the spread's second significant digit
    if round(spread / 10.0 ** place) >= 100:  # 0.0996 -> 0.10: one place up
        place += 1
    value = round(x / 10.0 ** place) * 10.0 ** place + 0.0  # + 0.0: no "-0"
    big = max(abs(value), spread)
    if big >= 1e4 or big < 1e-3:
        if value == 0:
            return "0"
        exponent = math.floor(math.log10(abs(value)))
        return f"{value:.{max(0, exponent - place)}e}"
    return f"{value:.{max(0, -place)}f}"


def cell_interval(summary: dict[str, Any] | None) -> tuple[float, float, float] | None:
    """``(value, lo, hi)`` a cell is shown and compared by: its stratified interval
    (:mod:`~.statistics`) where it has one, else its mean and ci95 over seeds; None when it
    has no value. Unbounded ends are ``±inf``."""
    if not isinstance(summary, dict):
        return None
    iv = summary.get("interval")
    if isinstance(iv, dict) and (iv.get("estimate") is not None
                                 or any(u.startswith("estimate") for u in iv.get("unbounded", []))):
        est, lo, hi = record_values(iv)
        return est, lo, hi
    mean = summary.get("mean")
    if mean is None:
        return None
    ci = summary.get("ci95") or [None, None]
    lo = mean if ci[0] is None else ci[0]
    hi = mean if ci[1] is None else ci[1]
    return float(mean), float(lo), float(hi)


def _spread(value: float, lo: float, hi: float) -> float | None:
    """The half-width that sets an interval cell's digits (one finite end: its distance)."""
    ends = [e for e in (lo, hi) if math.isfinite(e)]
    if len(ends) == 2:
        return (hi - lo) / 2.0
    if ends and math.isfinite(value):
        return abs(value - ends[0]) or None
    return None


def cell_text(summary: dict[str, Any] | None, n_seeds: int) -> str:
    """A table cell: ``value [lo, hi]``, the interval :func:`cell_interval` gives (the
    stratified one of a closed-loop cell, else the mean and its ci95 over seeds): the interval
    the cell's mark is decided on (:func:`column_marks`). Every number by
    :func:`format_number` to the precision of the interval, then ``(n=k)`` where the cell has
    fewer seeds than the row; ``–`` when the row lacks the metric, ``– (n=0)`` when no seed
    has a value."""
    if not isinstance(summary, dict):
        return "–"
    iv = summary.get("interval")
    shown = cell_interval(summary)
    if shown is None:
        return "– (n=0)"
    value, lo, hi = shown
    spread = _spread(value, lo, hi)
    text = (f"{format_number(value, spread)} [{format_number(lo, spread)}, "
            f"{format_number(hi, spread)}]")
    if isinstance(iv, dict) and iv.get("resamples"):
        n = iv.get("seeds", n_seeds)
    else:
        n = summary.get("n", n_seeds)
    return text + (f" (n={n})" if n < n_seeds else "")


def _disjoint(a: tuple[float, float, float], b: tuple[float, float, float]) -> bool:
    """Whether the intervals ``(value, lo, hi)`` of two cells share no point."""
    return a[2] < b[1] or b[2] < a[1]


def column_marks(rows: list[dict[str, Any]], metric: str) -> list[str | None]:
    """The bold/tie rule of one column among ``rows`` (one env), per row, on the intervals
    the cells show (:func:`cell_interval`): the leader is the row with the best value;
    ``"best"`` on the leader where its interval is disjoint from every other row's interval;
    else ``"tie"`` on the leader and on every row whose interval overlaps the leader's; None
    on the rest. A column with a single value marks nothing (there is nothing to be separated
    from). Rows are compared on the seeds each has (``(n=k)`` says so)."""
    shown = [cell_interval(r["metrics"].get(metric)) for r in rows]
    ranked = _ranked(rows, metric)
    marks: list[str | None] = [None] * len(rows)
    if len(ranked) < 2:
        return marks
    lead = shown[ranked[0]]
    tied = [i for i in ranked[1:] if not _disjoint(shown[i], lead)]
    if not tied:
        marks[ranked[0]] = "best"
        return marks
    for i in (ranked[0], *tied):
        marks[i] = "tie"
    return marks


def _ranked(rows: list[dict[str, Any]], metric: str) -> list[int]:
    """The indices of the rows with a value of ``metric``, best first (the order of
    :func:`column_marks`; ties keep the rows' order)."""
    higher = _higher_is_better(metric)
    shown = [cell_interval(r["metrics"].get(metric)) for r in rows]
    return sorted((i for i, s in enumerate(shown) if s is not None),
                  key=lambda i: -shown[i][0] if higher else shown[i][0])


def _marked(text: str, mark: str | None) -> str:
    """A markdown cell with its mark: bold, or ``≈`` after the numbers (before ``(n=k)``)."""
    if mark is None:
        return text
    numbers, sep, note = text.partition(" (n=")
    if mark == "best":
        return f"**{numbers}**" + (f" (n={note}" if sep else "")
    return f"{numbers} ≈" + (f" (n={note}" if sep else "")


#: The tables' legend of the marks (the rule of :func:`column_marks`).
MARKS_LEGEND = ("per env and column, the leader is the row with the best value; bold: the "
                "leader, its interval disjoint from every other row's interval; ≈: tied for "
                "the best, the leader and every row whose interval overlaps the leader's; "
                "each row compared on the seeds it has")


#: The columns of the data's expert (``board["experts"]``), in the tables' order.
EXPERT_METRICS = ("success_test", "success_ood", "closed_loop_score_test",
                  "closed_loop_score_ood", "step_ms")


def _rows_by_env(board: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """env id -> the board's rows of that env, in board order."""
    by_env: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in board["rows"]:
        by_env[row["env_id"]].append(row)
    return by_env


def unpublished_note(protocol: dict[str, Any]) -> str:
    """The board's one line on data whose bytes are not the published file's (``""`` when
    every run read the published bytes)."""
    ids = protocol.get("unpublished_data") or []
    if not ids:
        return ""
    shas = protocol.get("dataset_sha256") or {}
    named = ", ".join(f"{i} (sha256 {str(shas.get(i, '?'))[:12]}…)" for i in ids)
    return (f"Other data: the runs read {named}, not the published bytes; they compare with "
            "runs on the same bytes only. ")


def markdown_table(board: dict[str, Any]) -> str:
    """The leaderboard as a markdown table: the closed-loop columns first (success, median
    relative cost, score: :data:`TABLE_METRICS`), each cell by :func:`cell_text` (its
    stratified interval where it has one, else the mean and its ci95 over seeds), marked by
    :func:`column_marks` (bold: disjoint from every other row; ≈: tied with the leader), the
    paper's imitation MSEs beside ours."""
    paper = {(r["env_id"], r["policy"]): r for r in board.get("reference", [])}
    cols = [m for m in TABLE_METRICS if any(m in r["metrics"] for r in board["rows"])]
    head = ["env", "policy", "seeds"] + cols + (["paper mse_test", "paper mse_test_ood"]
                                                 if paper else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    by_env = _rows_by_env(board)
    for env_id, rows in by_env.items():
        marks = {m: column_marks(rows, m) for m in cols}
        for i, row in enumerate(rows):
            seeds = str(row["n_seeds"])
            if row.get("n_failed"):
                seeds += f" ({row['n_failed']} failed)"
            cells = [env_id, f"{row['policy']} (T={row['horizon']})", seeds]
            cells += [_marked(cell_text(row["metrics"].get(m), row["n_seeds"]), marks[m][i])
                      for m in cols]
            ref = paper.get((env_id, row["policy"]))
            if paper:
                cells += ([format_number(ref["mse_test"]), format_number(ref["mse_test_ood"])]
                          if ref else ["–", "–"])
            lines.append("| " + " | ".join(cells) + " |")
    if board.get("experts"):
        lines += ["", "The data's expert in the same closed loop (score 100 where it is the best "
                  "reference):", "",
                  "| env | expert | " + " | ".join(EXPERT_METRICS) + " |",
                  "|---|---|" + "---|" * len(EXPERT_METRICS)]
        for e in board["experts"]:
            lines.append("| " + " | ".join(
                [e["env_id"], f"{e['expert']} ({e['dataset_id']})"]
                + [format_number(e.get(k)) for k in EXPERT_METRICS]) + " |")
            if e.get("step_ms_compiled") is not None:
                lines.append(compiled_expert_row(e["env_id"], e, len(EXPERT_METRICS)))
        if board.get("expert_timing"):
            t = board["expert_timing"]
            lines += ["", f"\"Compiled\": the same MPC on the compiled Box-DDP ({t['solver']}), "
                      f"timed by {t['protocol']} on {t.get('cpu') or 'an unrecorded CPU'} "
                      "(`expert_timing.json`); 〃: as the row above."]
    proto = board.get("protocol", {})
    lines += ["", f"Protocol: {proto.get('epochs')} epochs, horizon {proto.get('horizon')}, "
                  f"seeds {proto.get('seeds')}, tracks {', '.join(proto.get('tracks', []))}. "
                  + (f"Partial: {proto['partial']}. " if proto.get("partial") else "")
                  + unpublished_note(proto)
                  + f"{_INTERVALS_LEGEND} {MARKS_LEGEND}. Closed-loop score: 0 = the better of "
                  "random actions and the zero action, 100 = the best reference controller; "
                  "relative cost: J_i / J_expert,i − 1 per episode against the data's expert "
                  "from the same start (a diverged episode counts as the worst, ∞)."
                  + (" The paper's columns are its published test MSEs (other data and "
                     "dynamics: a reference, not a target)." if paper else ""), ""]
    families = families_table(board)
    if families:
        lines += [families]
    return "\n".join(lines)


#: How the tables' cells read.
_INTERVALS_LEGEND = (f"Closed-loop cells: value [95% interval], a stratified bootstrap over "
                     f"seeds, then episodes within each seed ({RESAMPLES} resamples); other "
                     f"cells: mean [95% interval], a percentile bootstrap of the mean over seeds "
                     f"({SEED_RESAMPLES:,} resamples); digits as the interval supports; (n=k): "
                     "over the k seeds with a value (a null score or a failed run is not one);")




def comparison_table(board: dict[str, Any]) -> str:
    """The imitation MSEs beside the paper's, one line per env and policy, with the closed-loop
    score and success under the OOD box (the README shows this for the committed paper preset).

    Cells read as :func:`cell_text` (``mean [ci95] (paper)`` for the MSEs); bold marks the
    lowest OOD MSE per env where its interval is disjoint from every other row's, ≈ the leader
    and the rows whose intervals overlap its own (:func:`column_marks`).
    """
    paper = {(r["env_id"], r["policy"]): r for r in board.get("reference", [])}
    head = ["env", "policy", "test MSE (paper)", "test_ood MSE (paper)",
            "OOD closed-loop score", "OOD success"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for env_id, rows in _rows_by_env(board).items():
        marks = column_marks(rows, "mse_test_ood")
        for i, row in enumerate(rows):
            ref = paper.get((env_id, row["policy"]), {})
            cells = [env_id, row["policy"]]
            for m in ("mse_test", "mse_test_ood"):
                text = cell_text(row["metrics"].get(m), row["n_seeds"])
                if m == "mse_test_ood":
                    text = _marked(text, marks[i])
                cells.append(f"{text} ({format_number(ref[m])})" if m in ref else text)
            for m in ("closed_loop_score_ood", "success_ood"):
                cells.append(cell_text(row["metrics"].get(m), row["n_seeds"]))
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def closed_loop_table(board: dict[str, Any]) -> str:
    """The closed-loop columns, one line per env and policy, then the data's expert (the
    README shows this for the committed mpc preset): success, median relative cost and score,
    in-dist and OOD, each with its stratified interval (:func:`cell_text`; the mean and its
    ci95 over seeds for a board from before per-episode records), and ms per control step
    (batch 1, one thread; the mean and its ci95 over seeds). Marks by :func:`column_marks`
    among the learned policies (bold: disjoint from every other row; ≈: tied with the leader).
    The expert's relative cost is 0 by definition."""
    metrics = (*CLOSED_LOOP_METRICS, "step_ms")
    head = ["env", "policy", "success in-dist", "success OOD", "rel. cost in-dist (median)",
            "rel. cost OOD (median)", "score in-dist", "score OOD", "ms per step"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    experts = {e["env_id"]: e for e in board.get("experts", [])}
    for env_id, rows in _rows_by_env(board).items():
        marks = {m: column_marks(rows, m) for m in metrics}
        for i, row in enumerate(rows):
            cells = [env_id, row["policy"]]
            cells += [_marked(cell_text(row["metrics"].get(m), row["n_seeds"]), marks[m][i])
                      for m in metrics]
            lines.append("| " + " | ".join(cells) + " |")
        e = experts.get(env_id)
        if e is not None:
            own = {"rel_cost_median_test": "0", "rel_cost_median_ood": "0"}
            lines.append("| " + " | ".join(
                [env_id, f"*the data's {e['expert']}*"]
                + [own.get(m) or format_number(e.get(m)) for m in metrics]) + " |")
            if e.get("step_ms_compiled") is not None:
                lines.append(compiled_expert_row(env_id, e, len(metrics)))
    return "\n".join(lines) + "\n"


def compiled_expert_row(env_id: str, expert: dict[str, Any], columns: int) -> str:
    """The table row of the data's MPC re-timed on the compiled Box-DDP (:mod:`~.compute`):
    its ms per step in the last column, the rest as the row above (the same plans)."""
    return "| " + " | ".join([env_id, f"*the data's {expert['expert']}, compiled*"]
                             + ["〃"] * (columns - 1)
                             + [format_number(expert["step_ms_compiled"])]) + " |"


def to_csv(board: dict[str, Any]) -> str:
    """One line per (env, policy, horizon): mean, std, median, ci95 (over seeds), n and n_null
    of every metric, and for the closed-loop cells their stratified interval (estimate, lo,
    hi; ``inf`` where unbounded, empty where none)."""
    present = [m for r in board["rows"] for m in r["metrics"]]
    metrics = [m for m in SCALAR_METRICS if m in present]
    metrics += sorted(set(present) - set(metrics), key=present.index)
    with_interval = {m for r in board["rows"] for m, s in r["metrics"].items()
                     if "interval" in s}
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    header = ["env_id", "policy", "horizon", "n_seeds", "n_failed"]
    for m in metrics:
        header += [f"{m}_mean", f"{m}_std", f"{m}_median", f"{m}_ci95_lo", f"{m}_ci95_hi",
                   f"{m}_n", f"{m}_n_null"]
        if m in with_interval:
            header += [f"{m}_interval_estimate", f"{m}_interval_lo", f"{m}_interval_hi",
                       f"{m}_interval_seeds"]
    writer.writerow(header)
    for row in board["rows"]:
        line = [row["env_id"], row["policy"], row["horizon"], row["n_seeds"],
                row.get("n_failed", 0)]
        for m in metrics:
            s = row["metrics"].get(m)
            line += ([("" if v is None else v) for v in (s["mean"], s["std"], s["median"],
                                                          *s["ci95"])]
                     + [s.get("n", ""), s.get("n_null", "")] if s else [""] * 7)
            if m in with_interval:
                iv = (s or {}).get("interval")
                if iv is None:
                    line += [""] * 4
                else:
                    line += [("" if v is None else v) for v in record_values(iv)]
                    line.append(iv.get("seeds", ""))
        writer.writerow(line)
    return buf.getvalue()


def _reference_lookup() -> Any:
    """``lookup(dataset_id, env_id or None)`` -> the references (memoised for one call)."""
    from kcpo_gym.leaderboard.references import references

    memo: dict[tuple[str, str | None], dict[str, Any]] = {}

    def lookup(dataset_id: str, env_id: str | None = None) -> dict[str, Any]:
        if (dataset_id, env_id) not in memo:
            memo[(dataset_id, env_id)] = references(dataset_id, env_id)
        return memo[(dataset_id, env_id)]

    return lookup


def _box_lookup() -> Any:
    """``lookup(dataset_id, families, episodes, seed, curve_scales)`` ->
    :func:`~.references.box_references` (memoised for one call)."""
    from kcpo_gym.leaderboard.references import box_references

    memo: dict[tuple[Any, ...], dict[str, Any]] = {}

    def lookup(dataset_id: str, families: Any = (), episodes: int = 40, seed: int = 0,
               curve_scales: Any = None) -> dict[str, Any]:
        key = (dataset_id, tuple(families), int(episodes), int(seed),
               None if curve_scales is None else tuple(curve_scales))
        if key not in memo:
            memo[key] = box_references(*key)
        return memo[key]

    return lookup


def _higher_is_better(metric: str) -> bool:
    """Whether a higher value of ``metric`` is better (:data:`HIGHER_IS_BETTER`, and every
    family's success; a family's relative cost and generalization gap: lower)."""
    return metric in HIGHER_IS_BETTER or metric.startswith("success_family_")


def _family_values(run: dict[str, Any], box_lookup: Any
                   ) -> dict[str, dict[str, tuple[np.ndarray | None, str | None]]]:
    """One run's per-episode values per family: ``{family: {"success": ([n] 0/1, None),
    "rel_cost": ([n], None) or (None, reason)}}`` against the data's MPC on the run's own
    families' boxes (:func:`~.tracks.family_relative_costs`)."""
    from kcpo_gym.leaderboard.tracks import family_relative_costs

    refs = box_lookup(run["dataset_id"], run["families"], run["family_episodes"],
                      run["family_seed"])["families"]
    return {p["family"]: {"success": (np.asarray(p["success"], dtype=np.float64), None),
                          "rel_cost": family_relative_costs(p["cost"], refs[p["family"]])}
            for p in run["metrics"]["closed_loop_families"]}


def _with_families(members: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in members if r.get("status", "ok") == "ok"
            and r["metrics"].get("closed_loop_families")]


def _family_cells(members: list[dict[str, Any]], box_lookup: Any
                  ) -> tuple[dict[str, dict[str, Any]], list[dict[str, Any]]] | None:
    """A row's family cells (module docstring) and its families' MPC record ``[{"family",
    "episodes", "seed", "expert_success", "expert_fails"}]``; None when no run has them."""
    from kcpo_gym.leaderboard.tracks import family_tag

    have = _with_families(members)
    if not have:
        return None
    values = [_family_values(r, box_lookup) for r in have]
    order = [p["family"] for p in have[0]["metrics"]["closed_loop_families"]]
    cells: dict[str, dict[str, Any]] = {}
    meta = []
    for family in order:
        tag = family_tag(family)
        per_seed = [v[family] for v in values if family in v]
        found = _intervals(per_seed, {f"success_{tag}": ("success", "mean"),
                                      f"rel_cost_median_{tag}": ("rel_cost", "median"),
                                      f"rel_cost_iqm_{tag}": ("rel_cost", "iqm")})
        for name, record in found.items():
            cells[name] = summarise(r["metrics"].get(name) for r in members)
            cells[name]["interval"] = record
        ref = box_lookup(have[0]["dataset_id"], have[0]["families"], have[0]["family_episodes"],
                         have[0]["family_seed"])["families"][family]
        meta.append({"family": family, "episodes": have[0]["family_episodes"],
                     "seed": have[0]["family_seed"],
                     "expert_success": float(ref["success"]["expert"]),
                     "expert_fails": _expert_fails(ref["success"]["expert"])})
    if "train" in order:
        for family in order:
            if family == "train":
                continue
            tag = family_tag(family)
            both = [v for v in values if "train" in v and family in v]
            gap = stratified_gap([v["train"]["success"][0] for v in both],
                                 [v[family]["success"][0] for v in both])
            name = f"gap_{tag}"

            def one(r: dict[str, Any], tag: str = tag) -> float | None:
                a = r["metrics"].get("success_family_train")
                b = r["metrics"].get(f"success_{tag}")
                return None if a is None or b is None else a - b

            cells[name] = summarise(one(r) for r in members)
            cells[name]["interval"] = interval_record(gap)
    return cells, meta


def _expert_fails(share: float) -> bool:
    """Whether the data's expert fails at a family or scale where it succeeds in ``share`` of
    the episodes (:data:`~.references.EXPERT_FAILS_BELOW`, read at call time: the one
    threshold of the track, the references and the board)."""
    from kcpo_gym.leaderboard import references

    return bool(share < references.EXPERT_FAILS_BELOW)


def families_aggregate(runs: Iterable[dict[str, Any]], box_lookup: Any = None
                       ) -> list[dict[str, Any]]:
    """Per policy and family, across envs: ``{"policy", "family", "envs": [env ids],
    "success": interval record (mean), "rel_cost_iqm": interval record (IQM over envs × seeds
    × episodes, stratified by env: :func:`~.statistics.stratified_bootstraps_across`; the
    envs where the MPC fails under the family are left out, ``rel_cost_envs`` names the
    others)}``."""
    box_lookup = box_lookup or _box_lookup()
    by: dict[tuple[str, str], dict[str, list[Any]]] = defaultdict(lambda: defaultdict(list))
    policies: list[str] = []
    families: list[str] = []
    for run in sorted(_with_families(list(runs)), key=lambda r: (r["env_id"], r["seed"])):
        policies.append(run["policy"])
        for family, v in _family_values(run, box_lookup).items():
            families.append(family)
            by[(run["policy"], family)][run["env_id"]].append(v)
    out = []
    for policy in dict.fromkeys(policies):
        for family in dict.fromkeys(families):
            envs = by.get((policy, family), {})
            if not envs:
                continue
            success = stratified_bootstraps_across(
                [[v["success"][0] for v in seeds] for seeds in envs.values()], ["mean"])["mean"]
            scored = {e: [v["rel_cost"][0] for v in seeds] for e, seeds in envs.items()
                      if all(v["rel_cost"][0] is not None for v in seeds)}
            rel = (interval_record(stratified_bootstraps_across(list(scored.values()),
                                                                ["iqm"])["iqm"])
                   if scored else interval_record(None, "the data's MPC fails under this "
                                                        "family in every env"))
            out.append({"policy": policy, "family": family, "envs": sorted(envs),
                        "success": interval_record(success), "rel_cost_iqm": rel,
                        "rel_cost_envs": sorted(scored)})
    return out


def families_table(board: dict[str, Any]) -> str:
    """The box families in markdown (``""`` for a board without them): per env, family and
    row, success, the median relative cost against the data's MPC on the same start and box
    (not scored where the MPC fails there) and the generalization gap (success on ``train``
    minus success on the family), each cell by :func:`cell_text` with the marks of
    :func:`column_marks` (per env and column; the gap: lower is better); then the aggregate
    across envs (:func:`families_aggregate`)."""
    from kcpo_gym.leaderboard.tracks import family_tag

    by_env = {e: [r for r in rows if "families" in r] for e, rows in _rows_by_env(board).items()}
    by_env = {e: rows for e, rows in by_env.items() if rows}
    if not by_env:
        return ""
    head = ["env", "family", "MPC success", "policy", "seeds", "success",
            "rel. cost (median)", "gap (train − family)"]
    lines = ["Box families: closed-loop episodes under named families of boxes from the test "
             "starts (the boxes drawn from a seed and recorded in the run files).", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for env_id, rows in by_env.items():
        for meta in rows[0]["families"]:
            family, tag = meta["family"], family_tag(meta["family"])
            cols = [f"success_{tag}", f"rel_cost_median_{tag}", f"gap_{tag}"]
            marks = {m: column_marks(rows, m) for m in cols}
            mpc = f"{meta['expert_success']:.0%}" + (" (fails)" if meta["expert_fails"] else "")
            for i, row in enumerate(rows):
                cells = [env_id, family, mpc, row["policy"], str(row["n_seeds"])]
                for m in cols:
                    if m not in row["metrics"]:
                        cells.append("–")
                    elif m.startswith("rel_cost") and meta["expert_fails"]:
                        cells.append("not scored (MPC fails)")
                    else:
                        cells.append(_marked(cell_text(row["metrics"][m], row["n_seeds"]),
                                             marks[m][i]))
                lines.append("| " + " | ".join(cells) + " |")
    agg = board.get("families_aggregate") or []
    if agg:
        lines += ["", "Across envs (stratified by env): success, and the IQM of the relative "
                      "cost over envs × seeds × episodes (envs where the MPC fails left out).",
                  "", "| family | policy | envs | success | rel. cost (IQM) |",
                  "|---|---|---|---|---|"]
        for e in sorted(agg, key=lambda e: (e["family"], e["policy"])):
            cells = [e["family"], e["policy"], str(len(e["envs"]))]
            for key in ("success", "rel_cost_iqm"):
                cells.append(cell_text({"interval": e[key]}, 0))
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _twin_env(env_id: str) -> str | None:
    """The env the ``mismatch`` track scores ``env_id``'s runs in (its engine twin)."""
    from kcpo_gym.leaderboard.tracks import TRACKS

    return TRACKS["mismatch"].twins.get(env_id)


def episode_scores(costs: Any, entry: dict[str, Any]) -> tuple[np.ndarray | None, str | None]:
    """The per-episode normalized score: :func:`~.references.closed_loop_score` (the one
    formula) on each episode's cost ``costs [B]`` (null: diverged) with one box's references
    ``entry``; a diverged episode scores ``-inf`` (the worst). ``(scores [B], None)``, or
    ``(None, reason)`` where the marks are too close for any score."""
    from kcpo_gym.leaderboard.references import closed_loop_score

    probe, reason = closed_loop_score(entry["J_0"], entry)
    if probe is None:
        return None, reason
    return np.array([-math.inf if c is None or not math.isfinite(c)
                     else closed_loop_score(c, entry)[0] for c in costs], dtype=np.float64), None


def episode_values(run: dict[str, Any], prefix: str, box: str, lookup: Any = None
                   ) -> dict[str, tuple[np.ndarray | None, str | None]] | None:
    """The per-episode values of one run's closed-loop record under ``box`` (``"test"`` or
    ``"test_ood"``; ``prefix`` ``""`` or ``"mismatch_"``): ``{"success": ([B] 0/1, None),
    "score": ([B], None) (:func:`episode_scores`), "rel_cost": ([B], None)
    (:func:`~.metrics.relative_costs`, ``inf`` where diverged)}``, each ``(None, reason)``
    where it cannot be had (references without per-episode expert costs, marks too close).
    None when the run holds no per-episode record (a run from before them, a failed run).
    ``lookup(dataset_id, env_id)`` gives the references (default
    :func:`~.references.references`)."""
    from kcpo_gym.leaderboard.metrics import relative_costs

    tag = dict(_BOXES)[box]
    record = run.get("metrics", {}).get(f"{prefix}closed_loop_episodes_{tag}")
    if record is None or run.get("status", "ok") != "ok":
        return None
    lookup = lookup or _reference_lookup()
    env = _twin_env(run["env_id"]) if prefix else None
    entry = lookup(run["dataset_id"], env)["boxes"][box]
    out: dict[str, tuple[np.ndarray | None, str | None]] = {
        "success": (np.asarray(record["success"], dtype=np.float64), None),
        "score": episode_scores(record["cost"], entry)}
    expert = entry.get("episode_cost", {}).get("expert")
    out["rel_cost"] = ((None, "the references hold no per-episode costs of the data's expert")
                       if expert is None else (relative_costs(record["cost"], expert), None))
    return out


def _intervals(values: list[dict[str, tuple[np.ndarray | None, str | None]]],
               cells: dict[str, tuple[str, str]]) -> dict[str, dict[str, Any]]:
    """``{cell: interval record}`` for ``cells`` (name -> (value kind, statistic)) over the
    seeds' :func:`episode_values` (one resampling per value kind)."""
    out: dict[str, dict[str, Any]] = {}
    kinds: dict[str, list[tuple[str, str]]] = defaultdict(list)
    for name, (kind, stat) in cells.items():
        kinds[kind].append((name, stat))
    for kind, wanted in kinds.items():
        reasons = [v[kind][1] for v in values if v[kind][0] is None]
        if reasons:
            for name, _ in wanted:
                out[name] = interval_record(None, reasons[0])
            continue
        found = stratified_bootstraps([v[kind][0] for v in values], [s for _, s in wanted])
        for name, stat in wanted:
            out[name] = interval_record(found[stat])
    return out


def _closed_loop_cells(members: list[dict[str, Any]], lookup: Any) -> dict[str, dict[str, Any]]:
    """The stratified intervals of a row's closed-loop cells (:data:`CLOSED_LOOP_CELLS`, per
    box and prefix) from its runs' per-episode records; a cell whose runs hold no record
    gets a null interval with that reason."""
    out: dict[str, dict[str, Any]] = {}
    for prefix in ("", "mismatch_"):
        for box, tag in _BOXES:
            key = f"{prefix}closed_loop_episodes_{tag}"
            values = [v for v in (episode_values(r, prefix, box, lookup) for r in members)
                      if v is not None]
            if not values:
                for base in CLOSED_LOOP_CELLS:  # runs from before the per-episode record
                    name = f"{prefix}{base}_{tag}"
                    if any(name in r["metrics"] for r in members):
                        out[name] = interval_record(
                            None, f"the run files hold no {key} (no per-episode record)")
                continue
            cells = {f"{prefix}{base}_{tag}": spec for base, spec in CLOSED_LOOP_CELLS.items()}
            out.update(_intervals(values, cells))
    return out


def _closed_loop_curve(members: list[dict[str, Any]], lookup: Any, box_lookup: Any = None
                       ) -> list[dict[str, Any]] | None:
    """A row's closed-loop OOD curve over its seeds: per scale ``{"label", "scale", "box",
    "success": interval record (mean), "rel_cost_median": interval record (median),
    "expert_success": the data's expert's share there (None: the references hold no curve),
    "expert_fails": whether it is under :data:`EXPERT_FAILS_BELOW` (then relative cost is
    null, with the reason)}``; None when no run has the curve."""
    from kcpo_gym.leaderboard.tracks import family_relative_costs

    have = [r for r in members if r.get("status", "ok") == "ok"
            and r["metrics"].get("closed_loop_curve")]
    if not have:
        return None
    points = []
    for first in have[0]["metrics"]["closed_loop_curve"]:
        label = first["label"]
        per_run = []
        for r in have:
            match = [q for q in r["metrics"]["closed_loop_curve"] if q["label"] == label]
            if r.get("curve_scales") is not None:  # a board's own scales: the box references
                curve = (box_lookup or _box_lookup())(
                    r["dataset_id"], curve_scales=r["curve_scales"])["curve"]
            else:
                curve = lookup(r["dataset_id"]).get("curve", [])
            ref = {q["label"]: q for q in curve}.get(label)
            if match:
                per_run.append((match[0], ref))
        ref0 = per_run[0][1]
        expert_success = None if ref0 is None else float(ref0["success"]["expert"])
        fails = None if expert_success is None else _expert_fails(expert_success)
        values = []
        for point, ref in per_run:
            success = np.asarray(point["success"], dtype=np.float64)
            if ref is None:
                rel = (None, "the references hold no closed-loop curve of the data's expert")
            else:  # not scored where the expert fails (the families' rule, one definition)
                rel = family_relative_costs(point["cost"], ref)
            values.append({"success": (success, None), "rel_cost": rel})
        found = _intervals(values, {"success": ("success", "mean"),
                                    "rel_cost_median": ("rel_cost", "median")})
        points.append({"label": label, "scale": first["scale"], "box": first["box"],
                       "success": found["success"], "rel_cost_median": found["rel_cost_median"],
                       "expert_success": expert_success, "expert_fails": fails})
    return points


def budget_runs(board_dir: str | os.PathLike[str]) -> dict[str, list[dict[str, Any]]]:
    """The data-budget sweep of the dense board in ``board_dir``: ``{"K<k>" label: runs}`` per
    sub-board ``board_dir/budget/K<k>/`` (a board directory with its ``leaderboard.json``;
    its valid run files, each trained on the first k train episodes), in increasing k, then
    ``"all"``: the main board's runs. Every entry keeps only the budget's seeds (the main
    protocol's ``budget.seeds``, default :data:`~.presets.BUDGET_SEEDS`), so every K compares
    the same seeds. ``ValueError`` naming ``board_dir`` when it holds no sub-board, or when a run of
    ``K<k>`` was trained on another number of episodes."""
    from kcpo_gym.leaderboard.schema import read_board, read_run

    root = Path(board_dir)
    subs = []
    for path in root.glob("budget/K*/leaderboard.json"):
        match = re.fullmatch(r"K(\d+)", path.parent.name)
        if match:
            subs.append((int(match.group(1)), path.parent))
    if not subs:
        raise ValueError(f"board_dir: {root} holds no data-budget sub-board "
                         "(budget/K<k>/leaderboard.json)")
    main = read_board(root)
    seeds = set((main["protocol"].get("budget") or {}).get("seeds", BUDGET_SEEDS))

    def runs_of(directory: Path) -> list[dict[str, Any]]:
        found = (read_run(p) for p in sorted((directory / "runs").glob("*.json")))
        return [r for r in found if r is not None and r["seed"] in seeds]

    out: dict[str, list[dict[str, Any]]] = {}
    for k, directory in sorted(subs):
        runs = runs_of(directory)
        for r in runs:
            if r.get("train_episodes") != k:
                raise ValueError(f"board_dir: {directory.name}: the run {r['policy']} seed "
                                 f"{r['seed']} of {r['env_id']} was trained on "
                                 f"{r.get('train_episodes')} episodes, not {k}")
        out[f"K{k}"] = runs
    out["all"] = runs_of(root)
    return out


def budget_summary(board_dir: str | os.PathLike[str], box: str = "test"
                   ) -> list[dict[str, Any]]:
    """Per (env, policy, budget) of :func:`budget_runs`: ``{"env_id", "policy", "budget"
    ("K<k>" or "all"), "seeds": [...], "success": interval record, "rel_cost_median":
    interval record}`` under ``box`` (``"test"`` or ``"test_ood"``), the stratified intervals
    of :mod:`~.statistics` from the runs' per-episode records."""
    if box not in dict(_BOXES):
        raise ValueError(f"box: expected 'test' or 'test_ood', got {box!r}")
    lookup = _reference_lookup()
    out = []
    for label, runs in budget_runs(board_dir).items():
        groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
        for r in runs:
            groups[(r["env_id"], r["policy"])].append(r)
        for (env_id, policy), members in sorted(groups.items()):
            members.sort(key=lambda r: r["seed"])
            values = [v for v in (episode_values(r, "", box, lookup) for r in members)
                      if v is not None]
            if values:
                found = _intervals(values, {"success": ("success", "mean"),
                                            "rel_cost_median": ("rel_cost", "median")})
            else:
                none = interval_record(None, "the run files hold no per-episode record")
                found = {"success": none, "rel_cost_median": none}
            out.append({"env_id": env_id, "policy": policy, "budget": label,
                        "seeds": [r["seed"] for r in members], **found})
    return out


def budget_table(board_dir: str | os.PathLike[str], box: str = "test") -> str:
    """The data-budget table (markdown) of the dense board in ``board_dir``: per env, one row
    per policy, one column per budget K (the sub-boards ``budget/K<k>/``, then ``all``, the
    main board on the same seeds), cells ``success / median relative cost`` under ``box``,
    each ``value [95% interval]`` (:func:`budget_summary`, :func:`cell_text`'s format)."""
    entries = budget_summary(board_dir, box)
    labels = list(dict.fromkeys(e["budget"] for e in entries))
    order = sorted(labels, key=lambda b: (b == "all", int(b[1:]) if b != "all" else 0))
    cells = {(e["env_id"], e["policy"], e["budget"]): e for e in entries}
    seeds = sorted({s for e in entries for s in e["seeds"]})
    where = "in-dist" if box == "test" else "OOD"
    lines = []
    for env_id in dict.fromkeys(e["env_id"] for e in entries):
        lines += [f"**{env_id}**, {where} box: success / median relative cost against K, the "
                  f"number of train episodes (seeds {', '.join(map(str, seeds))})", "",
                  "| policy | " + " | ".join("all" if b == "all" else f"K={b[1:]}"
                                             for b in order) + " |",
                  "|---|" + "---|" * len(order)]
        for policy in dict.fromkeys(e["policy"] for e in entries if e["env_id"] == env_id):
            row = [policy]
            for b in order:
                e = cells.get((env_id, policy, b))
                if e is None:
                    row.append("–")
                    continue
                n = len(seeds)
                row.append(" / ".join(cell_text({"interval": e[k], "mean": None}, n)
                                      for k in ("success", "rel_cost_median")))
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    lines.append(_INTERVALS_LEGEND.split(";")[0] + ".")
    return "\n".join(lines) + "\n"


# -- the boards' plain words ----------------------------------------------------------------------
#: How the plain words name a policy and an env.
POLICY_NAMES = {"kcpo": "KCPO", "rnn": "the RNN", "reflexnet": "ReflexNet",
                "riccatinet": "RiccatiNet"}
ENV_NAMES = {"KCPO/Pendulum-v0": "pendulum", "KCPO/CartpoleSwingUp-v0": "cart-pole",
             "KCPO/Reacher-v0": "reacher", "KCPO/DifferentialDrive-v0": "differential drive",
             "KCPO/DifferentialDrive-v1": "differential drive"}
#: Metrics the plain words print as percentages.
_PERCENT = ("success_test", "success_ood")


def _name(policy: str) -> str:
    return POLICY_NAMES.get(policy, policy)


def _join(items: list[str]) -> str:
    """``a``, ``a and b``, ``a, b and c``."""
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _words_value(summary: dict[str, Any] | None, metric: str, interval: bool = True) -> str:
    """One cell in the plain words: as :func:`cell_text` prints it (its interval with it
    unless ``interval`` is false), success in percent (the interval's numbers too)."""
    shown = cell_interval(summary)
    if shown is None:
        return "–"
    scale = 100.0 if metric in _PERCENT else 1.0
    value, lo, hi = (scale * v for v in shown)
    spread = _spread(value, lo, hi)
    unit = "%" if metric in _PERCENT else ""
    text = f"{format_number(value, spread)}{unit}"
    if interval and (lo, hi) != (value, value):
        text += f" [{format_number(lo, spread)}, {format_number(hi, spread)}]"
    return text


def column_words(rows: list[dict[str, Any]], metric: str) -> str:
    """One env's column in words, by :func:`column_marks`: the bold leader (``"X v [lo, hi],
    bold"``) or the tie (``"a tie of X v [..] and Y v [..]"``: the leader and every row whose
    interval overlaps its own), then the other rows in order of value (``"then Z v [..]"``);
    ``rows`` of one env."""
    marks = column_marks(rows, metric)
    higher = metric in HIGHER_IS_BETTER
    have = [i for i, r in enumerate(rows) if cell_interval(r["metrics"].get(metric))]
    have.sort(key=lambda i: (-1 if higher else 1) * cell_interval(rows[i]["metrics"][metric])[0])

    def item(i: int) -> str:
        return f"{_name(rows[i]['policy'])} {_words_value(rows[i]['metrics'][metric], metric)}"

    marked = [i for i in have if marks[i] is not None]
    rest = [item(i) for i in have if marks[i] is None]
    if not marked:
        return _join([item(i) for i in have])
    if marks[marked[0]] == "best":
        head = f"{item(marked[0])}, bold"
    else:
        head = f"a tie of {_join([item(i) for i in marked])}"
    return head + (f"; then {_join(rest)}" if rest else "")


def dense_board_words(board_dir: str | os.PathLike[str]) -> str:
    """The README's plain words on the dense board in ``board_dir`` (a markdown list), every
    number and every tie generated from its ``leaderboard.json`` and its data-budget
    sub-boards (:func:`column_words`, :func:`budget_words`), so the words cannot drift from
    the table: per env, in-dist success, OOD success and the OOD median relative cost (bold
    and ≈ as in the table), the best learned success against the data's MPC, then the data
    budget."""
    from kcpo_gym.leaderboard.schema import read_board

    board = read_board(Path(board_dir))
    by_env = _rows_by_env(board)
    order = sorted(by_env, key=lambda e: ENV_NAMES.get(e, e))
    n_seeds = sorted({r["n_seeds"] for r in board["rows"]})
    seeds = "/".join(map(str, n_seeds))
    lines = [f"In plain words (generated from the board: {len(order)} envs × "
             f"{len({r['policy'] for r in board['rows']})} policies × {seeds} seeds; "
             "bold: the leader's interval is apart from every other policy's; a tie: the leader "
             "and every policy whose interval overlaps the leader's):", ""]
    for metric, title in (("success_test", "In-dist success"),
                          ("success_ood", "Success under the OOD box"),
                          ("rel_cost_median_ood", "Median relative cost under the OOD box "
                                                  "(above the MPC's cost from the same start)")):
        parts = [f"{ENV_NAMES.get(e, e)}: {column_words(by_env[e], metric)}" for e in order]
        lines.append(f"- **{title}**: " + "; ".join(parts) + ".")
    experts = {e["env_id"]: e for e in board.get("experts", [])}
    if experts:
        parts = []
        for e in order:
            best = []
            for m in ("success_test", "success_ood"):
                top = max((r for r in by_env[e] if cell_interval(r["metrics"].get(m))),
                          key=lambda r: cell_interval(r["metrics"][m])[0])
                best.append(f"{_words_value(top['metrics'][m], m, False)} "
                            f"({_name(top['policy'])})")
            ex = experts.get(e, {})
            parts.append(f"{ENV_NAMES.get(e, e)} {best[0]} and {best[1]}, the MPC "
                         f"{_percent(ex.get('success_test'))} and "
                         f"{_percent(ex.get('success_ood'))}")
        lines.append("- **The best learned success against the data's MPC** (in-dist, then "
                     "under the OOD box): " + "; ".join(parts) + ".")
        compute = compute_words(board)
        if compute:
            lines.append(compute)
    budget = budget_words(board_dir)
    if budget:
        lines.append(f"- **The data budget** (the docs have its tables): {budget}")
    return "\n".join(_wrap(line) for line in lines) + "\n"


def compute_words(board: dict[str, Any]) -> str:
    """The board's compute axis in words (``""`` without step times): the learned policies'
    ms per control step, the data's MPC's as the runs timed it, and, where the board has an
    ``expert_timing.json`` (:mod:`~.compute`), the same MPC compiled; then the ratio of the
    fastest learned policy to the compiled MPC (else to the MPC as the runs timed it) per env,
    said whichever way it falls."""
    learned = [r["metrics"]["step_ms"]["mean"] for r in board["rows"]
               if (r["metrics"].get("step_ms") or {}).get("mean") is not None]
    experts = [e for e in board.get("experts", []) if e.get("step_ms") is not None]
    if not learned or not experts:
        return ""

    def short(x: float) -> str:  # two or three digits: what a timing supports
        return f"{x:.0f}" if x >= 10 else f"{x:.1f}" if x >= 1 else f"{x:.2f}"

    def span(values: list[float]) -> str:
        lo, hi = short(min(values)), short(max(values))
        return lo if lo == hi else f"{lo}–{hi}"

    mpc = span([e["step_ms"] for e in experts])
    text = (f"- **Per-step cost** (batch 1, one thread): the learned policies take "
            f"{span(learned)} ms a control step, the data's MPC {mpc} ms as the runs timed it")
    compiled = [e for e in experts if e.get("step_ms_compiled") is not None]
    timed = [(e["env_id"], e["step_ms_compiled"]) for e in compiled] or \
        [(e["env_id"], e["step_ms"]) for e in experts]
    ratios = []
    for env_id, mpc_ms in timed:
        fastest = [r["metrics"]["step_ms"]["mean"] for r in board["rows"]
                   if r["env_id"] == env_id
                   and (r["metrics"].get("step_ms") or {}).get("mean") is not None]
        if fastest:
            ratios.append(min(fastest) / mpc_ms)
    what = "the compiled MPC" if compiled else "the data's MPC"
    if not ratios:
        verdict = ""
    elif min(ratios) >= 1:
        verdict = (f"on every env {what} is faster than every learned policy (the fastest "
                   f"learned policy takes {span(ratios)}× as long)")
    elif max(ratios) <= 1:
        verdict = (f"on every env the fastest learned policy is faster than {what} (which "
                   f"takes {span([1 / r for r in ratios])}× as long)")
    else:
        verdict = f"the fastest learned policy takes {span(ratios)}× as long as {what}, env by env"
    if compiled:
        text += (f", and {span([e['step_ms_compiled'] for e in compiled])} ms on the compiled "
                 f"Box-DDP (the same MPC, `expert_timing.json`)")
    return text + (f": {verdict}." if verdict else ".")


def _wrap(line: str, width: int = 100) -> str:
    """A markdown paragraph or list item wrapped to ``width`` columns (never at a hyphen,
    inside an interval or inside ``K = k``)."""
    import textwrap

    if not line:
        return line
    glued = re.sub(r"\[[^\]]*\]|K = \d+", lambda m: m.group(0).replace(" ", "\x00"), line)
    indent = "  " if line.startswith("- ") else ""
    return textwrap.fill(glued, width, subsequent_indent=indent, break_on_hyphens=False,
                         break_long_words=False).replace("\x00", " ")


def _percent(share: float | None) -> str:
    """A share in whole percent, or to one decimal where it is not whole (``0.9667`` ->
    ``"96.7%"``, ``0.65`` -> ``"65%"``); None -> ``"–"``."""
    if share is None:
        return "–"
    return f"{100.0 * share:.1f}".rstrip("0").rstrip(".") + "%"


def _budget_range(entries: list[dict[str, Any]]) -> str:
    """``lo–hi%``: the range of the entries' success estimates."""
    values = [record_values(e["success"])[0] for e in entries
              if record_values(e["success"])[0] is not None]
    a, b = _percent(min(values)), _percent(max(values))
    return a if a == b else f"{a[:-1]}–{b}"


def budget_words(board_dir: str | os.PathLike[str]) -> str:
    """The data budget of the dense board in ``board_dir`` in words (:func:`budget_summary`):
    per env, the range of in-dist success over every policy at each K, then per env the
    policy with the highest in-dist success at the smallest K, with its success at each K
    in-dist and under the OOD box; ``""`` without budget sub-boards."""
    try:
        ind = budget_summary(board_dir, "test")
    except ValueError:
        return ""
    ood = {(e["env_id"], e["policy"], e["budget"]): e for e in budget_summary(board_dir,
                                                                               "test_ood")}
    labels = list(dict.fromkeys(e["budget"] for e in ind))
    labels.sort(key=lambda b: (b == "all", int(b[1:]) if b != "all" else 0))
    seeds = sorted({s for e in ind for s in e["seeds"]})
    envs = sorted({e["env_id"] for e in ind}, key=lambda e: ENV_NAMES.get(e, e))
    ks = [b[1:] for b in labels if b != "all"]

    def k_name(b: str) -> str:
        return "with all" if b == "all" else f"at K = {b[1:]}"

    def pct(e: dict[str, Any]) -> str:
        return _percent(record_values(e["success"])[0])

    text = (f"K = {', '.join(ks)} and all train episodes, seeds "
            f"{seeds[0]}–{seeds[-1]}. In-dist success over every policy: ")
    parts = []
    for env in envs:
        spans = [f"{_budget_range([e for e in ind if (e['env_id'], e['budget']) == (env, b)])} "
                 f"{k_name(b)}" for b in labels]
        parts.append(f"{ENV_NAMES.get(env, env)} {', '.join(spans)}")
    text += "; ".join(parts) + ". The most at the smallest K: "
    parts = []
    for env in envs:
        first = [e for e in ind if (e["env_id"], e["budget"]) == (env, labels[0])]
        top = max(first, key=lambda e: record_values(e["success"])[0] or 0.0)
        series = [pct(e) for b in labels for e in ind
                  if (e["env_id"], e["policy"], e["budget"]) == (env, top["policy"], b)]
        series_ood = [pct(ood[(env, top["policy"], b)]) for b in labels
                      if (env, top["policy"], b) in ood]
        parts.append(f"{_name(top['policy'])} on {ENV_NAMES.get(env, env)} "
                     f"({', '.join(series)} in-dist, {', '.join(series_ood)} under the OOD box)")
    return text + "; ".join(parts) + "."


def budget_paragraph(board_dir: str | os.PathLike[str]) -> str:
    """:func:`budget_words` as the docs' paragraph (wrapped, between their markers)."""
    return _wrap("In words (generated from the sub-boards): " + budget_words(board_dir)) + "\n"


# -- the box board's headline -----------------------------------------------------------------
def _family_rows(board: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """env id -> the board's rows with box families (in board order), envs in the words'
    order (:data:`ENV_NAMES`)."""
    by_env = {e: [r for r in rows if r.get("families")] for e, rows in _rows_by_env(board).items()}
    return {e: by_env[e] for e in sorted(by_env, key=lambda e: ENV_NAMES.get(e, e))
            if by_env[e]}


def _box_pairs(rows: list[dict[str, Any]]) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """``(blind row, its box-reading row)`` of one env, for every box-reading row whose blind
    network is on the board too (:func:`~kcpo_gym.policies.registry.blind_row`)."""
    from kcpo_gym.policies.registry import blind_row

    by_name = {r["policy"]: r for r in rows}
    return [(by_name[blind_row(r["policy"])], r) for r in rows
            if blind_row(r["policy"]) in by_name]


def _leader(rows: list[dict[str, Any]], metric: str) -> int | None:
    """The index of the row with the best value of ``metric`` (:func:`column_marks`' leader)."""
    ranked = _ranked(rows, metric)
    return ranked[0] if ranked else None


def _best_reading(rows: list[dict[str, Any]], tag: str) -> dict[str, Any] | None:
    """The box-reading row with the highest success under the family ``tag``."""
    reading = [p[1] for p in _box_pairs(rows)]
    i = _leader(reading, f"success_{tag}")
    return None if i is None else reading[i]


def box_headline_table(board: dict[str, Any], subject: str) -> str:
    """The headline table (markdown) of a board with box families: per env and family, the
    data's MPC's success, the leading row's success (bold or ≈ by :func:`column_marks` over
    every row of the env, as in :func:`families_table`), ``subject``'s success and its
    generalization gap (success on ``train`` minus success on the family), the gap of the
    box-reading row with the highest success under the family, and each blind row's gap
    beside its box-reading row's (``blind → reading``). ``""`` for a board without
    families."""
    from kcpo_gym.leaderboard.tracks import family_tag

    by_env = _family_rows(board)
    if not by_env:
        return ""
    pairs = list(dict.fromkeys(blind["policy"] for rows in by_env.values()
                               for blind, _ in _box_pairs(rows)))
    head = ["env", "family", "MPC", "leader: success", f"{subject}: success",
            f"{subject}: gap", "best box-reading row: gap",
            *(f"{p} gap: blind → {p}+box" for p in pairs)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for env_id, rows in by_env.items():
        subj = next((i for i, r in enumerate(rows) if r["policy"] == subject), None)
        for meta in rows[0]["families"]:
            tag = family_tag(meta["family"])
            ok, gap = f"success_{tag}", f"gap_{tag}"
            marks = column_marks(rows, ok)

            def cell(i: int | None, metric: str, mark: str | None = None,
                     rows: list[dict[str, Any]] = rows) -> str:
                if i is None or metric not in rows[i]["metrics"]:
                    return "–"
                return _marked(cell_text(rows[i]["metrics"][metric], rows[i]["n_seeds"]), mark)

            lead = _leader(rows, ok)
            mpc = _percent(meta["expert_success"]) + (" (fails)" if meta["expert_fails"] else "")
            best = _best_reading(rows, tag)
            cells = [ENV_NAMES.get(env_id, env_id), meta["family"], mpc,
                     "–" if lead is None else f"{rows[lead]['policy']} "
                                              f"{cell(lead, ok, marks[lead])}",
                     cell(subj, ok, None if subj is None else marks[subj]), cell(subj, gap),
                     "–" if best is None or gap not in best["metrics"] else
                     f"{best['policy']} {cell(rows.index(best), gap)}"]
            twins = {b["policy"]: (rows.index(b), rows.index(r)) for b, r in _box_pairs(rows)}
            for p in pairs:
                if p not in twins or gap not in rows[twins[p][0]]["metrics"]:
                    cells.append("–")
                else:
                    cells.append(f"{cell(twins[p][0], gap)} → {cell(twins[p][1], gap)}")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def box_board_words(board_dir: str | os.PathLike[str], subject: str) -> str:
    """The README's plain words on a board with box families (a markdown list; ``""`` without
    families), every number generated from its ``leaderboard.json``: outside the training
    range (the families :func:`~kcpo_gym.envs.box_families.outside_training`), per family and
    env, which row keeps its success (the leader, bold or the tie as in the table) and
    ``subject``'s success where it is not among them (and the data's MPC's where it fails
    there); how often ``subject`` leads; by how
    much reading the box changes each blind row's gap; and ``subject``'s gap against the
    best box-reading row's, said whichever way they fall."""
    from kcpo_gym.envs.box_families import outside_training
    from kcpo_gym.leaderboard.schema import read_board
    from kcpo_gym.leaderboard.tracks import family_tag

    board = read_board(Path(board_dir))
    by_env = _family_rows(board)
    if not by_env:
        return ""
    seeds: dict[str, set[int]] = defaultdict(set)
    for rows in by_env.values():
        for r in rows:
            seeds["blind" if any(r is b for b, _ in _box_pairs(rows)) else "main"].add(
                r["n_seeds"])
    span = {k: "/".join(map(str, sorted(v))) for k, v in seeds.items()}
    partial = board["protocol"].get("partial")
    lines = [f"In plain words (generated from the board: {len(by_env)} envs, {span['main']} "
             f"seeds a main row" + (f", {span['blind']} a blind one" if "blind" in span else "")
             + (f"; partial: {partial}" if partial else "") + "; bold: the leader's interval "
             "is apart from every other row's; a tie: the leader and every row whose interval "
             "overlaps the leader's; gap: success on `train` minus success on the family):", ""]
    families = [m["family"] for m in next(iter(by_env.values()))[0]["families"]
                if outside_training(m["family"])]

    def pct(row: dict[str, Any], metric: str, interval: bool = True) -> str:
        return _words_value(row["metrics"].get(metric), "success_test", interval)

    def num(row: dict[str, Any], metric: str) -> str:
        return _words_value(row["metrics"].get(metric), metric)

    counts = {"best": [], "tie": [], "behind": []}
    for family in families:
        tag = family_tag(family)
        parts = []
        for env_id, rows in by_env.items():
            metric = f"success_{tag}"
            marks = column_marks(rows, metric)
            lead = _leader(rows, metric)
            if lead is None:
                continue
            where = f"{ENV_NAMES.get(env_id, env_id)} {family}"
            subj = next((r for r in rows if r["policy"] == subject), None)
            named = f"{rows[lead]['policy']} {pct(rows[lead], metric)}"
            if marks[lead] == "best":
                text = f"{named}, bold"
            elif marks[lead] == "tie":
                others = [r["policy"] for i, r in enumerate(rows)
                          if marks[i] == "tie" and i != lead]
                text = f"a tie led by {named} with {_join(others)}"
            else:
                text = f"{named} (the only row so far)"
            compared = sum(cell_interval(r["metrics"].get(metric)) is not None for r in rows)
            if subj is not None and metric in subj["metrics"] and compared > 1:
                mark = marks[rows.index(subj)]
                counts["best" if mark == "best" else "tie" if mark == "tie"
                       else "behind"].append(where)
                if mark is None:
                    text += f" ({subject} {pct(subj, metric)})"
            meta = next(m for m in rows[0]["families"] if m["family"] == family)
            if meta["expert_fails"]:
                text += f"; the MPC itself {_percent(meta['expert_success'])}, failing"
            parts.append(f"{ENV_NAMES.get(env_id, env_id)}: {text}")
        if parts:
            lines.append(f"- **Success under `{family}`**: " + "; ".join(parts) + ".")
    total = sum(len(v) for v in counts.values())
    if total:
        behind = f" (behind on {_join(counts['behind'])})" if counts["behind"] else ""
        lines.append(f"- **Does {subject} lead outside the training range?** Of its {total} "
                     f"(env, family) cells it is bold on {len(counts['best'])}, tied for the "
                     f"lead on {len(counts['tie'])} and behind the leader on "
                     f"{len(counts['behind'])}{behind}.")
    pairs = defaultdict(list)
    for rows in by_env.values():
        for blind, reading in _box_pairs(rows):
            for family in families:
                gap = f"gap_{family_tag(family)}"
                a, b = (cell_interval(r["metrics"].get(gap)) for r in (blind, reading))
                if a is not None and b is not None:
                    pairs[blind["policy"]].append((a, b))
    said = []
    for policy, cells in pairs.items():
        narrower = sum(b[0] < a[0] for a, b in cells)
        apart = sum(b[0] < a[0] and _disjoint(a, b) for a, b in cells)
        wider = sum(b[0] > a[0] and _disjoint(a, b) for a, b in cells)
        mean_a = sum(a[0] for a, _ in cells) / len(cells)
        mean_b = sum(b[0] for _, b in cells) / len(cells)
        said.append(f"{policy} on {narrower} of {len(cells)} (apart from the blind interval on "
                    f"{apart}; larger and apart on {wider}; the mean gap {mean_a:.2f} → "
                    f"{mean_b:.2f})")
    if said:
        lines.append("- **Reading the box** makes the gap outside the training range smaller, "
                     "(env, family) cell by cell, for " + "; ".join(said) + ".")
    versus = {"smaller": 0, "smaller, apart": 0, "larger": 0, "larger, apart": 0}
    n_versus = 0
    for rows in by_env.values():
        subj = next((r for r in rows if r["policy"] == subject), None)
        for family in families if subj is not None else []:
            tag = family_tag(family)
            best = _best_reading(rows, tag)
            a = cell_interval(subj["metrics"].get(f"gap_{tag}"))
            b = None if best is None else cell_interval(best["metrics"].get(f"gap_{tag}"))
            if a is None or b is None:
                continue
            n_versus += 1
            side = "smaller" if a[0] < b[0] else "larger"
            versus[side] += 1
            versus[f"{side}, apart"] += _disjoint(a, b)
    if n_versus:
        lines.append(f"- **{subject}'s gap against the best box-reading row's** (the one with "
                     f"the highest success under the family): smaller on {versus['smaller']} of "
                     f"{n_versus} cells outside the training range ({versus['smaller, apart']} "
                     f"with the intervals apart), larger on {versus['larger']} "
                     f"({versus['larger, apart']} apart).")
    compute = compute_words(board)
    if compute:
        lines.append(compute)
    return "\n".join(_wrap(line) for line in lines) + "\n"


#: The legend of :func:`box_board_section`'s table.
BOX_LEGEND = """\
Closed-loop success per env and box family (40 episodes a family from the test starts, the boxes
drawn from a seed and recorded): value [95% interval], a stratified bootstrap over seeds, then
episodes; bold: the leader, its interval apart from every other row's; ≈: tied with the leader.
Gap: success on `train` minus success on the family (lower: kept more). MPC: the data's MPC on
the same boxes.
"""
#: The marker lines around :func:`box_board_words` in :func:`box_board_section`.
BOX_WORDS_MARKERS = ("<!-- box-words: start -->", "<!-- box-words: end -->")


def box_board_section(board_dir: str | os.PathLike[str], subject: str) -> str:
    """The README's section on a board with box families (markdown): its heading, the legend
    (:data:`BOX_LEGEND`), :func:`box_headline_table` and :func:`box_board_words` between
    :data:`BOX_WORDS_MARKERS`; all of it generated from the board in ``board_dir``."""
    from kcpo_gym.leaderboard.schema import read_board

    path = Path(board_dir)
    board = read_board(path)
    start, end = BOX_WORDS_MARKERS
    return (f"## The box board (`leaderboards/{path.name}/`)\n\n{BOX_LEGEND}\n"
            f"{box_headline_table(board, subject)}\n{start}\n"
            f"{box_board_words(path, subject)}{end}\n")
