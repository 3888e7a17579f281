"""The leaderboard's figures (PNG, matplotlib, written atomically under ``figures/``).

Per env (``<env-short>_*.png``): the test imitation MSE in-dist vs OOD per policy with error bars
over seeds (the paper's Figs. 2–5), the learning curves (val and val_ood MSE per epoch, mean and
one std band), and the OOD curve (MSE vs the box scale, one line per policy with its ci95 band,
plus the two asymmetric boxes as markers), and the closed-loop OOD curve
(``<env-short>_closed_loop_curve.png``: success and median relative cost against the box scale,
one line per policy with its stratified interval band, the data's MPC's success as a black
line, the scales where the MPC fails crossed out and left unscored). Across envs:
``closed_loop_scores.png`` (the closed-loop scores per policy, in-dist and OOD box, with error
bars), ``closed_loop_aggregate.png`` (per policy, the IQM over envs × seeds × episodes of the
per-episode normalized score with its interval, stratified by env; and the performance
profile, the fraction of episodes with relative cost ≤ τ against τ, pooled over envs and
seeds), and ``budget.png`` (with ``board_dir`` holding data-budget sub-boards: success and
median relative cost against the number of train episodes K, per env and policy). A board
with box families adds ``families.png`` (per env, success and median relative cost per family
and policy with their stratified intervals, the data's MPC's success as black marks, the
families where it fails hatched and their relative cost left out) and
``families_aggregate.png`` (per family, the IQM across envs of the relative cost per policy
with its interval, and per family the performance profile P(relative cost ≤ τ), pooled over
envs, seeds and episodes).
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from kcpo_gym.core.files import atomic_path
from kcpo_gym.envs import system

__all__ = ["write_figures"]


def _nan(value: float | None) -> float:
    """None (no finite value over the seeds) as NaN, which matplotlib leaves out."""
    return float("nan") if value is None else value


def _save(fig: Any, path: Path) -> Path:
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    return path


def write_figures(board: dict[str, Any], runs: list[dict[str, Any]],
                  out_dir: str | os.PathLike[str],
                  board_dir: str | os.PathLike[str] | None = None) -> list[Path]:
    """Write every figure for ``board`` (leaderboard.json) and its ``runs`` under
    ``out_dir/figures``; ``board_dir``, the board's own directory, is read for its data-budget
    sub-boards (``budget/K<k>/``, :func:`~.report.budget_summary`) when given. Returns the
    paths."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig_dir = Path(out_dir) / "figures"
    written: list[Path] = []
    by_env: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in board["rows"]:
        by_env[row["env_id"]].append(row)
    runs_by: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for run in runs:
        if run.get("status", "ok") == "ok":  # a failed run has no curves
            runs_by[(run["env_id"], run["policy"])].append(run)

    for env_id, rows in by_env.items():
        short = system(env_id).short_name
        names = [r["policy"] for r in rows]
        # 1. in-dist vs OOD imitation MSE (bars, error bars over seeds)
        if all("mse_test" in r["metrics"] for r in rows):
            fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
            for ax, metric, title in zip(axes, ("mse_test", "mse_test_ood"),
                                         ("in-distribution box", "OOD box")):
                mean = [_nan(r["metrics"][metric]["mean"]) for r in rows]
                std = [_nan(r["metrics"][metric]["std"]) for r in rows]
                ax.bar(names, mean, yerr=std, capsize=4, color="C0")
                ax.set_title(f"{env_id}: {title}", fontsize=9)
                ax.set_ylabel("test imitation MSE")
                ax.set_yscale("log")
            written.append(_save(fig, fig_dir / f"{short}_mse.png"))
            plt.close(fig)
        # 2. learning curves
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
        for i, policy in enumerate(names):
            members = runs_by[(env_id, policy)]
            if not members or not members[0]["curves"]["epoch"]:
                continue
            epochs = members[0]["curves"]["epoch"]
            for ax, key in zip(axes, ("val_mse", "val_ood_mse")):
                vals = np.array([m["curves"][key] for m in members])
                mean, std = vals.mean(axis=0), vals.std(axis=0)
                ax.plot(epochs, mean, color=f"C{i}", label=policy)
                ax.fill_between(epochs, np.maximum(mean - std, 1e-12), mean + std,
                                color=f"C{i}", alpha=0.2)
        for ax, key in zip(axes, ("val", "val_ood")):
            ax.set_title(f"{env_id}: {key} MSE", fontsize=9)
            ax.set_xlabel("epoch")
            ax.set_yscale("log")
            ax.legend(fontsize=7)
        written.append(_save(fig, fig_dir / f"{short}_learning.png"))
        plt.close(fig)
        # 3. the OOD curve
        if all("ood_curve" in r for r in rows):
            fig, ax = plt.subplots(figsize=(5.5, 3.6))
            for i, row in enumerate(rows):
                sym = [p for p in row["ood_curve"] if p["scale"] is not None]
                asym = [p for p in row["ood_curve"] if p["scale"] is None]
                s = [p["scale"] for p in sym]
                mean = [p["mse"]["mean"] for p in sym]
                lo = [p["mse"]["ci95"][0] for p in sym]
                hi = [p["mse"]["ci95"][1] for p in sym]
                ax.plot(s, mean, marker="o", color=f"C{i}", label=row["policy"])
                ax.fill_between(s, lo, hi, color=f"C{i}", alpha=0.2)
                for k, p in enumerate(asym):
                    ax.scatter([0.25], [p["mse"]["mean"]], marker="^v"[k % 2],
                               color=f"C{i}")
            ax.set_xlabel("box scale s (box = s × in-dist box; triangles: asymmetric 25%)")
            ax.set_ylabel("test imitation MSE")
            ax.set_yscale("log")
            ax.invert_xaxis()
            ax.set_title(f"{env_id}: OOD curve (ci95 bands)", fontsize=9)
            ax.legend(fontsize=7)
            written.append(_save(fig, fig_dir / f"{short}_ood_curve.png"))
            plt.close(fig)
        # 3b. the closed-loop OOD curve
        if all(r.get("closed_loop_curve") for r in rows):
            fig = _closed_loop_curve_figure(plt, env_id, rows)
            written.append(_save(fig, fig_dir / f"{short}_closed_loop_curve.png"))
            plt.close(fig)

    # 4. closed-loop scores across envs
    envs = list(by_env)
    if envs and any("closed_loop_score_test" in r["metrics"] for r in board["rows"]):
        fig, axes = plt.subplots(1, len(envs), figsize=(3.2 * len(envs), 3.4), squeeze=False)
        for ax, env_id in zip(axes[0], envs):
            rows = by_env[env_id]
            x = np.arange(len(rows))
            for k, (metric, label) in enumerate((("closed_loop_score_test", "in-dist"),
                                                 ("closed_loop_score_ood", "OOD"))):
                mean = [_nan(r["metrics"].get(metric, {}).get("mean")) for r in rows]
                std = [_nan(r["metrics"].get(metric, {}).get("std")) for r in rows]
                ax.bar(x + 0.4 * k - 0.2, mean, width=0.4, yerr=std, capsize=3,
                       color=f"C{k}", label=label)
            ax.axhline(100, color="k", lw=0.8, ls="--")
            ax.set_xticks(x, [r["policy"] for r in rows], fontsize=7)
            ax.set_title(system(env_id).short_name, fontsize=9)
            ax.set_ylabel("closed-loop score (0 random/zero, 100 best ref.)", fontsize=7)
            ax.legend(fontsize=7)
        written.append(_save(fig, fig_dir / "closed_loop_scores.png"))
        plt.close(fig)

    # 5. the closed-loop score against the per-step compute, the data's expert on the same axes
    if envs and any("step_ms" in r["metrics"] for r in board["rows"]):
        expert_of = {e["env_id"]: e for e in board.get("experts", [])}
        fig, axes = plt.subplots(1, len(envs), figsize=(3.4 * len(envs), 3.4), squeeze=False)
        for ax, env_id in zip(axes[0], envs):
            for i, r in enumerate(by_env[env_id]):
                x, y = r["metrics"].get("step_ms", {}), r["metrics"].get("closed_loop_score_test",
                                                                            {})
                if x.get("mean") is None or y.get("mean") is None:
                    continue
                ax.errorbar([x["mean"]], [y["mean"]], yerr=[_nan(y.get("std"))], fmt="o",
                            color=f"C{i}", label=r["policy"], capsize=3)
            expert = expert_of.get(env_id, {})
            if expert.get("step_ms") is not None and \
                    expert.get("closed_loop_score_test") is not None:
                ax.scatter([expert["step_ms"]], [expert["closed_loop_score_test"]], marker="*",
                           s=120, color="k", label=f"the data's expert ({expert['expert']})")
                if expert.get("step_ms_compiled") is not None:
                    ax.scatter([expert["step_ms_compiled"]], [expert["closed_loop_score_test"]],
                               marker="*", s=120, facecolors="none", edgecolors="k",
                               label=f"the data's expert, compiled ({expert['expert']})")
            ax.set_xscale("log")
            ax.set_xlabel("ms per control step (batch 1, one thread)", fontsize=7)
            ax.set_ylabel("closed-loop score, in-dist box", fontsize=7)
            ax.set_title(system(env_id).short_name, fontsize=9)
            ax.legend(fontsize=6)
        written.append(_save(fig, fig_dir / "score_vs_step_ms.png"))
        plt.close(fig)

    # 6. across envs: the IQM of the normalized score and the performance profile
    if any("closed_loop_episodes_test" in r.get("metrics", {}) for r in runs):
        fig = _aggregate_figure(plt, board, runs)
        if fig is not None:
            written.append(_save(fig, fig_dir / "closed_loop_aggregate.png"))
            plt.close(fig)

    # 6b. the box families, per env and across envs
    if any("families" in r for r in board["rows"]):
        for name, fig in (("families.png", _families_figure(plt, board)),
                          ("families_aggregate.png", _families_aggregate_figure(plt, board,
                                                                                runs))):
            written.append(_save(fig, fig_dir / name))
            plt.close(fig)

    # 7. the data budget
    if board_dir is not None and any(Path(board_dir).glob("budget/K*/leaderboard.json")):
        from kcpo_gym.leaderboard.report import budget_summary

        fig = _budget_figure(plt, budget_summary(board_dir))
        written.append(_save(fig, fig_dir / "budget.png"))
        plt.close(fig)
    return written


