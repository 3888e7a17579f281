"""Native vector envs: B systems stepped in one numpy call of the same dynamics.

``gym.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point", **kwargs)`` builds a
:class:`BoxConstrainedVectorEnv` for the id's system, with the single env's kwargs (``u_bounds``,
``u_bounds_sampler``, ``constraint_mode``, ``flatten``, ``obs_dtype``) and the bounds contract of
:mod:`kcpo_gym.envs.base`, per sub-env:

* ``u_bounds`` at construction: scalars, ``[m]`` or ``[B, m]`` (each sub-env's default box; the
  action space is then the smallest box holding them all);
* ``reset(seed=..., options={"u_bounds": (lo, hi), "state": x0, "goal": g, "reset_mask": mask})``
  with ``lo, hi`` of shape ``[m]`` or ``[B, m]`` (inside the action space), ``x0``/``g`` of shape
  ``[n]`` or ``[B, n]``, and an optional boolean ``reset_mask [B]`` to reset only some sub-envs;
  unspecified states, goals and boxes are drawn as the single env draws them (one generator for
  the batch, seeded by ``seed``, so the draws differ from B separately seeded single envs, as in
  Gymnasium's own ``CartPoleVectorEnv``);
* ``step(actions [B, m])``: observations, rewards, terminations and truncations ``[B]``;
  ``info["constraint_violation"]``, ``info["violating_steps"]`` and ``info["diverged"]`` are
  arrays ``[B]``. Given the same states, boxes and actions, every transition, reward and violation
  equals that of B single envs (the tests check it);
* Gymnasium's default autoreset (``AutoresetMode.NEXT_STEP``): the step after a sub-env's episode
  ended resets it (its action is ignored, its reward is 0).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from kcpo_gym.core.validation import check_finite, check_int, split_pair
from kcpo_gym.envs.base import BoundsSampler, check_env_box, env_config, float32_slack
from kcpo_gym.envs.system import NUMPY_MATH, ControlSystem, quadratic_stage_cost

__all__ = ["BoxConstrainedVectorEnv"]


class BoxConstrainedVectorEnv(VectorEnv):
    """Base of every kcpo-gym native vector env: subclasses set ``system``.

    Args:
        num_envs: B, the number of sub-envs.
        u_bounds: as the single env, or ``(lo [B, m], hi [B, m])``: each sub-env's default box
            (the action space is the smallest box holding them all).
        u_bounds_sampler, constraint_mode, flatten, obs_dtype: as the single env
            (:class:`~kcpo_gym.envs.base.BoxConstrainedEnv`).
        max_episode_steps: truncation length (default the system's).
        render_mode: not supported (``None`` only); render single envs instead.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}
    system: ControlSystem

    def __init__(self, num_envs: int, u_bounds: Any = None,
                 u_bounds_sampler: BoundsSampler | dict | None = None,
                 constraint_mode: str = "clip", flatten: bool = False,
                 obs_dtype: str = "float32", max_episode_steps: int | None = None,
                 render_mode: str | None = None):
        system = self.system
        self._where = system.env_id
        B = check_int("num_envs", num_envs, minimum=1)
        if render_mode is not None:
            raise ValueError(f"{self._where}: the native vector env does not render "
                             f"(render_mode must be None, got {render_mode!r})")
        config = env_config(system, u_bounds, u_bounds_sampler, constraint_mode, flatten,
                            obs_dtype, batch=B)
        lo, hi = config.lo, config.hi
        self._box_lo, self._box_hi = config.box_lo, config.box_hi  # the default boxes [B, m]
        self._bounds_sampler = config.sampler
        self._spec_sampler = isinstance(u_bounds_sampler, dict)
        self.max_episode_steps = system.max_episode_steps if max_episode_steps is None else \
            check_int("max_episode_steps", max_episode_steps, minimum=1)
        self.num_envs = B
        self.constraint_mode = constraint_mode
        self.render_mode = None
        self.flatten = config.flatten
        self._dtype = config.dtype
        self._space_lo, self._space_hi = lo, hi
        self.single_action_space = spaces.Box(lo.astype(np.float32), hi.astype(np.float32),
                                              dtype=np.float32)
        self.single_dict_observation_space = config.dict_space
        self.single_observation_space = config.space
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, B)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, B)
        self._x = np.tile(np.asarray(system.goal_values, np.float64), (B, 1))
        self._goal = self._x.copy()
        self._lo = self._box_lo.copy()
        self._hi = self._box_hi.copy()
        self._set_box_views()
        self._violating = np.zeros(B, np.int64)
        self._elapsed = np.zeros(B, np.int64)
        self._autoreset = np.zeros(B, np.bool_)
        self._needs_reset = True

    # -- helpers -------------------------------------------------------------------------------
    def _set_box_views(self) -> None:
        self._slack = float32_slack(self._lo, self._hi)
        self._lo_obs = self._lo.astype(self._dtype)
        self._hi_obs = self._hi.astype(self._dtype)

    def _rows(self, name: str, value: Any, width: int, B: int) -> np.ndarray:
        a = np.asarray(value, dtype=np.float64) if not hasattr(value, "detach") else \
            value.detach().cpu().double().numpy()
        if a.ndim == 1:
            a = np.broadcast_to(a, (B, a.shape[0]))
        if a.shape != (B, width):
            raise ValueError(f"{self._where}: options[{name!r}] must have shape ({width},) or "
                             f"({B}, {width}), got {a.shape}")
        return a

    def _draw_boxes(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if self._spec_sampler:  # one vectorised draw
            lo_r, hi_r = self._bounds_sampler.ranges  # type: ignore[union-attr]
            m = self.system.n_ctrl
            lo = self.np_random.uniform(*lo_r, size=(k, m))
            hi = self.np_random.uniform(*hi_r, size=(k, m))
        else:
            pairs = [self._bounds_sampler(self.np_random) for _ in range(k)]  # type: ignore[misc]
            lo = np.stack([np.broadcast_to(np.asarray(p[0], np.float64), (self.system.n_ctrl,))
                           for p in pairs])
            hi = np.stack([np.broadcast_to(np.asarray(p[1], np.float64), (self.system.n_ctrl,))
                           for p in pairs])
        return self._inside_space(lo, hi, "u_bounds_sampler", k)

    def _inside_space(self, lo: Any, hi: Any, name: str, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Validate ``k`` boxes (scalars, ``[m]`` or ``[k, m]``) inside the action space."""
        return check_env_box(self.system, lo, hi, name, batch=k,
                             space=(self._space_lo, self._space_hi))

    def _reset_rows(self, idx: np.ndarray, options: dict) -> None:
        system = self.system
        k = idx.size
        if k == 0:
            return
        drawn = system.sampler(self.np_random, k)
        if system.goal_conditioned:
            x0, g0 = drawn
        else:
            x0, g0 = drawn, np.tile(np.asarray(system.goal_values, np.float64), (k, 1))
        B = self.num_envs
        if "state" in options:
            x0 = self._rows("state", system.check_state(options["state"],
                                                        "options['state']"), system.n_state,
                            B)[idx]
        if "goal" in options:
            check_finite(f"{self._where}: options['goal']", options["goal"])
            g0 = self._rows("goal", options["goal"], system.n_state, B)[idx]
        if options.get("u_bounds") is not None:
            lo, hi = split_pair(options["u_bounds"], "options['u_bounds']", self._where)
            lo, hi = self._inside_space(lo, hi, "options['u_bounds']", B)
            lo, hi = lo[idx], hi[idx]
        elif self._bounds_sampler is not None:
            lo, hi = self._draw_boxes(k)
        else:
            lo, hi = self._box_lo[idx], self._box_hi[idx]
        self._x[idx] = x0
        self._goal[idx] = g0
        self._lo[idx] = lo
        self._hi[idx] = hi
        self._violating[idx] = 0
        self._elapsed[idx] = 0
        self._autoreset[idx] = False

    def _obs(self) -> Any:
        obs = {"state": self._x.astype(self._dtype), "u_lower": self._lo_obs.copy(),
               "u_upper": self._hi_obs.copy()}
        if self.system.goal_conditioned:
            obs["goal"] = self._goal.astype(self._dtype)
        if self.flatten:
            keys = sorted(obs)  # gymnasium's Dict order, as FlattenObservation gives
            return np.concatenate([obs[k] for k in keys], axis=1)
        return obs

    # -- gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"u_bounds", "state", "goal", "reset_mask"}
        if unknown:
            raise ValueError(f"{self._where}: unknown reset options {sorted(unknown)}; "
                             f"known: u_bounds, state, goal, reset_mask")
        if "goal" in options and not self.system.goal_conditioned:
            raise ValueError(f"{self._where}: options['goal'] is only for goal-conditioned envs")
        mask = options.pop("reset_mask", None)
        if mask is None:
            idx = np.arange(self.num_envs)
        else:
            mask = np.asarray(mask)
            if mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
                raise ValueError(f"{self._where}: options['reset_mask'] must be a bool array of "
                                 f"shape ({self.num_envs},)")
            idx = np.flatnonzero(mask)
        self._reset_rows(idx, options)
        self._set_box_views()
        self._needs_reset = False
        return self._obs(), {"u_lower": self._lo.copy(), "u_upper": self._hi.copy()}

    def step(self, actions: Any):
        if self._needs_reset:
            raise gym.error.ResetNeeded(f"{self._where}: call reset() before step()")
        system = self.system
        B, m = self.num_envs, system.n_ctrl
        try:
            a = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{self._where}: actions must be numeric, got {actions!r}") from None
        if a.shape != (B, m):
            raise ValueError(f"{self._where}: actions must have shape ({B}, {m}), got {a.shape}")
        resetting = self._autoreset.copy()
        if not np.isfinite(a).all() and not np.isfinite(a[~resetting]).all():
            raise ValueError(f"{self._where}: actions must be finite")
        lo, hi = self._lo, self._hi
        clipped = np.clip(a, lo, hi)
        excess = np.abs(a - clipped)
        outside = excess > self._slack  # within the slack: float32 round-off, snapped onto it
        any_outside = bool(outside.any())
        if any_outside:
            violation = np.where(outside, excess, 0.0).max(axis=1)
            violation[resetting] = 0.0
        else:  # the common case: every action inside its box
            violation = np.zeros(B)
        violating = violation > 0.0
        if self.constraint_mode == "raise" and violating.any():
            i = int(np.flatnonzero(violating)[0])
            raise ValueError(f"{self._where}: sub-env {i}: action {a[i].tolist()} violates the "
                             f"episode's bounds [{lo[i].tolist()}, {hi[i].tolist()}] by "
                             f"{violation[i]:.6g}")
        u = clipped if self.constraint_mode == "clip" else np.where(outside, a, clipped)
        x = self._x
        goal = self._goal if system.goal_conditioned else system.goal_values
        cost = quadratic_stage_cost(NUMPY_MATH, x, u, goal, system.weight_values,
                                    system.ctrl_penalty)
        with np.errstate(over="ignore", invalid="ignore"):
            x_next = system.dynamics(x, u)
        if any_outside:
            self._violating += violating
        self._elapsed += 1
        finite = np.isfinite(x_next)
        terminated = np.zeros(B, np.bool_) if finite.all() else ~finite.all(axis=1)
        truncated = self._elapsed >= self.max_episode_steps
        rewards = -cost
        if resetting.any():  # NEXT_STEP autoreset: these sub-envs start a new episode now
            x_next[resetting] = self._x[resetting]  # overwritten by the reset below
            self._x = x_next
            self._reset_rows(np.flatnonzero(resetting), {})
            self._set_box_views()
            rewards[resetting] = 0.0
            terminated[resetting] = False
            truncated[resetting] = False
        else:
            self._x = x_next
        self._autoreset = terminated | truncated
        info = {"constraint_violation": violation, "violating_steps": self._violating.copy(),
                "diverged": terminated.copy()}
        return self._obs(), rewards, terminated, truncated, info

    @property
    def states(self) -> np.ndarray:
        """Current states ``[B, n]`` float64 (a copy)."""
        return self._x.copy()

    @property
    def goals(self) -> np.ndarray:
        """Current goals ``[B, n]`` float64 (a copy)."""
        return self._goal.copy()

    @property
    def episode_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Current boxes ``(lo [B, m], hi [B, m])`` float64 (copies)."""
        return self._lo.copy(), self._hi.copy()
