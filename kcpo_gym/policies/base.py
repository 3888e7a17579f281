"""The one policy protocol: everything that acts in a kcpo-gym env presents :class:`BasePolicy`.

After Stable-Baselines3's ``BasePolicy.predict``/``_predict``: a policy implements one hook,
:meth:`BasePolicy._act` (batched float64 numpy in, controls out), and the public
:meth:`BasePolicy.act` does everything else once for every policy — it reads the env's
observation (a ``Dict`` or its flattened ``Box``, one observation or a vector env's batch),
converts dtypes, calls the hook, and puts the result exactly inside the observed box as float32
actions. The feedback controllers, random actions, the Box-DDP expert (:mod:`.reference`) and the
learned policies all derive from it, so ``rollout``, the demo, the CLI and the leaderboard take
one kind of object.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, NamedTuple

import numpy as np

from kcpo_gym.envs import system as get_system
from kcpo_gym.envs.system import ControlSystem

__all__ = ["BasePolicy", "Observation", "parse_observation"]


class Observation(NamedTuple):
    """A batch of observations as float64 numpy arrays (``B`` systems)."""

    state: np.ndarray  #: [B, n]
    u_lower: np.ndarray  #: [B, m]
    u_upper: np.ndarray  #: [B, m]
    goal: np.ndarray | None  #: [B, n] (goal-conditioned envs), else None
    single: bool  #: the input was one observation (not a batch)


def parse_observation(system: ControlSystem, obs: Any) -> Observation:
    """Read an env observation of ``system``: the ``Dict`` (``state``, ``u_lower``, ``u_upper``,
    ``goal``) or its flattened ``Box`` (keys in sorted order, as ``flatten=True`` gives), one
    (``[n]``) or a batch (``[B, n]``)."""
    n, m, goal_conditioned = system.n_state, system.n_ctrl, system.goal_conditioned
    if isinstance(obs, dict):
        missing = [k for k in ("state", "u_lower", "u_upper") if k not in obs]
        if missing or (goal_conditioned and "goal" not in obs):
            want = "state, u_lower, u_upper" + (", goal" if goal_conditioned else "")
            raise ValueError(f"obs must hold {want}; got keys {sorted(obs)}")
        state = np.asarray(obs["state"], dtype=np.float64)
        single = state.ndim == 1
        parts = [state, obs["u_lower"], obs["u_upper"]]
        if goal_conditioned:
            parts.append(obs["goal"])
        arrays = [np.atleast_2d(np.asarray(a, dtype=np.float64)) for a in parts]
    else:
        flat = np.asarray(obs, dtype=np.float64)
        width = 2 * n + 2 * m if goal_conditioned else n + 2 * m
        if flat.ndim not in (1, 2) or flat.shape[-1] != width:
            raise ValueError(f"obs: a flat observation of {system.env_id} has {width} entries, "
                             f"got shape {list(flat.shape)}")
        single = flat.ndim == 1
        flat = np.atleast_2d(flat)
        cuts = ([n, 2 * n, 2 * n + m] if goal_conditioned else [n, n + m])  # sorted keys
        pieces = np.split(flat, cuts, axis=1)
        if goal_conditioned:
            goal, state, lo, hi = pieces
            arrays = [state, lo, hi, goal]
        else:
            arrays = pieces
    widths = [n, m, m] + ([n] if goal_conditioned else [])
    names = ["state", "u_lower", "u_upper", "goal"]
    B = arrays[0].shape[0]
    for name, a, w in zip(names, arrays, widths):
        if a.ndim != 2 or a.shape != (B, w):
            raise ValueError(f"obs[{name!r}] must have shape [{w}] or [B, {w}] (B={B}), "
                             f"got {list(a.shape)}")
        if not np.isfinite(a).all():
            raise ValueError(f"obs[{name!r}] must be finite")
    goal = arrays[3] if goal_conditioned else None
    return Observation(arrays[0], arrays[1], arrays[2], goal, single)


class BasePolicy(ABC):
    """Anything that acts in a kcpo-gym env.

    Subclasses set :attr:`name` and implement :meth:`_act`; stateful ones (a warm-started
    planner) override :meth:`reset`, which callers invoke at the start of every episode.

    Attributes:
        name: short name of the policy (``"controller"``, ``"kcpo"``, ...).
        env_id: the env it acts in (``"KCPO/Pendulum-v0"``).
        system: that env's :class:`~kcpo_gym.envs.system.ControlSystem`.
    """

    name: str = "policy"

    def __init__(self, env_id: str):
        self.system: ControlSystem = get_system(env_id)
        self.env_id: str = self.system.env_id

    def act(self, obs: Any) -> np.ndarray:
        """The action(s) for an env observation: float32 ``[m]`` for one observation, ``[B, m]``
        for a vector env's batch, always inside the observed box ``[u_lower, u_upper]``."""
        o = parse_observation(self.system, obs)
        u = np.asarray(self._act(o.state, o.u_lower, o.u_upper, o.goal), dtype=np.float64)
        B, m = o.state.shape[0], self.system.n_ctrl
        if u.shape != (B, m):
            raise RuntimeError(f"{type(self).__name__}._act returned shape {list(u.shape)}, "
                               f"expected {[B, m]}")
        if not np.isfinite(u).all():
            raise RuntimeError(f"{type(self).__name__}._act returned NaN or inf")
        # float32 rounding must not push an action outside the box the env enforces
        lo, hi = o.u_lower.astype(np.float32), o.u_upper.astype(np.float32)
        a = np.minimum(np.maximum(u.astype(np.float32), lo), hi)
        return a[0] if o.single else a

    def reset(self) -> None:  # noqa: B027 - a hook with a default, not abstract
        """Forget per-episode state (warm starts); a no-op for stateless policies."""

    @abstractmethod
    def _act(self, state: np.ndarray, u_lower: np.ndarray, u_upper: np.ndarray,
             goal: np.ndarray | None) -> np.ndarray:
        """Controls for a batch: ``state [B, n]``, ``u_lower``/``u_upper [B, m]``, ``goal
        [B, n]`` or None (float64 numpy) -> ``u [B, m]`` (clipped into the box by
        :meth:`act`)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, env_id={self.env_id!r})"