def _shown(record: dict[str, Any]) -> tuple[float, float, float]:
    """An interval record as plottable ``(estimate, lo, hi)``: NaN where null or unbounded
    (matplotlib leaves it out)."""
    from kcpo_gym.leaderboard.statistics import record_values

    return tuple(float("nan") if v is None or not np.isfinite(v) else float(v)
                 for v in record_values(record))  # type: ignore[return-value]


def _closed_loop_curve_figure(plt: Any, env_id: str, rows: list[dict[str, Any]]) -> Any:
    """Success and median relative cost against the box scale, one line per policy with its
    interval band; the data's MPC's success in black; where it fails, an x and no score."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for i, row in enumerate(rows):
        points = row["closed_loop_curve"]
        scales = [p["scale"] for p in points]
        for ax, key in zip(axes, ("success", "rel_cost_median")):
            est, lo, hi = zip(*(_shown(p[key]) for p in points))
            ax.plot(scales, est, marker="o", color=f"C{i}", label=row["policy"])
            ax.fill_between(scales, lo, hi, color=f"C{i}", alpha=0.18)
    points = rows[0]["closed_loop_curve"]
    expert = [(p["scale"], p["expert_success"]) for p in points
              if p.get("expert_success") is not None]
    if expert:
        axes[0].plot(*zip(*expert), color="k", ls="--", marker="s", label="the data's MPC")
    failed = [p["scale"] for p in points if p.get("expert_fails")]
    for ax in axes:
        for s in failed:
            ax.axvspan(s - 0.025, s + 0.025, color="0.85", zorder=0)
    if failed:
        axes[0].scatter(failed, [p["expert_success"] for p in points if p.get("expert_fails")],
                        marker="x", s=90, color="r", zorder=5,
                        label="MPC fails (< 50%): relative cost not scored")
    axes[0].set_ylabel("closed-loop success")
    axes[0].set_ylim(-0.03, 1.03)
    axes[1].set_ylabel("median relative cost J/J_MPC − 1")
    axes[1].axhline(0.0, color="k", lw=0.6, ls=":")  # as costly as the MPC
    for ax, title in zip(axes, ("success", "median relative cost")):
        ax.set_xlabel("box scale s (box = s × in-dist box)")
        ax.invert_xaxis()
        ax.set_title(f"{system(env_id).short_name}: closed-loop {title}\n(95% stratified "
                     "intervals)", fontsize=8)
        ax.legend(fontsize=6)
    return fig


def _aggregate_figure(plt: Any, board: dict[str, Any], runs: list[dict[str, Any]]) -> Any:
    """Per policy the IQM of the per-episode normalized score over envs × seeds × episodes
    (its interval stratified by env), in-dist and OOD; and the performance profile
    P(relative cost ≤ τ), pooled over envs, seeds and episodes. None when no run has it."""
    from kcpo_gym.leaderboard.report import _reference_lookup, episode_values
    from kcpo_gym.leaderboard.statistics import stratified_bootstraps_across

    lookup = _reference_lookup()
    policies = list(dict.fromkeys(r["policy"] for r in board["rows"]))
    values: dict[tuple[str, str], dict[str, list[Any]]] = defaultdict(lambda: defaultdict(list))
    for run in runs:
        for box in ("test", "test_ood"):
            v = episode_values(run, "", box, lookup)
            if v is not None:
                values[(run["policy"], box)][run["env_id"]].append(v)
    if not values:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2 + 0.25 * len(policies)))
    tau = np.concatenate([np.linspace(-0.5, 0.0, 11)[:-1], np.logspace(-3, 1, 81)])
    for i, policy in enumerate(policies):
        for k, (box, label) in enumerate((("test", "in-dist"), ("test_ood", "OOD"))):
            by_env = values.get((policy, box), {})
            scores = [[v["score"][0] for v in seeds] for seeds in by_env.values()
                      if all(v["score"][0] is not None for v in seeds)]
            y = i + 0.18 * (1 - 2 * k)
            if scores:
                iv = stratified_bootstraps_across(scores, ["iqm"])["iqm"]
                lo, hi = (iv.lo if np.isfinite(iv.lo) else -100.0), iv.hi
                axes[0].errorbar([iv.estimate], [y], xerr=[[iv.estimate - lo],
                                                           [hi - iv.estimate]],
                                 fmt="os"[k], color=f"C{i}", capsize=3,
                                 label=label if i == 0 else None)
            rel = [v["rel_cost"][0] for seeds in by_env.values() for v in seeds
                   if v["rel_cost"][0] is not None]
            if rel:
                pooled = np.concatenate(rel)
                axes[1].plot(tau, [(pooled <= t).mean() for t in tau], color=f"C{i}",
                             ls=("-", "--")[k], drawstyle="steps-post",
                             label=f"{policy} ({label})")
    axes[0].set_yticks(range(len(policies)), policies)
    axes[0].axvline(100, color="k", lw=0.8, ls="--")
    axes[0].set_xlabel("IQM of the per-episode normalized score (0 random/zero, 100 best "
                       "ref.), 95% interval", fontsize=7)
    axes[0].set_title("across envs × seeds × episodes (circles in-dist, squares OOD)",
                      fontsize=8)
    axes[0].legend(fontsize=6)
    axes[1].set_xscale("symlog", linthresh=1e-2)
    axes[1].set_xlabel("τ (relative cost J/J_MPC − 1)", fontsize=7)
    axes[1].set_ylabel("fraction of episodes with relative cost ≤ τ", fontsize=7)
    axes[1].set_ylim(-0.02, 1.02)
    axes[1].set_title("performance profile, pooled over envs and seeds", fontsize=8)
    axes[1].legend(fontsize=6)
    return fig


def _families_figure(plt: Any, board: dict[str, Any]) -> Any:
    """Per env (rows): success and median relative cost per family (groups) and policy (bars)
    with their stratified intervals; the data's MPC's success as a black mark; a family
    where the MPC fails is hatched, its relative cost not scored."""
    from kcpo_gym.leaderboard.tracks import family_tag

    by_env: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in board["rows"]:
        if "families" in row:
            by_env[row["env_id"]].append(row)
    fig, axes = plt.subplots(len(by_env), 2, figsize=(11, 2.9 * len(by_env)), squeeze=False)
    for (env_id, rows), (ax_s, ax_r) in zip(by_env.items(), axes):
        meta = rows[0]["families"]
        x = np.arange(len(meta))
        width = 0.8 / len(rows)
        for i, row in enumerate(rows):
            for ax, base in ((ax_s, "success"), (ax_r, "rel_cost_median")):
                est, lo, hi = (np.array(v) for v in zip(*(
                    _shown(row["metrics"].get(f"{base}_{family_tag(m['family'])}", {})
                           .get("interval") or {}) for m in meta)))
                err = np.vstack([np.clip(est - lo, 0, None), np.clip(hi - est, 0, None)])
                ax.bar(x + (i - (len(rows) - 1) / 2) * width, est, width, yerr=err,
                       capsize=2, color=f"C{i}", label=row["policy"])
        ax_s.scatter(x, [m["expert_success"] for m in meta], marker="_", s=400, color="k",
                     zorder=5, label="the data's MPC")
        for j, m in enumerate(meta):
            if m["expert_fails"]:
                for ax in (ax_s, ax_r):
                    ax.axvspan(j - 0.45, j + 0.45, color="0.85", hatch="//", zorder=0)
        labels = [m["family"] + (" (MPC fails)" if m["expert_fails"] else "") for m in meta]
        for ax, title in ((ax_s, "success"), (ax_r, "median relative cost J/J_MPC − 1")):
            ax.set_xticks(x, labels, fontsize=7)
            ax.set_title(f"{system(env_id).short_name}: {title} per box family (95% "
                         "stratified intervals)", fontsize=8)
        ax_s.set_ylim(-0.03, 1.03)
        ax_r.axhline(0.0, color="k", lw=0.6, ls=":")
        ax_s.legend(fontsize=6)
    return fig


def _families_aggregate_figure(plt: Any, board: dict[str, Any], runs: list[dict[str, Any]]
                               ) -> Any:
    """Top: per family, the IQM across envs × seeds × episodes of the relative cost per
    policy (``board["families_aggregate"]``, stratified by env). Bottom: per family, the
    performance profile P(relative cost ≤ τ) per policy, pooled over envs, seeds and
    episodes (envs where the MPC fails under the family left out)."""
    from kcpo_gym.leaderboard.report import _box_lookup, _family_values, _with_families

    agg = board.get("families_aggregate") or []
    families = list(dict.fromkeys(e["family"] for e in agg))
    policies = list(dict.fromkeys(r["policy"] for r in board["rows"] if "families" in r))
    fig = plt.figure(figsize=(max(10, 2.6 * len(families)), 7))
    top = fig.add_subplot(2, 1, 1)
    width = 0.8 / max(len(policies), 1)
    for i, policy in enumerate(policies):
        at = {e["family"]: e for e in agg if e["policy"] == policy}
        est, lo, hi = (np.array(v) for v in zip(*(
            _shown(at[f]["rel_cost_iqm"]) if f in at else (np.nan,) * 3 for f in families)))
        err = np.vstack([np.clip(est - lo, 0, None), np.clip(hi - est, 0, None)])
        top.bar(np.arange(len(families)) + (i - (len(policies) - 1) / 2) * width, est, width,
                yerr=err, capsize=2, color=f"C{i}", label=policy)
    top.set_xticks(range(len(families)), families)
    top.axhline(0.0, color="k", lw=0.6, ls=":")
    top.set_ylabel("IQM of relative cost", fontsize=7)
    top.set_title("per box family across envs × seeds × episodes (95% intervals stratified by "
                  "env)", fontsize=8)
    top.legend(fontsize=6)
    lookup = _box_lookup()
    pooled: dict[tuple[str, str], list[np.ndarray]] = defaultdict(list)
    scored = {(e["policy"], e["family"]): set(e["rel_cost_envs"]) for e in agg}
    for run in _with_families(runs):
        for family, v in _family_values(run, lookup).items():
            if run["env_id"] in scored.get((run["policy"], family), ()):
                pooled[(run["policy"], family)].append(v["rel_cost"][0])
    tau = np.concatenate([np.linspace(-0.5, 0.0, 11)[:-1], np.logspace(-3, 1, 81)])
    for k, family in enumerate(families):
        ax = fig.add_subplot(2, len(families), len(families) + k + 1)
        for i, policy in enumerate(policies):
            values = pooled.get((policy, family))
            if values:
                x = np.concatenate(values)
                ax.plot(tau, [(x <= t).mean() for t in tau], color=f"C{i}",
                        drawstyle="steps-post", label=policy)
        ax.set_xscale("symlog", linthresh=1e-2)
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"{family}: P(rel. cost ≤ τ)", fontsize=8)
        ax.set_xlabel("τ", fontsize=7)
    fig.tight_layout()
    return fig


def _budget_figure(plt: Any, entries: list[dict[str, Any]]) -> Any:
    """Success and median relative cost against the data budget K, per env (rows) and policy
    (lines with interval bars)."""
    envs = list(dict.fromkeys(e["env_id"] for e in entries))
    labels = sorted(dict.fromkeys(e["budget"] for e in entries),
                    key=lambda b: (b == "all", int(b[1:]) if b != "all" else 0))
    fig, axes = plt.subplots(len(envs), 2, figsize=(9, 3.0 * len(envs)), squeeze=False)
    for row, env_id in zip(axes, envs):
        mine = [e for e in entries if e["env_id"] == env_id]
        for i, policy in enumerate(dict.fromkeys(e["policy"] for e in mine)):
            at = {e["budget"]: e for e in mine if e["policy"] == policy}
            xs = [j for j, b in enumerate(labels) if b in at]
            for ax, key in zip(row, ("success", "rel_cost_median")):
                est, lo, hi = (np.array(v) for v in zip(*(_shown(at[labels[j]][key])
                                                          for j in xs)))
                ax.errorbar(np.array(xs) + 0.06 * i, est, yerr=[est - lo, hi - est],
                            marker="o", color=f"C{i}", capsize=3, label=policy)
        for ax, key in zip(row, ("closed-loop success", "median relative cost")):
            ax.set_xticks(range(len(labels)), [b if b == "all" else b[1:] for b in labels])
            ax.set_xlabel("train episodes K")
            ax.set_ylabel(key, fontsize=8)
            ax.set_title(f"{env_id}: {key} (in-dist box)", fontsize=8)
            ax.legend(fontsize=6)
        row[1].set_yscale("symlog", linthresh=0.1)
    return fig
