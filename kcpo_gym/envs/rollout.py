"""Closed-loop rollouts of B systems at once, on the native vector env (so they step exactly as
``env.step`` does)."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from kcpo_gym.core.validation import check_int
from kcpo_gym.envs.system import ControlSystem


class RolloutResult(NamedTuple):
    """A batched closed-loop rollout: B systems, S steps (numpy float64)."""

    x: np.ndarray  #: [B, S+1, n] visited states (x[:, 0] = x0)
    u: np.ndarray  #: [B, S, m] controls applied (after clipping into the box)
    cost: np.ndarray  #: [B, S] stage cost c(x_t, u_t)
    violation: np.ndarray  #: [B, S] L∞ distance of the requested control outside the box
    total_cost: np.ndarray  #: [B] sum of stage costs (non-finite where diverged)
    diverged: np.ndarray  #: [B] bool, the state became non-finite


def rollout(system: ControlSystem, policy: Any, x0: Any, bounds: tuple[Any, Any] | None = None,
            steps: int | None = None, goal: Any = None) -> RolloutResult:
    """Run ``policy`` in closed loop on B systems with per-system boxes, like B envs.

    Args:
        system: the system (``kcpo_gym.envs.system(env_id)``).
        policy: anything with ``act(obs)`` taking the env's batched Dict observation (a
            :class:`kcpo_gym.policies.BasePolicy`); its ``reset()`` is called first if present.
        x0: ``[B, n]`` initial states (the env's state representation).
        bounds: ``(lo, hi)``, each a scalar, ``[m]`` or ``[B, m]``; default the in-dist box.
        steps: number of steps (default ``max_episode_steps``).
        goal: ``[B, n]`` or ``[n]`` goals (goal-conditioned systems; default the sampled goal
            is not used: the system's default goal).

    Controls are clipped into the box (``constraint_mode="clip"``) and the violation of each
    request reported; a non-finite action raises ``ValueError`` as ``env.step`` does. A system
    whose state becomes non-finite stops (its later states stay NaN, its costs NaN).
    """
    from kcpo_gym.envs.vector import BoxConstrainedVectorEnv

    x = system.check_state(x0, "x0")
    if x.ndim != 2:
        raise ValueError(f"{system.env_id}: x0 must have shape [B, {system.n_state}], "
                         f"got {list(x.shape)}")
    B, m = x.shape[0], system.n_ctrl
    steps = system.max_episode_steps if steps is None else check_int("steps", steps, 0)
    lo, hi = system.bounds_in_dist if bounds is None else bounds
    lo, hi = system.check_box(lo, hi, shape=(B,), name="bounds")
    if goal is None:
        goal = np.asarray(system.goal_values, np.float64)
    cls = type(f"{type(system).__name__}Rollout", (BoxConstrainedVectorEnv,), {"system": system})
    env = cls(B, u_bounds=(lo.min(axis=0), hi.max(axis=0)), obs_dtype="float64",
              max_episode_steps=max(steps, 1))
    options = {"state": x, "u_bounds": (lo, hi)}
    if system.goal_conditioned:
        options["goal"] = goal
    obs, _ = env.reset(options=options)
    if callable(getattr(policy, "reset", None)):
        policy.reset()
    xs = np.full((B, steps + 1, system.n_state), np.nan)
    us = np.full((B, steps, m), np.nan)
    cost = np.full((B, steps), np.nan)
    viol = np.zeros((B, steps))
    xs[:, 0] = x
    alive = np.ones(B, np.bool_)
    for t in range(steps):
        u_req = np.asarray(policy.act(obs), dtype=np.float64)
        if u_req.shape != (B, m):
            raise ValueError(f"policy.act must return [B, {m}] = [{B}, {m}], got "
                             f"{list(u_req.shape)}")
        everyone = alive.all()
        if not everyone:
            u_req = np.where(alive[:, None], u_req, 0.0)  # diverged systems: any finite action
        obs, reward, terminated, _, info = env.step(u_req)
        rows = slice(None) if everyone else alive
        us[rows, t] = np.clip(u_req, lo, hi)[rows]
        cost[rows, t] = -reward[rows]
        viol[rows, t] = info["constraint_violation"][rows]
        xs[rows, t + 1] = env.states[rows]
        if terminated.any():
            alive &= ~terminated
            if not alive.any():
                break
    total = cost.sum(axis=1)
    diverged = ~np.isfinite(xs[:, -1]).all(axis=1)
    return RolloutResult(xs, us, cost, viol, total, diverged)
