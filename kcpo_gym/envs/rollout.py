"""The one closed-loop runner: B episodes at once on a vector env, under any policy with
``act(obs)`` (and an optional ``reset()``).

:func:`run_closed_loop` steps a Gymnasium vector env (the native one, or a ``SyncVectorEnv`` of
single envs) with the env's own observations (float32 by default) and semantics. It serves
:func:`rollout` (and ``kcpo_gym.envs.rollout`` by env id), the leaderboard's closed-loop track
(:func:`kcpo_gym.leaderboard.metrics.closed_loop`), ``evaluate`` and the episode recorder
(:func:`kcpo_gym.envs.recording.run_episode`).

Divergence is a result: a sub-env whose state or observation turns non-finite is masked. The
policy never sees its later observations (its row gets a fixed finite stand-in, its last finite
observation, so the batch keeps its shape and, under a policy whose rows are independent, the
batch mates stay bit for bit as without it; the stand-in's action is discarded), its episode
cost is ``inf`` and it never re-enters the episode (the vector env's autoreset of that row is
ignored).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from kcpo_gym.core.validation import check_int
from kcpo_gym.envs.system import ControlSystem

__all__ = ["RolloutResult", "make_vector_env", "rollout", "run_closed_loop"]


class RolloutResult(NamedTuple):
    """Closed-loop episodes of B systems, S steps at most (numpy float64).

    Entries after an episode ended (diverged, or truncated by the env) are NaN (``violation``:
    0)."""

    x: np.ndarray  #: [B, S+1, n] visited states (x[:, 0] = x0), the env's float64 states
    u: np.ndarray  #: [B, S, m] controls applied (the requests clipped into the episode's box)
    cost: np.ndarray  #: [B, S] stage cost c(x_t, u_t) (the negated reward)
    violation: np.ndarray  #: [B, S] L∞ distance of the requested control outside the box
    total_cost: np.ndarray  #: [B] Σ_t c(x_t, u_t), summed in step order (inf where diverged)
    diverged: np.ndarray  #: [B] bool, the state or its observation became non-finite
    final_state: np.ndarray  #: [B, n] the observed state after the last step (NaN if diverged)
    steps: np.ndarray  #: [B] int64, the steps each episode ran


class _RowOptions(gym.Wrapper):
    """Sub-env ``i`` of a ``SyncVectorEnv`` (which hands every sub-env the same reset options):
    takes row ``i`` of batched options (``[B, ...]`` arrays; ``u_bounds`` a ``(lo, hi)`` pair),
    as the native vector env reads them."""

    def __init__(self, env: gym.Env, i: int, num_envs: int):
        super().__init__(env)
        self._i, self._num_envs = i, num_envs

    def _row(self, value: Any) -> Any:
        a = np.asarray(value)
        return a[self._i] if a.ndim == 2 and a.shape[0] == self._num_envs else value

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if options:
            options = {k: (tuple(self._row(p) for p in v) if k == "u_bounds" and v is not None
                           else self._row(v)) for k, v in options.items()}
        return self.env.reset(seed=seed, options=options)


def make_vector_env(env_id: str, num_envs: int, **kwargs: Any) -> gym.vector.VectorEnv:
    """``num_envs`` sub-envs of the registered ``env_id`` with the single env's ``kwargs``:
    its native vector env (``vector_entry_point``), else Gymnasium's ``SyncVectorEnv`` (whose
    sub-envs read their row of batched reset options, as the native one does)."""
    if gym.spec(env_id).vector_entry_point is not None:
        return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                            **kwargs)
    return gym.vector.SyncVectorEnv([
        lambda i=i: _RowOptions(gym.make(env_id, **kwargs), i, num_envs)
        for i in range(num_envs)])


# -- helpers of the runner (observations are a Dict of [B, ...] arrays or one [B, d] array) -------
def _finite_rows(obs: Any, states: np.ndarray, B: int) -> np.ndarray | None:
    """[B] bool: the row's observation and state are finite; ``None`` when all are (the fast
    path)."""
    parts = [np.asarray(v) for v in (obs.values() if isinstance(obs, Mapping) else (obs,))]
    parts = [a for a in parts if a.dtype.kind in "fc"] + [states]
    if all(np.isfinite(a).all() for a in parts):
        return None
    ok = np.ones(B, np.bool_)
    for a in parts:
        ok &= np.isfinite(a).reshape(B, -1).all(axis=1)
    return ok


def _with_rows(obs: Any, source: Any, rows: np.ndarray) -> Any:
    """A copy of ``obs`` whose ``rows`` are taken from ``source`` (same structure)."""
    def put(a: Any, s: Any) -> np.ndarray:
        a = np.array(a, copy=True)
        a[rows] = np.asarray(s)[rows]
        return a

    if isinstance(obs, Mapping):
        return {k: put(v, source[k]) for k, v in obs.items()}
    return put(obs, source)


def _true_states(env: gym.vector.VectorEnv, obs: Any) -> np.ndarray:
    """[B, n] float64: the env's own states (the native vector env's, or each single env's),
    else the observed ones."""
    base = env.unwrapped
    if hasattr(base, "states"):
        return np.asarray(base.states, np.float64)
    envs = getattr(base, "envs", None)
    if envs is not None and all(hasattr(e.unwrapped, "state") for e in envs):
        return np.stack([np.asarray(e.unwrapped.state, np.float64) for e in envs])
    return _observed_state(obs, None)


def _observed_state(obs: Any, states: np.ndarray | None) -> np.ndarray:
    if isinstance(obs, Mapping) and "state" in obs:
        return np.asarray(obs["state"], np.float64)
    if states is None:
        raise ValueError("run_closed_loop: the observation has no 'state' and the env exposes "
                         "no states")
    return states


def _episode_boxes(env: gym.vector.VectorEnv, obs: Any, info: Mapping[str, Any], B: int,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The episodes' boxes ``(lo, hi) [B, m]`` float64: from the reset info (kcpo-gym envs),
    else the observation, else the action space."""
    for src in (info, obs):
        if isinstance(src, Mapping) and "u_lower" in src and "u_upper" in src:
            return (np.asarray(src["u_lower"], np.float64).reshape(B, -1),
                    np.asarray(src["u_upper"], np.float64).reshape(B, -1))
    space = env.single_action_space
    return (np.broadcast_to(np.asarray(space.low, np.float64).ravel(), (B, space.shape[0])),
            np.broadcast_to(np.asarray(space.high, np.float64).ravel(), (B, space.shape[0])))


