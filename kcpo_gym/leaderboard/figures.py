"""The leaderboard's figures (PNG, matplotlib, written atomically under ``figures/``).

Per env (``<env-short>_*.png``): the test imitation MSE in-dist vs OOD per policy with error bars
over seeds (the paper's Figs. 2–5), the learning curves (val and val_ood MSE per epoch, mean and
one std band), and the OOD curve (MSE vs the box scale, one line per policy with its ci95 band,
plus the two asymmetric boxes as markers). Across envs: ``closed_loop_scores.png`` (the
closed-loop scores per policy, in-dist and OOD box, with error bars).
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
                  out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write every figure for ``board`` (leaderboard.json) and its ``runs``; returns the paths."""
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
        from kcpo_gym.leaderboard.references import closed_loop_score, references

        datasets = {r["env_id"]: r.get("dataset_id") for r in runs}
        fig, axes = plt.subplots(1, len(envs), figsize=(3.4 * len(envs), 3.4), squeeze=False)
        for ax, env_id in zip(axes[0], envs):
            for i, r in enumerate(by_env[env_id]):
                x, y = r["metrics"].get("step_ms", {}), r["metrics"].get("closed_loop_score_test",
                                                                            {})
                if x.get("mean") is None or y.get("mean") is None:
                    continue
                ax.errorbar([x["mean"]], [y["mean"]], yerr=[_nan(y.get("std"))], fmt="o",
                            color=f"C{i}", label=r["policy"], capsize=3)
            dataset_id = datasets.get(env_id)
            entry = references(dataset_id)["boxes"]["test"] if dataset_id else {}
            if "expert_step_ms" in entry:
                score, _ = closed_loop_score(entry["J_expert"], entry)
                ax.scatter([entry["expert_step_ms"]], [score], marker="*", s=120, color="k",
                           label="the data's expert")
            ax.set_xscale("log")
            ax.set_xlabel("ms per control step (batch 1, one thread)", fontsize=7)
            ax.set_ylabel("closed-loop score, in-dist box", fontsize=7)
            ax.set_title(system(env_id).short_name, fontsize=9)
            ax.legend(fontsize=6)
        written.append(_save(fig, fig_dir / "score_vs_step_ms.png"))
        plt.close(fig)
    return written
