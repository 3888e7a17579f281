"""Metric definitions, fixed so that anyone can recompute them from a checkpoint.

Imitation track: ``mse_<split>`` and ``max_violation``, defined in
:mod:`kcpo_gym.data.imitation` (re-exported here).

Closed-loop track, in the Gymnasium env (its native vector env, which steps exactly as B single
envs; an env without one runs B single envs in lockstep): from each initial state (and goal), with
its box, ``max_episode_steps`` steps of ``policy.act``, replanning every step;
``closed_loop_cost`` = mean over episodes of ``Σ_t c(x_t, u_t)`` (the negated return;
:func:`closed_loop`). A diverged episode (non-finite state) costs ``inf``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from kcpo_gym.data.imitation import (
    as_numpy,
    imitation_metrics,
    imitation_mse,
    max_violation,
    plan_split,
)

__all__ = ["ClosedLoopResult", "closed_loop", "closed_loop_metrics", "imitation_metrics",
           "imitation_mse", "max_violation", "plan_split"]


class ClosedLoopResult(NamedTuple):
    """Closed-loop episodes of B systems (numpy)."""

    cost: np.ndarray  #: [B] episode cost Σ c(x_t, u_t) (inf where diverged)
    violation: float  #: the largest constraint violation the env reported
    diverged: np.ndarray  #: [B] bool
    final_state: np.ndarray  #: [B, n] the observed state after the last step (NaN if diverged)
    goal: np.ndarray  #: [B, n] the episodes' goals


class _LockstepEnvs:
    """B single envs stepped together (for an env without a native vector env)."""

    def __init__(self, env_id: str, B: int, **kwargs: Any):
        self.envs = [gym.make(env_id, **kwargs) for _ in range(B)]

    def reset(self, options: dict[str, Any]):
        obs = []
        for i, env in enumerate(self.envs):
            o, _ = env.reset(options={k: (tuple(v[j][i] for j in range(2)) if k == "u_bounds"
                                          else v[i]) for k, v in options.items()})
            obs.append(o)
        return {k: np.stack([o[k] for o in obs]) for k in obs[0]}, {}

    def step(self, actions: np.ndarray):
        out = [env.step(a) for env, a in zip(self.envs, actions)]
        obs = {k: np.stack([o[0][k] for o in out]) for k in out[0][0]}
        reward = np.array([o[1] for o in out])
        terminated = np.array([o[2] for o in out])
        truncated = np.array([o[3] for o in out])
        info = {"constraint_violation": np.array([o[4]["constraint_violation"] for o in out])}
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        for env in self.envs:
            env.close()


def closed_loop(policy: Any, env_id: str, x0: Any, u_lower: Any, u_upper: Any,
                goal: Any = None, steps: int | None = None) -> ClosedLoopResult:
    """Run ``policy.act`` in closed loop in ``env_id`` from states ``x0 [B, n]`` with boxes
    ``u_lower``/``u_upper [B, m]`` (and goals ``[B, n]``) for ``steps`` steps (default the env's
    episode length), B episodes at once."""
    from kcpo_gym.envs import canonical_env_id, system

    env_id = canonical_env_id(env_id)
    env_system = system(env_id)
    x0 = env_system.check_state(x0, "x0")
    B = x0.shape[0]
    lo, hi = env_system.check_box(u_lower, u_upper, shape=(B,), name="u_lower, u_upper")
    steps = env_system.max_episode_steps if steps is None else int(steps)
    kwargs = {"u_bounds": (lo.min(axis=0), hi.max(axis=0)), "max_episode_steps": steps}
    spec = gym.spec(env_id)
    if spec.vector_entry_point is not None:
        env = gym.make_vec(env_id, num_envs=B, vectorization_mode="vector_entry_point", **kwargs)
    else:
        env = _LockstepEnvs(env_id, B, **kwargs)
    options: dict[str, Any] = {"state": x0, "u_bounds": (lo, hi)}
    if env_system.goal_conditioned:
        if goal is None:
            raise ValueError(f"goal: {env_id} is goal-conditioned; pass goal [B, n]")
        options["goal"] = as_numpy(goal)
    try:
        obs, _ = env.reset(options=options)
        if callable(getattr(policy, "reset", None)):
            policy.reset()
        cost = np.zeros(B)
        alive = np.ones(B, np.bool_)
        worst = 0.0
        final = np.full((B, env_system.n_state), np.nan)
        for _ in range(steps):
            obs, reward, terminated, _, info = env.step(policy.act(obs))
            cost[alive] -= reward[alive]
            worst = max(worst, float(np.max(np.where(alive, info["constraint_violation"], 0.0))))
            alive &= ~np.asarray(terminated, np.bool_)
            state = as_numpy(obs["state"])
            final[alive] = state[alive]
    finally:
        env.close()
    diverged = ~alive
    cost[diverged] = np.inf
    goals = np.broadcast_to(np.asarray(env_system.goal_values, np.float64), final.shape) \
        if goal is None else as_numpy(goal)
    return ClosedLoopResult(cost, worst, diverged, final, np.array(goals))


def closed_loop_metrics(policy: Any, dataset: Mapping[str, Mapping[str, Any]],
                        env_id: str | None = None, steps: int | None = None,
                        ) -> dict[str, float | int]:
    """``closed_loop_cost_test`` / ``closed_loop_cost_ood`` (mean episode cost from the test
    initial states with the ``test`` and the ``test_ood`` boxes), ``closed_loop_diverged`` and
    ``closed_loop_max_violation``, in ``env_id`` (default the policy's env)."""
    env_id = policy.env_id if env_id is None else env_id
    out: dict[str, float | int] = {}
    diverged, worst = 0, 0.0
    for split, key in (("test", "closed_loop_cost_test"), ("test_ood", "closed_loop_cost_ood")):
        s = dataset[split]
        r = closed_loop(policy, env_id, s["x_init"], s["u_lower"], s["u_upper"],
                        s["goal"] if "goal" in s else None, steps)
        out[key] = float(np.mean(r.cost))
        diverged += int(r.diverged.sum())
        worst = max(worst, r.violation)
    out["closed_loop_diverged"] = diverged
    out["closed_loop_max_violation"] = worst
    return out
