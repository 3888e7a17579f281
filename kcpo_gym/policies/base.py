"""The one policy protocol: everything that acts in a kcpo-gym env presents :class:`BasePolicy`.

After Stable-Baselines3's ``BasePolicy.predict``/``_predict``: a policy implements one hook,
:meth:`BasePolicy._act` (batched float64 numpy in, controls out), and the public
:meth:`BasePolicy.act` does everything else once for every policy — it reads the env's
observation (a ``Dict`` or its flattened ``Box``, one observation or a vector env's batch),
converts dtypes, calls the hook, and puts the result exactly inside the observed box as float32
actions. The feedback controllers, random actions, the Box-DDP expert (:mod:`.reference`) and the
learned policies all derive from it, so ``rollout``, the demo, the CLI and the leaderboard take
one kind of object.

:class:`Policy` is the base of the learned policies (``torch.nn.Module`` subclasses): they implement
:meth:`Policy._plan` (``T`` controls for a batch of initial states and boxes); the public
:meth:`Policy.plan` validates the inputs and puts the plan exactly inside each box, and their
:meth:`BasePolicy._act` is the first control of a fresh plan.
"""

from __future__ import annotations

import json
import os
from abc import ABC, abstractmethod
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from kcpo_gym.core.validation import check_box, check_finite, check_int, round_box_inward
from kcpo_gym.envs import canonical_env_id, twins
from kcpo_gym.envs import system as get_system
from kcpo_gym.envs.system import ControlSystem
from kcpo_gym.policies.serialization import save_policy

__all__ = ["BasePolicy", "Observation", "Policy", "parse_observation", "squash_into_box"]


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
        check_finite(f"obs[{name!r}]", a)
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
        # float32 rounding must not push an action outside the box the env enforces: clip into
        # the observed box rounded inwards to float32 (the box itself for a float32 observation)
        lo, hi = round_box_inward(o.u_lower, o.u_upper, np.float32, name="obs u_lower, u_upper")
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

    def check_env(self, env_id: str) -> str:
        """The canonical id of ``env_id`` if this policy may act in it: its own env or a declared
        twin (:func:`kcpo_gym.envs.twins`; equal dimensions are not enough). ``ValueError``
        naming both envs otherwise."""
        target = canonical_env_id(env_id)
        declared = twins(self.env_id)
        if target != self.env_id and target not in declared:
            raise ValueError(f"a policy for {self.env_id} cannot act in {target}: a policy acts "
                             f"only in its own env or a declared twin, equal state/control "
                             f"dimensions are not enough (twins of {self.env_id}: "
                             f"{', '.join(declared) or 'none'})")
        return target

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, env_id={self.env_id!r})"


# ------------------------------------------------------------------------------------------------
# Learned policies


def _as_tensor(value: Any, dtype: torch.dtype) -> torch.Tensor:
    """A tensor input as ``dtype`` (keeping its graph), anything else copied into a new tensor
    (numpy arrays may be read-only)."""
    if isinstance(value, torch.Tensor):
        return value.to(dtype)
    return torch.from_numpy(np.array(value, dtype=np.float64)).to(dtype)


def squash_into_box(y: torch.Tensor, u_lower: torch.Tensor, u_upper: torch.Tensor,
                    ) -> torch.Tensor:
    """``tanh(y)`` mapped affinely onto ``[u_lower, u_upper]``: ``mid + half·tanh(y)``.

    y: ``[B, T, m]``; u_lower, u_upper: ``[B, m]``. Equals the common ``tanh(y)·u_upper`` when the
    box is symmetric and stays right when it is not. (Rounding may leave it one ulp outside;
    :meth:`Policy.plan` clamps as its last operation.)
    """
    mid = (0.5 * (u_lower + u_upper)).unsqueeze(1)
    half = (0.5 * (u_upper - u_lower)).unsqueeze(1)
    return mid + half * torch.tanh(y)


