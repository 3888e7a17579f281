"""Metric definitions, fixed so that anyone can recompute them from a checkpoint.

Imitation track: ``mse_<split>`` and ``max_violation``, defined in
:mod:`kcpo_gym.data.imitation` (re-exported here).

Closed-loop track, in the Gymnasium env (its vector env, which steps exactly as B single envs,
through the one runner :func:`kcpo_gym.envs.rollout.run_closed_loop`): from each initial state
(and goal), with its box, ``max_episode_steps`` steps of ``policy.act``, replanning every step;
the initial states are :func:`episode_starts` (for a receding-horizon ``mpc`` split, only its
episodes' starts ``t == 0``, not the states the MPC visited later);
``closed_loop_cost`` = mean over episodes of ``Σ_t c(x_t, u_t)`` (the negated return;
:func:`closed_loop`). A diverged episode (non-finite state) is masked and costs ``inf``, so the
mean cost is ``inf`` too.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from kcpo_gym.data.imitation import (
    as_numpy,
    imitation_metrics,
    imitation_mse,
    max_violation,
    plan_split,
)

__all__ = ["ClosedLoopResult", "closed_loop", "closed_loop_metrics", "episode_starts",
           "imitation_metrics", "imitation_mse", "iqm", "max_violation", "plan_split",
           "relative_cost_summary", "relative_costs", "step_time_ms"]


class ClosedLoopResult(NamedTuple):
    """Closed-loop episodes of B systems (numpy)."""

    cost: np.ndarray  #: [B] episode cost Σ c(x_t, u_t) (inf where diverged)
    violation: float  #: the largest constraint violation the env reported
    diverged: np.ndarray  #: [B] bool
    final_state: np.ndarray  #: [B, n] the observed state after the last step (NaN if diverged)
    goal: np.ndarray  #: [B, n] the episodes' goals


def episode_starts(split: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                     np.ndarray | None]:
    """The closed-loop episodes' starts of a dataset split: ``(x0 [B, n], u_lower [B, m],
    u_upper [B, m], goal [B, n] or None)``. Every sample of a Box-DDP split; of a
    receding-horizon split (one with ``t``, the step in its MPC episode) only the episodes'
    start states (``t == 0``): the others are states the MPC visited, partway to the goal."""
    rows = slice(None) if "t" not in split else np.flatnonzero(np.asarray(split["t"]) == 0)
    goal = np.asarray(split["goal"])[rows] if "goal" in split else None
    return (np.asarray(split["x_init"])[rows], np.asarray(split["u_lower"])[rows],
            np.asarray(split["u_upper"])[rows], goal)


def closed_loop(policy: Any, env_id: str, x0: Any, u_lower: Any, u_upper: Any,
                goal: Any = None, steps: int | None = None) -> ClosedLoopResult:
    """Run ``policy.act`` in closed loop in ``env_id`` from states ``x0 [B, n]`` with boxes
    ``u_lower``/``u_upper [B, m]`` (and goals ``[B, n]``) for ``steps`` steps (default the env's
    episode length), B episodes at once: the one runner,
    :func:`kcpo_gym.envs.rollout.rollout`, on the env's vector env with its float32
    observations. A diverged episode is masked (its cost ``inf``, its batch mates unaffected)."""
    from kcpo_gym.envs import canonical_env_id, system
    from kcpo_gym.envs.rollout import rollout

    env_system = system(canonical_env_id(env_id))
    if env_system.goal_conditioned and goal is None:
        raise ValueError(f"goal: {env_system.env_id} is goal-conditioned; pass goal [B, n]")
    x0 = env_system.check_state(x0, "x0")
    if x0.ndim == 2:  # the boxes' errors name them as this function's arguments
        u_lower, u_upper = env_system.check_box(u_lower, u_upper, shape=(x0.shape[0],),
                                                name="u_lower, u_upper")
    goals = None if goal is None else as_numpy(goal)
    r = rollout(env_system, policy, x0, (u_lower, u_upper), steps, goals)
    if goals is None:
        goals = np.broadcast_to(np.asarray(env_system.goal_values, np.float64),
                                r.final_state.shape)
    return ClosedLoopResult(r.total_cost, float(r.violation.max(initial=0.0)), r.diverged,
                            r.final_state, np.array(goals))


def closed_loop_metrics(policy: Any, dataset: Mapping[str, Mapping[str, Any]],
                        env_id: str | None = None, steps: int | None = None,
                        ) -> dict[str, float | int]:
    """``closed_loop_cost_test`` / ``closed_loop_cost_ood`` (mean episode cost from the test
    episodes' starts (:func:`episode_starts`) with the ``test`` and the ``test_ood`` boxes;
    ``inf`` when an episode diverged), ``closed_loop_diverged`` (the number of diverged
    episodes, both boxes) and ``closed_loop_max_violation``, in ``env_id`` (default the
    policy's env)."""
    env_id = policy.env_id if env_id is None else env_id
    out: dict[str, float | int] = {}
    diverged, worst = 0, 0.0
    for split, key in (("test", "closed_loop_cost_test"), ("test_ood", "closed_loop_cost_ood")):
        r = closed_loop(policy, env_id, *episode_starts(dataset[split]), steps)
        out[key] = float(np.mean(r.cost))
        diverged += int(r.diverged.sum())
        worst = max(worst, r.violation)
    out["closed_loop_diverged"] = diverged
    out["closed_loop_max_violation"] = worst
    return out


def step_time_ms(policy: Any, env_id: str, x0: Any, u_lower: Any, u_upper: Any,
                 goal: Any = None, steps: int = 30) -> float:
    """``step_ms``: the median wall time (ms) of one closed-loop control step, ``policy.act`` on
    one observation (batch 1), over the first ``steps`` steps of an episode in a single
    ``env_id`` env from ``x0 [n]`` with the box ``u_lower``/``u_upper [m]`` (and ``goal [n]``),
    on the calling thread's torch settings (the protocol runs with one thread)."""
    import time

    import gymnasium as gym

    env = gym.make(env_id, u_bounds=(np.asarray(u_lower, np.float64),
                                     np.asarray(u_upper, np.float64)))
    options: dict[str, Any] = {"state": np.asarray(x0, np.float64)}
    if goal is not None:
        options["goal"] = np.asarray(goal, np.float64)
    try:
        obs, _ = env.reset(seed=0, options=options)
        if callable(getattr(policy, "reset", None)):
            policy.reset()
        times = []
        for _ in range(steps):
            start = time.perf_counter()
            action = policy.act(obs)
            times.append(time.perf_counter() - start)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    finally:
        env.close()
    return 1e3 * float(np.median(times))


def relative_costs(costs: Any, expert_costs: Any) -> np.ndarray:
    """Per-episode relative cost against the data's expert from the same start under the same
    box: ``J_i / J_expert,i − 1`` ``[B]`` (0: as good as the expert; ``inf`` where the policy's
    episode diverged, its cost ``None`` or ``inf``). ``costs``, ``expert_costs``: ``[B]``."""
    J = np.array([np.inf if c is None else c for c in costs], dtype=np.float64)
    ref = np.asarray(expert_costs, dtype=np.float64)
    if ref.shape != J.shape:
        raise ValueError(f"expert_costs: {ref.shape[0] if ref.ndim else 'no'} episodes for "
                         f"{J.shape[0]} policy episodes")
    if not (np.isfinite(ref).all() and (ref > 0).all()):
        raise ValueError("expert_costs: expected finite positive episode costs")
    return J / ref - 1.0


def iqm(values: Any) -> float:
    """The interquartile mean: the mean of the middle 50% of ``values`` (rliable's IQM;
    ``scipy.stats.trim_mean`` with 25% cut from each end); ``inf`` when an infinite value
    (a diverged episode) falls in the middle half."""
    from scipy.stats import trim_mean

    x = np.sort(np.asarray(values, dtype=np.float64))
    with np.errstate(invalid="ignore"):
        return float(trim_mean(x, 0.25))


def relative_cost_summary(costs: Any, expert_costs: Any, prefix: str, tag: str
                          ) -> dict[str, Any]:
    """``{prefix}_median_{tag}`` and ``{prefix}_iqm_{tag}``: the median and IQM over episodes
    of :func:`relative_costs` (a diverged episode counts as the worst); each null with a
    ``_reason`` where it is infinite or where no per-episode expert costs exist."""
    out: dict[str, Any] = {}
    keys = (f"{prefix}_median_{tag}", f"{prefix}_iqm_{tag}")
    if expert_costs is None:
        for key in keys:
            out[key] = None
            out[f"{key}_reason"] = "the references hold no per-episode costs of the expert"
        return out
    rel = relative_costs(costs, expert_costs)
    for key, value in zip(keys, (float(np.median(rel)), iqm(rel))):
        out[key] = value if np.isfinite(value) else None
        if not np.isfinite(value):
            out[f"{key}_reason"] = (f"{int(np.sum(~np.isfinite(rel)))} of {rel.size} episodes "
                                    "diverged")
    return out
