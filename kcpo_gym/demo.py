"""The main job on embedded defaults (``kcpo-gym demo``, ``make demo``).

Runs every env under its feedback controller, under random actions inside the bounds and under the
Box-DDP expert (closed loop, receding horizon), with the in-dist and the OOD box; prints a per-env
table (return, violating steps, wall time), writes one GIF per env under ``results/demo/``, and
summarises each shipped expert dataset (converged fraction, mean expert cost, share of controls
at a bound in-dist vs OOD).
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
    """Returns one row per (env, policy, bounds): mean return, violating steps, wall time."""
    out_dir = Path(out_dir)
    rows = []
    per_env = sum(expert_episodes if p == "expert" else episodes for p in policies)
    with tqdm(total=len(env_ids()) * 2 * per_env, desc="demo episodes", unit="ep",
              leave=False) as bar:
        for env_id in env_ids():
            env_system = system(env_id)
            for bounds_name, box in (("in-dist", env_system.bounds_in_dist),
                                     ("ood", env_system.bounds_ood)):
                options = {"u_bounds": box}
                for policy_name in policies:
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
    """Per env, from the shipped (or cached) default dataset: converged fraction, mean expert
    plan cost and the share of controls at a bound, in-dist (test) vs OOD (test_ood)."""
    from kcpo_gym.data import load
    from kcpo_gym.experts import dataset_id_for

    rows = []
    for env_id in env_ids():
        with load(dataset_id_for(env_id, horizon)) as ds:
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
    head = f"{'dataset':34s} {'converged':>9s} {'cost in-dist':>12s} {'cost OOD':>9s} " \
           f"{'at bound in':>11s} {'at bound OOD':>12s}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['dataset']:34s} {r['converged']:9.3f} {r['cost_in']:12.3f} "
                     f"{r['cost_ood']:9.3f} {r['at_bound_in']:11.1%} {r['at_bound_ood']:12.1%}")
    return "\n".join(lines)


def format_table(rows: list[dict]) -> str:
    head = f"{'env':28s} {'policy':11s} {'bounds':8s} {'mean return':>12s} " \
           f"{'viol. steps':>11s} {'wall s':>7s}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['env']:28s} {r['policy']:11s} {r['bounds']:8s} {r['return']:12.2f} "
                     f"{r['violating_steps']:11d} {r['wall_s']:7.2f}")
    return "\n".join(lines)
