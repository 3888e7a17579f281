"""The bounds contract, once: a Gymnasium env whose control box can change every episode.

* ``u_bounds=(lo, hi)`` at construction: scalars or length-m sequences (a ``[B, m]`` box belongs
  to the vector env); this box is the ``action_space`` and stays fixed for the env's life (vector
  envs need identical spaces).
* Every box (at construction, per episode) must hold two float32 values once rounded inwards
  (:func:`~kcpo_gym.core.validation.round_box_inward`): the action space and the default
  observations are float32, so a box they collapse (``[1, 1 + 1e-9]``) is a ``ValueError``.
* Each episode has its own box inside the action space: ``reset(options={"u_bounds": ...})``, or
  drawn by ``u_bounds_sampler``, or (default) the whole action space. The box travels in the
  observation (``u_lower``, ``u_upper``) and the env enforces it.
* ``constraint_mode``: ``"clip"`` (default: clip into the box, report), ``"raise"``
  (``ValueError``) or ``"allow"`` (apply as given, report). ``info["constraint_violation"]`` is the
  L∞ distance of the action outside the box (0.0 inside) and ``info["violating_steps"]`` the
  episode's running count of violating steps.
* reward = −c(x_t, u_t) with u_t the applied action; terminated only when the state becomes
  non-finite (``info["diverged"] = True``); truncation by ``max_episode_steps`` (``gym.make``).

``u_bounds_sampler`` is a callable ``(np_random: Generator) -> (lo, hi)`` or a JSON range spec
``{"lower": [a, b], "upper": [c, d]}``: per episode and per control, lo ~ U(a, b), hi ~ U(c, d).
"""

from __future__ import annotations

import math
import os
from abc import abstractmethod
from collections.abc import Callable
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from kcpo_gym.core.validation import box_inside, round_box_inward, split_pair
from kcpo_gym.envs.system import SCALAR_MATH, ControlSystem, quadratic_stage_cost

CONSTRAINT_MODES = ("clip", "raise", "allow")
BoundsSampler = Callable[[np.random.Generator], tuple[Any, Any]]


