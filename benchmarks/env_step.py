"""Single-env step() against Gymnasium's Pendulum-v1, and the native vector envs at B=4096
against Gymnasium's own CartPoleVectorEnv (both anchors measured in the same run).

    .venv/bin/python benchmarks/env_step.py

Targets: single step ratio >= 1 (ours at least as fast as Pendulum-v1); native vector env
env-steps/s at B=4096 >= CartPoleVectorEnv's (ratio >= 1); the batched rollout helper (which
steps the native vector env under a policy) >= 5e6 env-steps/s.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import torch
from common import machine, median_time, write_results  # benchmarks/ is the script's dir

import kcpo_gym  # noqa: F401
from kcpo_gym.envs import rollout, system
from kcpo_gym.policies import BasePolicy

ANALYTIC = ("KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
            "KCPO/DifferentialDrive-v0")


def step_time(env: gym.Env, steps: int) -> float:
    env.reset(seed=0)
    actions = [env.action_space.sample() * 0.5 for _ in range(64)]

    def run():
        for i in range(steps):
            env.step(actions[i & 63])

    return median_time(run, repeats=7) / steps


def vector_rate(env_id: str, B: int, steps: int = 200) -> float:
    """Env-steps per second of ``gym.make_vec(..., vectorization_mode="vector_entry_point")``
    with random actions inside the action space (autoresets included)."""
    env = gym.make_vec(env_id, num_envs=B, vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(8)]

    def run():
        for i in range(steps):
            env.step(actions[i & 7])

    return B * steps / median_time(run, repeats=5)


class _Linear(BasePolicy):
    """A cheap linear policy (the box clips it)."""

    def _act(self, state, u_lower, u_upper, goal):
        return -5.0 * state[:, : self.system.n_ctrl]


def rollout_rate(env_id: str, B: int) -> float:
    """Env-steps per second of the batched rollout helper under a cheap policy."""
    env_system = system(env_id)
    drawn = env_system.sample_initial_states(B, 0)
    x0 = drawn[0] if env_system.goal_conditioned else drawn
    policy = _Linear(env_id)
    T = env_system.max_episode_steps
    return B * T / median_time(lambda: rollout(env_id, policy, x0, steps=T), repeats=5)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--batch", type=int, default=4096)
    args = p.parse_args()
    torch.set_num_threads(1)

    rows = []
    anchor_vec = vector_rate("CartPole-v1", args.batch)
    anchor_raw = step_time(gym.make("Pendulum-v1").unwrapped, args.steps)
    anchor_made = step_time(gym.make("Pendulum-v1", max_episode_steps=10**9,
                                     disable_env_checker=True), args.steps)
    for env_id in ANALYTIC:
        ours_raw = step_time(gym.make(env_id).unwrapped, args.steps)
        ours_made = step_time(gym.make(env_id, max_episode_steps=10**9,
                                       disable_env_checker=True), args.steps)
        rows.append({"env": env_id, "step_us_unwrapped": ours_raw * 1e6,
                     "step_us_gym_make": ours_made * 1e6,
                     "ratio_unwrapped": anchor_raw / ours_raw,
                     "ratio_gym_make": anchor_made / ours_made,
                     "vector_env_steps_per_s": (vec := vector_rate(env_id, args.batch)),
                     "vector_ratio": vec / anchor_vec,
                     "rollout_env_steps_per_s": rollout_rate(env_id, args.batch),
                     "batch": args.batch})
    info = machine()
    lines = [
        "# env_step benchmark", "",
        f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']}, "
        f"numpy {info['numpy']}, 1 torch thread.", "",
        f"Anchor Gymnasium Pendulum-v1 step: {anchor_raw * 1e6:.2f} µs unwrapped, "
        f"{anchor_made * 1e6:.2f} µs through gym.make (same run). Anchor Gymnasium "
        f"CartPoleVectorEnv at B={args.batch}: {anchor_vec:.3g} env-steps/s (same run).", "",
        "| env | step µs (unwrapped) | ratio vs Pendulum-v1 | step µs (gym.make) | ratio | "
        f"vector env-steps/s (B={args.batch}) | ratio vs CartPoleVectorEnv | "
        "rollout env-steps/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['env']} | {r['step_us_unwrapped']:.2f} | {r['ratio_unwrapped']:.2f}× "
                     f"| {r['step_us_gym_make']:.2f} | {r['ratio_gym_make']:.2f}× | "
                     f"{r['vector_env_steps_per_s']:.3g} | {r['vector_ratio']:.2f}× | "
                     f"{r['rollout_env_steps_per_s']:.3g} |")
    lines += ["", "Ratios > 1: ours is faster. Targets: single-step ratio ≥ 1, vector ratio ≥ 1, "
              "rollout ≥ 5e6 env-steps/s.", ""]
    text = "\n".join(lines)
    print(text)
    path = write_results("env_step", {"anchor_pendulum_v1_us": {"unwrapped": anchor_raw * 1e6,
                                                                "gym_make": anchor_made * 1e6},
                                      "anchor_cartpole_vector_env_steps_per_s": anchor_vec,
                                      "rows": rows}, text)
    print(f"recorded in {path}")


if __name__ == "__main__":
    main()