class Policy(BasePolicy, torch.nn.Module):
    """A learned policy: a ``torch.nn.Module`` that plans ``T`` controls inside any box.

    Subclasses set :attr:`name`, build their networks in ``__init__(env_id, horizon=10,
    **config)`` (storing the keyword arguments that rebuild them in ``self._config``), and
    implement :meth:`_plan`; they may override :meth:`loss` (the default is the imitation MSE).
    Everything else is done here once for every policy: input validation, the box (exactly, in
    the network's dtype), acting in an env (:meth:`act`: the first control of a fresh plan),
    checkpoints (:meth:`save`, :func:`kcpo_gym.policies.load`).

    Attributes:
        name, env_id, system: as :class:`BasePolicy`.
        horizon: ``T``, the number of planned controls.
        n_state, n_ctrl: the env's ``n`` and ``m``.
        input_dim: width of the network input: ``n``, or ``2n`` (state and goal) for a
            goal-conditioned env.
        config: the constructor's keyword arguments besides ``env_id`` and ``horizon``
            (JSON-serialisable): ``type(p)(p.env_id, horizon=p.horizon, **p.config)`` rebuilds
            the architecture.
        dataset_id: the dataset :func:`~kcpo_gym.policies.fit` last trained it on (or None).
        seed: the seed :func:`~kcpo_gym.policies.make` initialised it with (or None).
    """

    name = "policy"

    def __init__(self, env_id: str, horizon: int = 10):
        torch.nn.Module.__init__(self)
        BasePolicy.__init__(self, env_id)
        self.horizon: int = check_int("horizon", horizon, minimum=1)
        self.n_state: int = self.system.n_state
        self.n_ctrl: int = self.system.n_ctrl
        self.input_dim: int = self.n_state * (2 if self.system.goal_conditioned else 1)
        self.dataset_id: str | None = None
        self.seed: int | None = None
        self._config: dict[str, Any] = {}

    @property
    def config(self) -> dict[str, Any]:
        """The constructor's keyword arguments besides ``env_id`` and ``horizon`` (a copy)."""
        return json.loads(json.dumps(self._config))

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the networks' parameters (float32 unless converted)."""
        return next(self.parameters()).dtype

    # -- planning -------------------------------------------------------------------------------
    def plan(self, x_init: Any, u_lower: Any, u_upper: Any, goal: Any = None) -> torch.Tensor:
        """Plan ``T`` controls for ``B`` initial states, each inside its own box.

        Args:
            x_init: ``[B, n]`` initial states (torch tensor or numpy array).
            u_lower, u_upper: ``[B, m]`` (or ``[m]``, or scalars) box per sample, finite,
                ``u_lower < u_upper``; any box, not only the training one.
            goal: ``[B, n]`` goal states for a goal-conditioned env (Reacher), else None.

        Returns:
            ``u [B, T, m]`` in the network's dtype with ``u_lower <= u <= u_upper`` exactly
            (differentiable w.r.t. the parameters).

        Raises:
            ValueError: a wrong shape, NaN/inf, ``u_lower >= u_upper``, or a missing / extra
                goal (the message names the argument).
        """
        x, lo, hi, g = self._check_plan_inputs(x_init, u_lower, u_upper, goal)
        u = self._plan(x, lo, hi, g)
        expected = (x.shape[0], self.horizon, self.n_ctrl)
        if tuple(u.shape) != expected:
            raise RuntimeError(f"{type(self).__name__}._plan returned shape {list(u.shape)}, "
                               f"expected {list(expected)}")
        # the last operation: rounding (tanh squash, the solver's float64 -> float32) never
        # leaves the box; clamp passes the gradient through where u is inside or on the bound
        return torch.clamp(u, lo.unsqueeze(1), hi.unsqueeze(1))

    def forward(self, x_init: Any, u_lower: Any, u_upper: Any, goal: Any = None) -> torch.Tensor:
        """Same as :meth:`plan` (``policy(x_init, u_lower, u_upper, goal)``)."""
        return self.plan(x_init, u_lower, u_upper, goal)

    @abstractmethod
    def _plan(self, x_init: torch.Tensor, u_lower: torch.Tensor, u_upper: torch.Tensor,
              goal: torch.Tensor | None) -> torch.Tensor:
        """The network's plan on validated inputs in :attr:`dtype`: ``x_init [B, n]``,
        ``u_lower``/``u_upper [B, m]`` (already rounded inside the given box), ``goal [B, n]``
        or None -> ``u [B, T, m]`` inside the box up to rounding."""

    def network_input(self, x: torch.Tensor, goal: torch.Tensor | None) -> torch.Tensor:
        """What the networks read for states ``x [..., n]``: ``x``, or ``(x, goal)`` concatenated
        (``[..., 2n]``) for a goal-conditioned env; ``goal [B, n]`` broadcasts over the middle
        dims of ``x [B, ..., n]``."""
        if goal is None:
            return x
        while goal.ndim < x.ndim:
            goal = goal.unsqueeze(-2)
        return torch.cat([x, goal.expand(*x.shape[:-1], goal.shape[-1])], dim=-1)

    def _check_plan_inputs(self, x_init: Any, u_lower: Any, u_upper: Any, goal: Any,
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                      torch.Tensor | None]:
        n, m = self.n_state, self.n_ctrl
        check_finite("x_init", x_init)
        if np.ndim(x_init) != 2 or np.shape(x_init)[-1] != n or np.shape(x_init)[0] < 1:
            raise ValueError(f"x_init must have shape [B, {n}] for {self.env_id}, "
                             f"got {list(np.shape(x_init))}")
        B = int(np.shape(x_init)[0])
        check_finite("u_lower", u_lower)
        check_finite("u_upper", u_upper)
        lo64, hi64 = check_box(u_lower, u_upper, m, shape=(B,), name="u_lower, u_upper",
                               where=f"{self.name}.plan")
        # rounded inwards in the network's dtype: every value of it lies in the given box
        lo_r, hi_r = round_box_inward(lo64, hi64, torch.empty(0, dtype=self.dtype).numpy().dtype,
                                      name="u_lower, u_upper", where=f"{self.name}.plan")
        lo, hi = torch.from_numpy(lo_r), torch.from_numpy(hi_r)
        x = _as_tensor(x_init, self.dtype)
        g = None
        if self.system.goal_conditioned:
            if goal is None:
                raise ValueError(f"goal: {self.env_id} is goal-conditioned; pass goal [B, {n}]")
            check_finite("goal", goal)
            if tuple(np.shape(goal)) != (B, n):
                raise ValueError(f"goal must have shape [{B}, {n}], got {list(np.shape(goal))}")
            g = _as_tensor(goal, self.dtype)
        elif goal is not None:
            raise ValueError(f"goal: {self.env_id} is not goal-conditioned; pass goal=None")
        return x, lo, hi, g

    # -- training ------------------------------------------------------------------------------
    def loss(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The training loss on a batch of a dataset split (``x_init [B, n]``, ``u_lower``,
        ``u_upper [B, m]``, ``goal [B, n]`` if any, ``x [B, T+1, n]``, ``u [B, T, m]``): here the
        imitation MSE of the plan against the expert's ``u``; subclasses add their terms."""
        u = self.plan(batch["x_init"], batch["u_lower"], batch["u_upper"], batch.get("goal"))
        return torch.mean((u - batch["u"].to(u.dtype)) ** 2)

    # -- acting --------------------------------------------------------------------------------
    def _act(self, state, u_lower, u_upper, goal):
        with torch.no_grad():
            u = self.plan(torch.from_numpy(state), u_lower, u_upper,
                          None if goal is None else torch.from_numpy(goal))
        return u[:, 0].double().numpy()

    # -- checkpoints ---------------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str],
             weights_dtype: str | Mapping[str, str] = "float32") -> Path:
        """Write a checkpoint (weights and metadata, one file, atomically); see
        :mod:`kcpo_gym.policies.checkpoint`. ``weights_dtype="float16"`` halves the file (or
        ``{weight name: "float16"}`` for some weights)."""
        return save_policy(self, path, weights_dtype=weights_dtype)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(name={self.name!r}, env_id={self.env_id!r}, "
                f"horizon={self.horizon}, config={self._config})")
