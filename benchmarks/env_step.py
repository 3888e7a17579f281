"""Single-env step() time against Gymnasium's Pendulum-v1 (same run), and batched rollout speed.

    python benchmarks/env_step.py          (or: make bench-env)

Targets (SPEC §8): step ratio >= 1 (ours at least as fast as Pendulum-v1); batched torch rollout
>= 5e6 env-steps/s at B=4096 (bounds handling and cost included).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import torch
from common import machine, median_time, write_results  # benchmarks/ is the script's dir

import kcpo_gym  # noqa: F401
from kcpo_gym.envs import ENV_IDS, system


def step_time(env: gym.Env, steps: int) -> float:
    env.reset(seed=0)
    actions = [env.action_space.sample() * 0.5 for _ in range(64)]

    def run():
        for i in range(steps):
            env.step(actions[i & 63])

    return median_time(run, repeats=7) / steps


def rollout_rate(env_id: str, B: int) -> float:
    """Env-steps per second of the batched torch rollout, bounds and cost included."""
    sys_ = system(env_id)
    drawn = sys_.sample_initial_states(B, 0)
    x0 = torch.from_numpy(drawn[0] if sys_.goal_conditioned else drawn)
    lo, hi = sys_.bounds_in_dist
    gain = torch.full((1, sys_.n_ctrl), 5.0, dtype=torch.float64)

    def policy(obs):  # a cheap linear policy; the box clips it
        return -gain * obs["state"][:, : sys_.n_ctrl]

    T = sys_.max_episode_steps
    return B * T / median_time(lambda: sys_.rollout(policy, x0, (lo, hi), steps=T), repeats=5)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--batch", type=int, default=4096)
    args = p.parse_args()
    torch.set_num_threads(1)

    rows = []
    anchor_raw = step_time(gym.make("Pendulum-v1").unwrapped, args.steps)
    anchor_made = step_time(gym.make("Pendulum-v1", max_episode_steps=10**9,
                                     disable_env_checker=True), args.steps)
    for env_id in ENV_IDS:
        ours_raw = step_time(gym.make(env_id).unwrapped, args.steps)
        ours_made = step_time(gym.make(env_id, max_episode_steps=10**9,
                                       disable_env_checker=True), args.steps)
        rows.append({"env": env_id, "step_us_unwrapped": ours_raw * 1e6,
                     "step_us_gym_make": ours_made * 1e6,
                     "ratio_unwrapped": anchor_raw / ours_raw,
                     "ratio_gym_make": anchor_made / ours_made,
                     "rollout_env_steps_per_s": rollout_rate(env_id, args.batch),
                     "rollout_batch": args.batch})
    info = machine()
    lines = [
        "# env_step benchmark", "",
        f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']}, "
        f"numpy {info['numpy']}, 1 torch thread.", "",
        f"Anchor Gymnasium Pendulum-v1 step: {anchor_raw * 1e6:.2f} µs unwrapped, "
        f"{anchor_made * 1e6:.2f} µs through gym.make (same run).", "",
        "| env | step µs (unwrapped) | ratio vs Pendulum-v1 | step µs (gym.make) | ratio | "
        f"rollout env-steps/s (B={args.batch}) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['env']} | {r['step_us_unwrapped']:.2f} | {r['ratio_unwrapped']:.2f}× "
                     f"| {r['step_us_gym_make']:.2f} | {r['ratio_gym_make']:.2f}× | "
                     f"{r['rollout_env_steps_per_s']:.3g} |")
    lines += ["", "Ratio = anchor time / our time (> 1: ours is faster). Targets: ratio ≥ 1, "
              "rollout ≥ 5e6 env-steps/s.", ""]
    text = "\n".join(lines)
    print(text)
    path = write_results("env_step", {"anchor_pendulum_v1_us": {"unwrapped": anchor_raw * 1e6,
                                                                "gym_make": anchor_made * 1e6},
                                      "rows": rows}, text)
    print(f"recorded in {path}")


if __name__ == "__main__":
    main()
