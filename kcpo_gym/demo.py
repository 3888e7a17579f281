"""The main job on embedded defaults (``kcpo-gym demo``, ``make demo``), with no training.

1. The env tour: every env under its feedback controller and random actions inside the box,
   with the in-dist and the OOD box; a per-env table (mean return, violating steps, wall time)
   and one GIF of the controller per env.
2. The shipped zoo scored on every track of the leaderboard (imitation, OOD curve, closed loop,
   timing, mismatch) on the four analytic envs: a board under ``--out`` (leaderboard.json/.csv/
   .md, runs/, figures/, leaderboard.html), :func:`zoo_board`.
3. That board beside the published paper board (``leaderboards/paper-T10``, shipped with the
   references): the zoo's seed-0 numbers against the board's mean and ci95, in a table that
   fits 120 columns (:func:`format_comparison`).

Training is ``kcpo-gym leaderboard run --preset quick`` (or ``demo --leaderboard quick``).
"""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Any

import gymnasium as gym
from tqdm import tqdm

from kcpo_gym.envs import env_ids, system
from kcpo_gym.envs.recording import run_episode, save_frames
from kcpo_gym.policies import ExpertPolicy, FeedbackController, RandomPolicy

POLICIES = ("controller", "random")
#: The columns of the comparison with the published board: (metric, header, format).
COMPARISON = (("mse_test_ood", "OOD MSE", "{:.3g}"),
              ("closed_loop_score_test", "score in-dist", "{:.1f}"),
              ("closed_loop_score_ood", "score OOD", "{:.1f}"),
              ("success_ood", "success OOD", "{:.2f}"),
              ("inference_ms", "ms/plan", "{:.2f}"),
              ("step_ms", "ms/step", "{:.2f}"))


def _policy(name: str, env_id: str, seed: int):
    if name == "controller":
        return FeedbackController(env_id)
    if name == "random":
        return RandomPolicy(env_id, seed)
    return ExpertPolicy(env_id)


def run_demo(out_dir: str | Path = "results/demo", episodes: int = 2, seed: int = 0,
             record: bool = True, policies: tuple[str, ...] = POLICIES,
             expert_episodes: int = 1) -> list[dict]:
    """The env tour. Returns one row per (env, policy, bounds): mean return, violating steps,
    wall time. The expert runs on the analytic envs only (on a physics engine one closed-loop
    expert episode takes tens of seconds)."""
    out_dir = Path(out_dir)
    rows = []

    def tour(env_id: str) -> tuple[str, ...]:
        return tuple(p for p in policies if p != "expert" or system(env_id).differentiable)

    total = sum(2 * sum(expert_episodes if p == "expert" else episodes for p in tour(e))
                for e in env_ids())
    with tqdm(total=total, desc="env tour", unit="ep", leave=False) as bar:
        for env_id in env_ids():
            env_system = system(env_id)
            for bounds_name, box in (("in-dist", env_system.bounds_in_dist),
                                     ("ood", env_system.bounds_ood)):
                options = {"u_bounds": box}
                for policy_name in tour(env_id):
                    env = gym.make(env_id, render_mode="rgb_array")
                    policy = _policy(policy_name, env_id, seed)
                    eps = []
                    n_eps = expert_episodes if policy_name == "expert" else episodes
                    for k in range(n_eps):
                        want_gif = record and k == 0 and bounds_name == "in-dist" \
                            and policy_name == "controller"
                        ep = run_episode(env, policy, seed + k, options, want_gif)
                        if want_gif:
                            save_frames(ep.frames,
                                        out_dir / f"{env_system.short_name}-{policy_name}.gif",
                                        fps=env.metadata["render_fps"])
                        eps.append(ep)
                        bar.update()
                    env.close()
                    rows.append({
                        "env": env_id, "policy": policy_name, "bounds": bounds_name,
                        "return": statistics.fmean(e.episode_return for e in eps),
                        "violating_steps": sum(e.violating_steps for e in eps),
                        "diverged": sum(e.diverged for e in eps),
                        "wall_s": sum(e.wall_time_s for e in eps),
                    })
    return rows


def dataset_rows(horizon: int = 10) -> list[dict]:
    """Per env with a published default dataset: converged fraction, mean expert plan cost and
    the share of controls at a bound, in-dist (test) vs OOD (test_ood)."""
    from kcpo_gym.data import list_datasets, load
    from kcpo_gym.data.schema import format_dataset_id

    rows = []
    published = set(list_datasets())
    for env_id in env_ids():
        dataset_id = format_dataset_id(system(env_id).short_name, horizon)
        if dataset_id not in published:
            continue
        with load(dataset_id) as ds:
            s = ds.summary()
            rows.append({
                "dataset": ds.dataset_id, "source": ds.source,
                "converged": min(v["converged_fraction"] for v in s.values()),
                "cost_in": s["test"]["mean_cost"], "cost_ood": s["test_ood"]["mean_cost"],
                "at_bound_in": s["test"]["at_bound_fraction"],
                "at_bound_ood": s["test_ood"]["at_bound_fraction"],
            })
    return rows


