"""Aggregate run files into ``leaderboard.json``, ``leaderboard.csv`` and ``leaderboard.md``.

Per (env, policy, horizon) and metric, over seeds: ``mean``, ``std`` (sample standard deviation,
0 for one seed), ``median`` and ``ci95``, a percentile bootstrap over seeds (10 000 resamples,
generator seed 0, so the interval is reproducible; one seed gives ``[x, x]``), computed on the
``n`` seeds with a finite value; ``n_null`` counts the others (a null score, a failed run). A row
also counts its failed runs (``n_failed``). The markdown table shows mean ± std, with ``(n=k)``
wherever a metric has fewer values than the row has seeds, marks the best value of each column
per env in bold (lowest for costs, MSEs, violations and times, highest for scores and success;
the comparison is on the seeds each row has, and the ``(n=k)`` says so), and puts the paper's
published numbers beside ours. Where the board has a closed-loop track, ``experts`` lists per
env the expert its data came from (for ``mpc`` data, the H-step MPC) on the same scale: its
closed-loop score and success, in-dist and OOD, and its ms per control step (:func:`experts`),
and the markdown prints them under the table.
"""

from __future__ import annotations

import csv
import io
import math
from collections import defaultdict
from collections.abc import Iterable
from typing import Any

import numpy as np

from kcpo_gym.leaderboard.schema import BOARD_FORMAT, BOARD_VERSION, SCALAR_METRICS

__all__ = ["PAPER_REFERENCE", "aggregate", "bootstrap_ci95", "closed_loop_table",
           "comparison_table", "experts",
           "markdown_table", "to_csv", "summarise"]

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

#: Metrics where higher is better (the rest: lower is better).
HIGHER_IS_BETTER = ("closed_loop_score_test", "closed_loop_score_ood", "success_test",
                    "success_ood", "mismatch_closed_loop_score_test",
                    "mismatch_closed_loop_score_ood")
#: The columns of the markdown table.
TABLE_METRICS = ("mse_test", "mse_test_ood", "max_violation", "closed_loop_score_test",
                 "closed_loop_score_ood", "success_test", "success_ood", "inference_ms",
                 "step_ms", "train_s")


def bootstrap_ci95(values: Iterable[float], resamples: int = 10_000) -> list[float]:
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
        curves = [r["metrics"].get("ood_curve") for r in members]
        if curves and all(curves):
            row["ood_curve"] = [
                {"label": p["label"], "scale": p["scale"], "box": p["box"],
                 "mse": summarise(c[i]["mse"] for c in curves)}
                for i, p in enumerate(curves[0])]
        rows.append(row)
    runs = [r for g in groups.values() for r in g]
    board = {"format": BOARD_FORMAT, "format_version": BOARD_VERSION, "protocol": protocol,
             "rows": rows, "reference": PAPER_REFERENCE}
    if "closed_loop" in protocol.get("tracks", ()):
        board["experts"] = experts(runs)
    return board