def run_closed_loop(env: gym.vector.VectorEnv, policy: Any, steps: int, *,
                    seed: int | None = None, options: dict[str, Any] | None = None,
                    on_step: Callable[[int], None] | None = None) -> RolloutResult:
    """Run ``policy`` in closed loop on the B sub-envs of ``env`` for at most ``steps`` steps.

    Args:
        env: a Gymnasium vector env (B = ``env.num_envs``) with next-step autoreset, e.g.
            :func:`make_vector_env`; the caller owns it (it is not closed).
        policy: anything with ``act(obs)`` taking the env's batched observation and returning
            ``[B, m]`` actions (a :class:`kcpo_gym.policies.BasePolicy`); its ``reset()`` is
            called after the env's reset, if present.
        steps: the most steps an episode runs (one it ends earlier, truncated by the env or
            diverged, stops there).
        seed, options: passed to ``env.reset``.
        on_step: called with ``t`` after the reset (``t = 0``) and after every step ``t``.

    Every episode's stage costs are the env's negated rewards, summed in step order. A
    sub-env whose state (or observation) turns non-finite is masked: the policy gets a fixed
    finite stand-in for its row (its last finite observation; a batch mate's first one if it
    never had one), the action for that row is discarded, its ``total_cost`` is ``inf``,
    ``diverged`` True and ``final_state`` NaN; its batch mates are unaffected (bit for bit,
    under a policy whose rows are independent). The loop ends when every episode has ended.
    """
    steps = check_int("steps", steps, 0)
    B = env.num_envs
    m = int(np.prod(env.single_action_space.shape))
    space = env.single_action_space
    fill = np.clip(np.zeros(m, np.float32), space.low, space.high)  # any finite action
    with np.errstate(over="ignore", invalid="ignore"):  # a huge state overflows float32
        obs, info = env.reset(seed=seed, options=options)
    if callable(getattr(policy, "reset", None)):
        policy.reset()
    lo, hi = _episode_boxes(env, obs, info, B)
    states = _true_states(env, obs)
    n = states.shape[1]
    xs = np.full((B, steps + 1, n), np.nan)
    xs[:, 0] = states
    us = np.full((B, steps, m), np.nan)
    cost = np.full((B, steps), np.nan)
    viol = np.zeros((B, steps))
    total = np.zeros(B)
    ran = np.zeros(B, np.int64)
    final = np.full((B, n), np.nan)
    finite = _finite_rows(obs, states, B)
    running = np.ones(B, np.bool_) if finite is None else finite
    diverged = ~running
    stand_in = obs  # per row, the last finite observation (for rows no longer running)
    if not running.all() and running.any():  # never-finite rows: a batch mate's observation
        mate = np.full(B, np.flatnonzero(running)[0])
        copies = {k: np.asarray(v)[mate] for k, v in obs.items()} \
            if isinstance(obs, Mapping) else np.asarray(obs)[mate]
        stand_in = _with_rows(obs, copies, ~running)
    if on_step is not None:
        on_step(0)
    for t in range(steps):
        if not running.any():
            break
        everyone = bool(running.all())
        rows = slice(None) if everyone else running
        a = np.asarray(policy.act(obs if everyone else _with_rows(obs, stand_in, ~running)))
        if a.shape != (B, m):
            raise ValueError(f"policy.act must return [B, {m}] = [{B}, {m}], got "
                             f"{list(a.shape)}")
        if not everyone:
            a = np.array(a, copy=True)
            a[~running] = fill  # the stand-in's action is discarded
        with np.errstate(over="ignore", invalid="ignore"):
            obs, reward, terminated, truncated, info = env.step(a)
        reward = np.asarray(reward, np.float64)
        total[rows] -= reward[rows]
        cost[rows, t] = -reward[rows]
        viol[rows, t] = np.asarray(info["constraint_violation"], np.float64)[rows]
        us[rows, t] = np.clip(np.asarray(a, np.float64), lo, hi)[rows]
        ran[rows] += 1
        states = _true_states(env, obs)
        xs[rows, t + 1] = states[rows]
        finite = _finite_rows(obs, states, B)
        flagged = np.asarray(info.get("diverged", False), np.bool_)
        ended = np.asarray(terminated, np.bool_) | np.asarray(truncated, np.bool_)
        if finite is None and not flagged.any() and not ended.any():
            stand_in = obs
        else:  # some rows stop here: diverged (masked) or ended (their final observation)
            bad = running & ~(np.ones(B, np.bool_) if finite is None else finite)
            bad |= running & np.broadcast_to(flagged, (B,))
            diverged |= bad
            running &= ~bad
            stand_in = _with_rows(obs, stand_in, ~running)
            stop = running & ended
            final[stop] = _observed_state(obs, states)[stop]
            running &= ~ended
        if on_step is not None:
            on_step(t + 1)
    if running.any():
        final[running] = _observed_state(obs, states)[running]
    total[diverged] = np.inf
    final[diverged] = np.nan
    return RolloutResult(xs, us, cost, viol, total, diverged, final, ran)