def range_spec_sampler(spec: dict, m: int, where: str) -> BoundsSampler:
    keys = set(spec)
    if keys != {"lower", "upper"}:
        raise ValueError(f"{where}: u_bounds_sampler spec needs exactly the keys 'lower' and "
                         f"'upper', got {sorted(keys)}")
    ranges = {}
    for k in ("lower", "upper"):
        r = np.asarray(spec[k], dtype=np.float64)
        if r.shape != (2,) or not np.isfinite(r).all() or r[0] > r[1]:
            raise ValueError(f"{where}: u_bounds_sampler {k!r} must be a finite range [a, b] "
                             f"with a <= b, got {spec[k]!r}")
        ranges[k] = r
    if ranges["lower"][1] >= ranges["upper"][0]:
        raise ValueError(f"{where}: u_bounds_sampler ranges must keep lower < upper, got "
                         f"{spec!r}")
    # rounding inwards is monotone: every draw then holds two float32 values too
    round_box_inward(ranges["lower"][1], ranges["upper"][0], name="u_bounds_sampler ranges "
                     "(the largest lower and the smallest upper bound)", where=where)

    def sample(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        lo = rng.uniform(*ranges["lower"], size=m)
        hi = rng.uniform(*ranges["upper"], size=m)
        return lo, hi

    sample.ranges = (ranges["lower"], ranges["upper"])  # the vector env draws a batch at once
    return sample


def float32_slack(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per-control tolerance for float32 round-off of the bounds (``lo, hi [..., m]`` -> same
    shape): an action that equals a bound in float32 (e.g. read from the float32 observation) is
    not a violation; it is snapped onto the float64 bound."""
    scale = np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
    return 4 * float(np.finfo(np.float32).eps) * scale


def check_env_box(system: ControlSystem, lo: Any, hi: Any, name: str, batch: int | None = None,
                  space: tuple[np.ndarray, np.ndarray] | None = None,
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Validate a box handed to an env of ``system`` (``ValueError`` naming the env and ``name``).

    A single env (``batch=None``) takes scalars or ``[m]`` only (-> ``[m]``); a vector env of
    ``batch`` sub-envs also ``[batch, m]`` (-> ``[batch, m]``). With ``space`` (the action space)
    the box must lie inside it (float32 round-off tolerated; clamped onto it). The box must hold
    two float32 values once rounded inwards (the action and observation dtype).
    """
    where = system.env_id
    lo, hi = system.check_box(lo, hi, shape=None if batch is None else (batch,), name=name)
    if batch is None and lo.ndim != 1:
        raise ValueError(f"{where}: {name} must be scalars or length-{system.n_ctrl} sequences "
                         f"for a single env, got a box of shape {list(lo.shape)}; a [B, m] box "
                         f"belongs to the vector env (gym.make_vec)")
    if space is not None:
        lo, hi = box_inside(lo, hi, *space, name=name, where=where)
    round_box_inward(lo, hi, np.float32, name=name, where=where)
    return lo, hi


class EnvConfig(NamedTuple):
    """The validated construction arguments shared by the single and the vector env."""

    lo: np.ndarray  #: [m] the action space's lower bound (float64)
    hi: np.ndarray  #: [m] its upper bound
    box_lo: np.ndarray  #: the default episode box's lower bound: [m], or [B, m] (vector env)
    box_hi: np.ndarray  #: its upper bound
    sampler: BoundsSampler | None  #: per-episode box sampler, or None
    constraint_mode: str
    dtype: np.dtype  #: observation dtype
    flatten: bool
    dict_space: spaces.Dict  #: the single observation as a Dict space
    space: spaces.Space  #: the single observation space (flattened when ``flatten``)


def env_config(system: ControlSystem, u_bounds: Any, u_bounds_sampler: Any, constraint_mode: str,
               flatten: bool, obs_dtype: str, batch: int | None = None) -> EnvConfig:
    """Validate the env kwargs of ``system`` (``ValueError`` naming the env and the argument)
    and build the observation spaces. ``batch``: the vector env's B, where ``u_bounds`` may be
    ``[B, m]`` (the action space is then the smallest box holding every sub-env's box)."""
    where = system.env_id
    m, n = system.n_ctrl, system.n_state
    if u_bounds is None:
        box_lo, box_hi = system.bounds_in_dist
        if batch is not None:
            box_lo, box_hi = np.tile(box_lo, (batch, 1)), np.tile(box_hi, (batch, 1))
    else:
        box_lo, box_hi = check_env_box(system, *split_pair(u_bounds, "u_bounds", where),
                                       "u_bounds", batch)
    lo, hi = (box_lo, box_hi) if batch is None else (box_lo.min(axis=0), box_hi.max(axis=0))
    if constraint_mode not in CONSTRAINT_MODES:
        raise ValueError(f"{where}: constraint_mode must be one of {CONSTRAINT_MODES}, "
                         f"got {constraint_mode!r}")
    if obs_dtype not in ("float32", "float64"):
        raise ValueError(f"{where}: obs_dtype must be 'float32' or 'float64', got {obs_dtype!r}")
    if isinstance(u_bounds_sampler, dict):
        sampler: BoundsSampler | None = range_spec_sampler(u_bounds_sampler, m, where)
    elif u_bounds_sampler is None or callable(u_bounds_sampler):
        sampler = u_bounds_sampler
    else:
        raise ValueError(f"{where}: u_bounds_sampler must be a callable or a range spec dict, "
                         f"got {u_bounds_sampler!r}")
    dtype = np.dtype(obs_dtype)
    space_lo, space_hi = lo.astype(dtype), hi.astype(dtype)
    obs = {
        "state": spaces.Box(-np.inf, np.inf, (n,), dtype=dtype),
        "u_lower": spaces.Box(space_lo, space_hi, dtype=dtype),
        "u_upper": spaces.Box(space_lo, space_hi, dtype=dtype),
    }
    if system.goal_conditioned:
        obs["goal"] = spaces.Box(-np.inf, np.inf, (n,), dtype=dtype)
    dict_space = spaces.Dict(obs)
    space = spaces.flatten_space(dict_space) if flatten else dict_space
    return EnvConfig(lo, hi, box_lo, box_hi, sampler, constraint_mode, dtype, bool(flatten),
                     dict_space, space)


class BoxConstrainedEnv(gym.Env):
    """Base of every kcpo-gym env: subclasses set ``system`` and implement ``_draw``.

    The bounds contract: ``u_bounds`` is the fixed action space; each episode has its own box
    inside it, observed as ``u_lower``/``u_upper`` and enforced by the env.

    Args:
        u_bounds: ``(lo, hi)``, scalars or length-m: the action space (default the system's
            in-distribution box). A box that float32 cannot tell apart (``(1, 1 + 1e-9)``) is a
            ``ValueError`` naming it; a ``[B, m]`` box belongs to the vector env.
        u_bounds_sampler: each episode's box when ``reset`` is not given one: a callable
            ``rng -> (lo, hi)`` or a JSON range spec ``{"lower": [a, b], "upper": [c, d]}``
            (default: the whole action space).
        constraint_mode: ``"clip"`` (default: clip into the box and report), ``"raise"``
            (``ValueError``) or ``"allow"`` (apply as given and report).
        flatten: observe the flat ``Box`` of ``gymnasium.wrappers.FlattenObservation`` instead
            of the ``Dict``.
        render_mode: ``"rgb_array"`` (500×500×3) or ``"human"`` (pygame).
        obs_dtype: ``"float32"`` (default) or ``"float64"``.

    ``reset(options=...)`` takes ``u_bounds`` (this episode's box), ``state`` (an exact x0) and,
    for goal-conditioned envs, ``goal``. ``step`` reports ``info["constraint_violation"]`` (the
    L∞ distance of the action outside the box; an action equal to a bound in float32 is not a
    violation) and ``info["violating_steps"]`` (the episode's count); a state that turns
    non-finite terminates the episode with ``info["diverged"] = True``.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20}
    system: ControlSystem
    screen_size = 500

    def __init__(self, u_bounds: Any = None, u_bounds_sampler: BoundsSampler | dict | None = None,
                 constraint_mode: str = "clip", flatten: bool = False,
                 render_mode: str | None = None, obs_dtype: str = "float32"):
        system = self.system
        self._where = system.env_id
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"{self._where}: render_mode must be one of "
                             f"{self.metadata['render_modes']} or None, got {render_mode!r}")
        config = env_config(system, u_bounds, u_bounds_sampler, constraint_mode, flatten,
                            obs_dtype)
        lo, hi, m = config.lo, config.hi, system.n_ctrl
        self._bounds_sampler = config.sampler
        self.constraint_mode = constraint_mode
        self.render_mode = render_mode
        self.flatten = config.flatten
        self._dtype = config.dtype
        self._space_lo, self._space_hi = lo, hi
        self.action_space = spaces.Box(lo.astype(np.float32), hi.astype(np.float32),
                                       dtype=np.float32)
        self.dict_observation_space = config.dict_space
        self.observation_space = config.space
        # Per-episode state, as Python floats: step() works on tuples (see envs.system).
        self._x: tuple[float, ...] = tuple(system.goal_values)
        self._goal: tuple[float, ...] = tuple(system.goal_values)
        self._lo: tuple[float, ...] = tuple(lo.tolist())
        self._hi: tuple[float, ...] = tuple(hi.tolist())
        self._slack = tuple(float32_slack(lo, hi).tolist())
        self._lo_obs = lo.astype(self._dtype)
        self._hi_obs = hi.astype(self._dtype)
        self._violating_steps = 0
        self._elapsed = 0
        self._last_u: tuple[float, ...] = (0.0,) * m
        self._needs_reset = True  # step() before reset() (or after the episode ended) refused
        self._screen = None
        self._clock = None

    # -- public helpers ------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """Current state x [n] float64 (a copy)."""
        return np.array(self._x, dtype=np.float64)

    @property
    def episode_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """This episode's box (lo [m], hi [m]) float64."""
        return np.array(self._lo), np.array(self._hi)

    @property
    def goal(self) -> np.ndarray:
        """This episode's goal state [n] float64."""
        return np.array(self._goal, dtype=np.float64)

    # -- gymnasium API -------------------------------------------------------------------------
    def _episode_box(self, value: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = split_pair(value, name, self._where)
        return check_env_box(self.system, lo, hi, name, space=(self._space_lo, self._space_hi))

    def _vector(self, value: Any, name: str) -> tuple[float, ...]:
        a = self.system.check_state(value, f"options[{name!r}]")
        if a.ndim != 1:
            raise ValueError(f"{self._where}: options[{name!r}] must have shape "
                             f"({self.system.n_state},), got {a.shape}")
        return tuple(a.tolist())

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        system = self.system
        options = dict(options or {})
        unknown = set(options) - {"u_bounds", "state", "goal"}
        if unknown:
            raise ValueError(f"{self._where}: unknown reset options {sorted(unknown)}; "
                             f"known: u_bounds, state, goal")
        if "goal" in options and not system.goal_conditioned:
            raise ValueError(f"{self._where}: options['goal'] is only for goal-conditioned envs")
        drawn = system.sampler(self.np_random, 1)
        if system.goal_conditioned:
            x0, g0 = drawn[0][0], drawn[1][0]
        else:
            x0, g0 = drawn[0], np.asarray(system.goal_values)
        self._x = self._vector(options["state"], "state") if "state" in options else \
            tuple(x0.tolist())
        self._goal = self._vector(options["goal"], "goal") if "goal" in options else \
            tuple(np.asarray(g0).tolist())
        if options.get("u_bounds") is not None:
            lo, hi = self._episode_box(options["u_bounds"], "options['u_bounds']")
        elif self._bounds_sampler is not None:
            lo, hi = self._episode_box(self._bounds_sampler(self.np_random), "u_bounds_sampler")
        else:
            lo, hi = self._space_lo, self._space_hi
        self._lo, self._hi = tuple(lo.tolist()), tuple(hi.tolist())
        self._slack = tuple(float32_slack(lo, hi).tolist())
        self._lo_obs, self._hi_obs = lo.astype(self._dtype), hi.astype(self._dtype)
        self._violating_steps = 0
        self._elapsed = 0
        self._last_u = (0.0,) * system.n_ctrl
        self._needs_reset = False
        if self.render_mode == "human":
            self.render()
        return self._obs(), {"u_lower": lo.copy(), "u_upper": hi.copy()}

    def _obs(self):
        obs = {"state": np.array(self._x, dtype=self._dtype),
               "u_lower": self._lo_obs.copy(), "u_upper": self._hi_obs.copy()}
        if self.system.goal_conditioned:
            obs["goal"] = np.array(self._goal, dtype=self._dtype)
        if self.flatten:
            return spaces.flatten(self.dict_observation_space, obs)
        return obs

    def step(self, action: Any):
        if self._needs_reset:
            raise gym.error.ResetNeeded(
                f"{self._where}: call reset() before step() (and after an episode ends)")
        system = self.system
        m = system.n_ctrl
        if isinstance(action, np.ndarray) and action.shape == (m,):
            u = action.tolist()
        else:
            try:
                a = np.asarray(action, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{self._where}: action must be numeric, got {action!r}") from None
            if a.size != m or a.ndim > 1:
                raise ValueError(f"{self._where}: action must have shape ({m},), got {a.shape}")
            u = a.reshape(m).tolist()
        violation = 0.0
        clip = self.constraint_mode == "clip"
        for i in range(m):
            ui = u[i]
            if not math.isfinite(ui):
                raise ValueError(f"{self._where}: action must be finite, got {u}")
            lo, hi = self._lo[i], self._hi[i]
            if ui < lo:
                if lo - ui <= self._slack[i]:
                    u[i] = lo  # float32 round-off of the bound, not a violation
                else:
                    violation = max(violation, lo - ui)
                    if clip:
                        u[i] = lo
            elif ui > hi:
                if ui - hi <= self._slack[i]:
                    u[i] = hi
                else:
                    violation = max(violation, ui - hi)
                    if clip:
                        u[i] = hi
        if violation > 0.0:
            if self.constraint_mode == "raise":
                raise ValueError(f"{self._where}: action {u} violates the episode's bounds "
                                 f"[{list(self._lo)}, {list(self._hi)}] by {violation:.6g}")
            self._violating_steps += 1
        x = self._x
        cost = quadratic_stage_cost(SCALAR_MATH, x, u, self._goal, system.weight_values,
                                    system.ctrl_penalty)
        x_next = system.step_one(x, u)
        self._x = x_next
        self._last_u = tuple(u)
        self._elapsed += 1
        info = {"constraint_violation": violation, "violating_steps": self._violating_steps}
        if self.render_mode == "human":
            self.render()
        # Under gym.make the TimeLimit wrapper truncates (spec set); used directly, the env does.
        truncated = self.spec is None and self._elapsed >= system.max_episode_steps
        if all(map(math.isfinite, x_next)):
            self._needs_reset = truncated
            return self._obs(), -float(cost), False, truncated, info
        info["diverged"] = True
        self._needs_reset = True
        with np.errstate(over="ignore", invalid="ignore"):
            return self._obs(), -float(cost), True, truncated, info

    # -- rendering -----------------------------------------------------------------------------
    @abstractmethod
    def _draw(self, surface, pygame) -> None:
        """Draw the current state onto a ``screen_size``² pygame surface (white background)."""

    def _draw_control_bar(self, surface, pygame) -> None:
        """Controls as bars inside the episode's box, red when the request was clipped."""
        size = self.screen_size
        m = self.system.n_ctrl
        for i in range(m):
            lo, hi, ui = self._lo[i], self._hi[i], self._last_u[i]
            y = size - 18 - 14 * i
            left, right = 40, size - 40
            pygame.draw.rect(surface, (200, 200, 200), (left, y, right - left, 8))
            frac = 0.5 if hi == lo else min(max((ui - lo) / (hi - lo), 0.0), 1.0)
            zero = 0.5 if not (lo < 0 < hi) else (0 - lo) / (hi - lo)
            x0, x1 = left + zero * (right - left), left + frac * (right - left)
            pygame.draw.rect(surface, (40, 90, 200), (min(x0, x1), y, abs(x1 - x0) + 1, 8))

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode= to make()")
            return None
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame

        size = self.screen_size
        if self.render_mode == "human" and self._screen is None:
            pygame.init()
            pygame.display.init()
            self._screen = pygame.display.set_mode((size, size))
            pygame.display.set_caption(self.system.env_id)
            self._clock = pygame.time.Clock()
        surface = pygame.Surface((size, size))
        surface.fill((255, 255, 255))
        if all(map(math.isfinite, self._x)):
            self._draw(surface, pygame)
        self._draw_control_bar(surface, pygame)
        if self.render_mode == "human":
            self._screen.blit(surface, (0, 0))
            pygame.event.pump()
            pygame.display.flip()
            self._clock.tick(self.metadata["render_fps"])
            return None
        return np.transpose(np.array(pygame.surfarray.pixels3d(surface)), (1, 0, 2)).copy()

    def close(self):
        if self._screen is not None:
            import pygame

            pygame.display.quit()
            pygame.quit()
            self._screen = None