def format_dataset_table(rows: list[dict]) -> str:
    head = f"{'dataset':40s} {'converged':>9s} {'cost in-dist':>12s} {'cost OOD':>9s} " \
           f"{'at bound in':>11s} {'at bound OOD':>12s}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['dataset']:40s} {r['converged']:9.3f} {r['cost_in']:12.3f} "
                     f"{r['cost_ood']:9.3f} {r['at_bound_in']:11.1%} {r['at_bound_ood']:12.1%}")
    return "\n".join(lines)


def format_table(rows: list[dict]) -> str:
    head = f"{'env':30s} {'policy':11s} {'bounds':8s} {'mean return':>12s} " \
           f"{'viol. steps':>11s} {'wall s':>7s}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['env']:30s} {r['policy']:11s} {r['bounds']:8s} {r['return']:12.2f} "
                     f"{r['violating_steps']:11d} {r['wall_s']:7.2f}")
    return "\n".join(lines)


def zoo_board(out_dir: str | Path = "results/demo", workers: int | None = None,
              progress: bool = True) -> Any:
    """The shipped zoo (every built-in policy on the four analytic envs, seed 0) scored on
    every track, no training: a :class:`~kcpo_gym.leaderboard.Leaderboard` in ``out_dir``."""
    from kcpo_gym import leaderboard
    from kcpo_gym.policies.zoo import read_manifest

    shipped = read_manifest().values()
    envs = list(dict.fromkeys(e["env_id"] for e in shipped))
    analytic = [e for e in leaderboard.default_envs() if e in envs]
    names = list(dict.fromkeys(e["policy"] for e in shipped))
    return leaderboard.run(envs=analytic, policies=names, pretrained=True, out_dir=out_dir,
                           executor="process", workers=workers, progress=progress)


def _cell(summary: dict | None, fmt: str, part: str = "mean") -> str:
    """One number of a summary: its ``mean`` in ``fmt``, or its ``ci95`` as ``[lo, hi]``."""
    if summary is None or summary.get("mean") is None:
        return "–"
    if part == "mean":
        return fmt.format(summary["mean"])
    if summary["ci95"][0] is None or summary.get("n", 1) < 2:
        return ""
    lo, hi = (f"{v:.0f}" if abs(v) >= 10 else f"{v:.2g}" for v in summary["ci95"])
    return f"[{lo},{hi}]"


def format_comparison(board: dict, published: dict, width: int = 120) -> str:
    """Per env, three lines per policy: the zoo's seed-0 value of each :data:`COMPARISON`
    metric, the published board's mean over its seeds, and its ci95; at most ``width``
    columns (``ValueError`` otherwise)."""
    pub = {(r["env_id"], r["policy"]): r for r in published["rows"]}
    head = ["policy", ""] + [h for _, h, _ in COMPARISON]
    groups: dict[str, list[list[str]]] = {}
    for row in board["rows"]:
        other = pub.get((row["env_id"], row["policy"]))
        lines = groups.setdefault(row["env_id"], [])
        lines.append([row["policy"], "zoo seed 0"]
                     + [_cell(row["metrics"].get(m), f) for m, _, f in COMPARISON])
        if other is not None:
            lines.append(["", "board mean"]
                         + [_cell(other["metrics"].get(m), f) for m, _, f in COMPARISON])
            lines.append(["", "board ci95"]
                         + [_cell(other["metrics"].get(m), f, "ci95") for m, _, f in COMPARISON])
    cells = [head, *(x for g in groups.values() for x in g)]
    widths = [max(len(x[i]) for x in cells) for i in range(len(head))]
    fmt_line = "  " + "  ".join(f"{{:{'<' if i < 2 else '>'}{w}}}" for i, w in enumerate(widths))
    out = [fmt_line.format(*head)]
    for env_id, lines in groups.items():
        out.append(env_id)
        out += [fmt_line.format(*x).rstrip() for x in lines]
    seeds = len(published["protocol"].get("seeds", []))
    out.append(f"  zoo: the shipped checkpoint (seed 0); board: the published board's mean and "
               f"bootstrap ci95 over {seeds} seeds.")
    out.append("  Closed-loop scores: 0 = the better of random and zero actions, 100 = the best "
               "reference controller.")
    too_wide = [ln for ln in out if len(ln) > width]
    if too_wide:
        raise ValueError(f"comparison table is {max(map(len, too_wide))} columns wide (> {width})")
    return "\n".join(out)


def published_board(folder: str | Path | None = None) -> tuple[dict, Path] | None:
    """The published paper board: ``folder``, else the shipped ``paper-T10`` (package data, in a
    wheel too; None when missing)."""
    from kcpo_gym.leaderboard.published import board_dir
    from kcpo_gym.leaderboard.schema import read_board

    path = Path(folder) if folder is not None else board_dir("paper-T10")
    if folder is None and not (path / "leaderboard.json").is_file():
        return None
    return read_board(path), path