def _vector_env(system: ControlSystem, B: int, **kwargs: Any) -> gym.vector.VectorEnv:
    """The env's own vector env when ``system`` is a registered env's, else a native vector env
    of ``system``."""
    if system.env_id in gym.registry:
        from kcpo_gym.envs import system as registered

        try:
            same = registered(system.env_id) is system
        except ValueError:
            same = False
        if same:
            return make_vector_env(system.env_id, B, **kwargs)
    from kcpo_gym.envs.vector import BoxConstrainedVectorEnv

    cls = type(f"{type(system).__name__}VectorEnv", (BoxConstrainedVectorEnv,), {"system": system})
    return cls(B, **kwargs)


def rollout(system: ControlSystem, policy: Any, x0: Any, bounds: tuple[Any, Any] | None = None,
            steps: int | None = None, goal: Any = None) -> RolloutResult:
    """Run ``policy`` in closed loop on B systems with per-system boxes, in the env's vector env
    (:func:`run_closed_loop`, the runner of the leaderboard's closed-loop track).

    Args:
        system: the system (``kcpo_gym.envs.system(env_id)``).
        policy: anything with ``act(obs)`` taking the env's batched Dict observation (a
            :class:`kcpo_gym.policies.BasePolicy`); its ``reset()`` is called first if present.
        x0: ``[B, n]`` initial states (the env's state representation).
        bounds: ``(lo, hi)``, each a scalar, ``[m]`` or ``[B, m]``; default the in-dist box.
        steps: number of steps (default ``max_episode_steps``).
        goal: ``[B, n]`` or ``[n]`` goals (goal-conditioned systems; default the system's
            default goal).

    The policy sees the env's default observations, float32 (before the one runner, this
    helper observed float64 states, so its costs differ from earlier versions in the last
    digits); ``x`` holds the env's float64 states. Controls are clipped into the box
    (``constraint_mode="clip"``) and the violation of each request reported; a non-finite
    action raises ``ValueError`` as ``env.step`` does. A system whose state (or observation)
    becomes non-finite stops: its later entries are NaN, its ``total_cost`` is ``inf``.
    """
    x = system.check_state(x0, "x0")
    if x.ndim != 2:
        raise ValueError(f"{system.env_id}: x0 must have shape [B, {system.n_state}], "
                         f"got {list(x.shape)}")
    B = x.shape[0]
    steps = system.max_episode_steps if steps is None else check_int("steps", steps, 0)
    lo, hi = system.bounds_in_dist if bounds is None else bounds
    lo, hi = system.check_box(lo, hi, shape=(B,), name="bounds")
    options: dict[str, Any] = {"state": x, "u_bounds": (lo, hi)}
    if system.goal_conditioned:
        options["goal"] = np.asarray(system.goal_values, np.float64) if goal is None else goal
    env = _vector_env(system, B, u_bounds=(lo.min(axis=0), hi.max(axis=0)),
                      max_episode_steps=max(steps, 1))
    try:
        return run_closed_loop(env, policy, steps, options=options)
    finally:
        env.close()
