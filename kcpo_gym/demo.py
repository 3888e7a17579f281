"""The main job on embedded defaults (``kcpo-gym demo``, ``make demo``).

Runs every env under its feedback controller and under random actions inside the bounds (in-dist
and OOD boxes), prints a per-env table (return, violating steps, wall time) and writes one GIF per
env under ``results/demo/``. Later stages add the dataset summary and the quick leaderboard.
"""

from __future__ import annotations

import statistics
from pathlib import Path

import gymnasium as gym
from tqdm import tqdm

from kcpo_gym.envs import ENV_IDS, feedback_controller, system
from kcpo_gym.envs.recording import random_policy, run_episode, save_frames


def run_demo(out_dir: str | Path = "results/demo", episodes: int = 5, seed: int = 0,
             record: bool = True) -> list[dict]:
    """Returns one row per (env, policy, bounds): mean return, violating steps, wall time."""
    out_dir = Path(out_dir)
    rows = []
    total = len(ENV_IDS) * 2 * 2 * episodes
    with tqdm(total=total, desc="demo episodes", unit="ep", leave=False) as bar:
        for env_id in ENV_IDS:
            sys = system(env_id)
            for bounds_name, box in (("in-dist", sys.bounds_in_dist), ("ood", sys.bounds_ood)):
                options = {"u_bounds": box}
                for policy_name in ("controller", "random"):
                    env = gym.make(env_id, render_mode="rgb_array")
                    policy = (feedback_controller(env_id) if policy_name == "controller"
                              else random_policy(env, seed))
                    eps = []
                    for k in range(episodes):
                        want_gif = record and k == 0 and bounds_name == "in-dist" \
                            and policy_name == "controller"
                        ep = run_episode(env, policy, seed + k, policy_name, options, want_gif)
                        if want_gif:
                            save_frames(ep.frames, out_dir / f"{sys.short_name}.gif",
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


def format_table(rows: list[dict]) -> str:
    head = f"{'env':28s} {'policy':11s} {'bounds':8s} {'mean return':>12s} " \
           f"{'viol. steps':>11s} {'wall s':>7s}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['env']:28s} {r['policy']:11s} {r['bounds']:8s} {r['return']:12.2f} "
                     f"{r['violating_steps']:11d} {r['wall_s']:7.2f}")
    return "\n".join(lines)
