"""The main job on embedded defaults (``kcpo-gym demo``, ``make demo``).

1. The env tour: every env under its feedback controller and random actions inside the box (and,
   for the analytic envs, the Box-DDP expert in closed loop), with the in-dist and the OOD box; a
   per-env table (mean return, violating steps, wall time) and one GIF per env and policy.
2. The shipped expert datasets: converged fraction, mean expert cost and the share of controls at
   a bound, in-dist (test) vs OOD (test_ood).
3. The ``quick`` leaderboard (every registered policy on the four analytic envs, 3 seeds, 30
   epochs) on the shipped datasets: its table is printed, its files and figures written.

Output, under ``--out`` (default ``results/demo``): ``<env>-controller.gif``,
``<env>-expert.gif`` and ``leaderboard/`` (leaderboard.json/.csv/.md, runs/, checkpoints/,
figures/*.png).
"""

from __future__ import annotations

import statistics
from pathlib import Path

import gymnasium as gym
from tqdm import tqdm

from kcpo_gym.envs import env_ids, system
from kcpo_gym.envs.recording import run_episode, save_frames
from kcpo_gym.policies import ExpertPolicy, FeedbackController, RandomPolicy

POLICIES = ("controller", "random", "expert")


def _policy(name: str, env_id: str, seed: int):
    if name == "controller":
        return FeedbackController(env_id)
    if name == "random":
        return RandomPolicy(env_id, seed)
    return ExpertPolicy(env_id)


def run_demo(out_dir: str | Path = "results/demo", episodes: int = 5, seed: int = 0,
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
    with tqdm(total=total, desc="demo episodes", unit="ep", leave=False) as bar:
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
                            and policy_name in ("controller", "expert")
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