def experts(runs: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (env, dataset) of the runs: the closed-loop numbers of the expert that made the data
    (:mod:`~kcpo_gym.leaderboard.references`' ``expert``), on the runs' scale: ``{"env_id",
    "dataset_id", "expert", "closed_loop_score_test", "closed_loop_score_ood", "success_test",
    "success_ood", "step_ms"}`` (``step_ms`` None where the references predate it)."""
    from kcpo_gym.leaderboard.references import closed_loop_score, references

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
        item["step_ms"] = refs["boxes"]["test"].get("expert_step_ms")
        out.append(item)
    return out


def _fmt(x: float | None) -> str:
    if x is None:
        return "–"
    if x == 0:
        return "0"
    if abs(x) >= 1e4 or abs(x) < 1e-3:
        return f"{x:.2e}"
    return f"{x:.4g}"


#: The columns of the data's expert (``board["experts"]``), in the tables' order.
EXPERT_METRICS = ("closed_loop_score_test", "closed_loop_score_ood", "success_test",
                  "success_ood", "step_ms")


def _rows_by_env(board: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """env id -> the board's rows of that env, in board order."""
    by_env: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in board["rows"]:
        by_env[row["env_id"]].append(row)
    return by_env


def _best(rows: list[dict[str, Any]], metric: str) -> float | None:
    vals = [r["metrics"][metric]["mean"] for r in rows
            if r["metrics"].get(metric, {}).get("mean") is not None]
    if not vals:
        return None
    return max(vals) if metric in HIGHER_IS_BETTER else min(vals)


def markdown_table(board: dict[str, Any]) -> str:
    """The leaderboard as a markdown table (mean ± std over seeds, best per env in bold, the
    paper's imitation MSEs beside ours)."""
    paper = {(r["env_id"], r["policy"]): r for r in board.get("reference", [])}
    cols = [m for m in TABLE_METRICS if any(m in r["metrics"] for r in board["rows"])]
    head = ["env", "policy", "seeds"] + cols + ["paper mse_test", "paper mse_test_ood"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    by_env = _rows_by_env(board)
    for env_id, rows in by_env.items():
        best = {m: _best(rows, m) for m in cols}
        for row in rows:
            seeds = str(row["n_seeds"])
            if row.get("n_failed"):
                seeds += f" ({row['n_failed']} failed)"
            cells = [env_id, f"{row['policy']} (T={row['horizon']})", seeds]
            for m in cols:
                s = row["metrics"].get(m)
                if s is None or s["mean"] is None:
                    cells.append("–" if s is None else "– (n=0)")
                    continue
                text = f"{_fmt(s['mean'])} ± {_fmt(s['std'])}"
                if best[m] is not None and s["mean"] == best[m]:
                    text = f"**{text}**"
                cells.append(text + _n_note(s, row))
            ref = paper.get((env_id, row["policy"]))
            cells += [_fmt(ref["mse_test"]), _fmt(ref["mse_test_ood"])] if ref else ["–", "–"]
            lines.append("| " + " | ".join(cells) + " |")
    if board.get("experts"):
        lines += ["", "The data's expert in the same closed loop (score 100 where it is the best "
                  "reference):", "",
                  "| env | expert | " + " | ".join(EXPERT_METRICS) + " |",
                  "|---|---|" + "---|" * len(EXPERT_METRICS)]
        for e in board["experts"]:
            lines.append("| " + " | ".join(
                [e["env_id"], f"{e['expert']} ({e['dataset_id']})"]
                + [_fmt(e.get(k)) for k in EXPERT_METRICS]) + " |")
    proto = board.get("protocol", {})
    lines += ["", f"Protocol: {proto.get('epochs')} epochs, horizon {proto.get('horizon')}, "
                  f"seeds {proto.get('seeds')}, tracks {', '.join(proto.get('tracks', []))}. "
                  "Mean ± std over seeds; (n=k): over the k seeds with a value (a null score or a "
                  "failed run is not one); bold: best per env and column, comparing each row on "
                  "the seeds it has. Closed-loop score: 0 = the better of random actions and the "
                  "zero action, 100 = the best reference controller. The paper's columns are its "
                  "published test MSEs (other data and dynamics: a reference, not a target).", ""]
    return "\n".join(lines)


def _n_note(summary: dict[str, Any], row: dict[str, Any]) -> str:
    """`` (n=k)`` when the metric has fewer values than the row has seeds."""
    n = summary.get("n", row["n_seeds"])
    return f" (n={n})" if n < row["n_seeds"] else ""


def comparison_table(board: dict[str, Any]) -> str:
    """The imitation MSEs beside the paper's, one line per env and policy, with the closed-loop
    score under the OOD box (the README shows this for the committed paper preset).

    Cells read ``mean ± std [paper]`` (3 and 2 significant digits); bold marks the lowest mean
    OOD MSE per env.
    """
    def pm(s: dict[str, Any], row: dict[str, Any]) -> str:
        if s["mean"] is None:
            return "– (n=0)"
        std = s["std"] if s["std"] > 1e-12 * abs(s["mean"]) else 0.0  # equal seeds: no round-off
        text = f"{s['mean']:.3g} ± {std:.0f}" if std >= 10 else f"{s['mean']:.3g} ± {std:.2g}"
        return text + _n_note(s, row)

    paper = {(r["env_id"], r["policy"]): r for r in board.get("reference", [])}
    head = ["env", "policy", "test MSE [paper]", "test_ood MSE [paper]",
            "OOD closed-loop score", "OOD success"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    by_env = _rows_by_env(board)
    for env_id, rows in by_env.items():
        best = _best(rows, "mse_test_ood")
        for row in rows:
            ref = paper.get((env_id, row["policy"]), {})
            cells = [env_id, row["policy"]]
            for m in ("mse_test", "mse_test_ood"):
                s = row["metrics"].get(m)
                text = "–" if s is None else pm(s, row)
                if s is not None and m == "mse_test_ood" and s["mean"] == best:
                    text = f"**{text}**"
                cells.append(f"{text} [{ref[m]:.3g}]" if m in ref else text)
            for m in ("closed_loop_score_ood", "success_ood"):
                s = row["metrics"].get(m)
                cells.append("–" if s is None else pm(s, row))
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def closed_loop_table(board: dict[str, Any]) -> str:
    """The closed-loop columns, one line per env and policy, then the data's expert (the
    README shows this for the committed mpc preset): score and success in-dist and OOD, mean ±
    std over seeds (``(n=k)`` where fewer), and ms per control step (batch 1, one thread).
    Bold marks the best learned policy per env and column."""
    metrics = EXPERT_METRICS  # the policies' columns are the expert's

    def pm(s: dict[str, Any] | None, row: dict[str, Any]) -> str:
        if s is None:
            return "–"
        if s["mean"] is None:
            return "– (n=0)"
        std = s["std"] if s["std"] > 1e-12 * abs(s["mean"]) else 0.0
        return f"{_fmt(s['mean'])} ± {_fmt(std)}" + _n_note(s, row)

    head = ["env", "policy", "score in-dist", "score OOD", "success in-dist", "success OOD",
            "ms per step"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    by_env = _rows_by_env(board)
    experts = {e["env_id"]: e for e in board.get("experts", [])}
    for env_id, rows in by_env.items():
        best = {m: _best(rows, m) for m in metrics}
        for row in rows:
            cells = [env_id, row["policy"]]
            for m in metrics:
                s = row["metrics"].get(m)
                text = pm(s, row)
                if s is not None and s["mean"] is not None and s["mean"] == best[m]:
                    text = f"**{text}**"
                cells.append(text)
            lines.append("| " + " | ".join(cells) + " |")
        e = experts.get(env_id)
        if e is not None:
            lines.append("| " + " | ".join([env_id, f"*the data's {e['expert']}*"]
                                           + [_fmt(e.get(m)) for m in metrics]) + " |")
    return "\n".join(lines) + "\n"


def to_csv(board: dict[str, Any]) -> str:
    """One line per (env, policy, horizon): mean, std, median, ci95 of every metric."""
    metrics = [m for m in SCALAR_METRICS if any(m in r["metrics"] for r in board["rows"])]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    header = ["env_id", "policy", "horizon", "n_seeds", "n_failed"]
    for m in metrics:
        header += [f"{m}_mean", f"{m}_std", f"{m}_median", f"{m}_ci95_lo", f"{m}_ci95_hi",
                   f"{m}_n", f"{m}_n_null"]
    writer.writerow(header)
    for row in board["rows"]:
        line = [row["env_id"], row["policy"], row["horizon"], row["n_seeds"],
                row.get("n_failed", 0)]
        for m in metrics:
            s = row["metrics"].get(m)
            line += ([("" if v is None else v) for v in (s["mean"], s["std"], s["median"],
                                                          *s["ci95"])]
                     + [s.get("n", ""), s.get("n_null", "")] if s else [""] * 7)
        writer.writerow(line)
    return buf.getvalue()
