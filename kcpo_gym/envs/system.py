"""The control-system description shared by env, expert, rollout helper and tests.

Each env module defines its true dynamics once, as a function ``step_fn(xp, x, u)`` written against
the array API: ``xp`` is an array namespace (numpy, torch via ``array_api_compat``, or
:data:`SCALAR_MATH` for a single system on Python floats), ``x`` is ``[..., n]`` and ``u`` is
``[..., m]``.  Components are read with ``xp.unstack(x, axis=-1)`` and the result is assembled with
``xp.stack(..., axis=-1)``, so the same code runs

* on torch tensors ``[B, n]`` (differentiable, float32 or float64) for batches and autograd,
* on numpy arrays ``[B, n]``,
* on a tuple of Python floats in the env's ``step()``, where per-call numpy/torch overhead would
  cost more than the arithmetic itself (a single ``step()`` must be as fast as Gymnasium's
  ``Pendulum-v1``).

:class:`ControlSystem` wraps that function with the cost, goal, bounds and initial-state sampler.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, NamedTuple

import array_api_compat
import numpy as np
import torch


def _identity_unstack(x: Sequence[float], axis: int = -1) -> Sequence[float]:
    return x


def _tuple_stack(xs: Sequence[float], axis: int = -1) -> tuple[float, ...]:
    return tuple(xs)


def _ieee(fn: Callable[[float], float]) -> Callable[[float], float]:
    """A :mod:`math` function that returns NaN/inf like numpy instead of raising."""

    def wrapped(v: float) -> float:
        try:
            return fn(v)
        except ValueError:
            return math.nan
        except OverflowError:
            return math.inf

    wrapped.__name__ = fn.__name__
    return wrapped


#: Array namespace over a tuple of Python floats (one system, no batch). Like numpy, it yields
#: NaN/inf for a diverging state rather than raising.
SCALAR_MATH = SimpleNamespace(
    sin=_ieee(math.sin), cos=_ieee(math.cos), atan2=math.atan2, tanh=math.tanh,
    exp=_ieee(math.exp), sqrt=_ieee(math.sqrt),
    unstack=_identity_unstack, stack=_tuple_stack,
)

StepFn = Callable[[Any, Any, Any], Any]
Sampler = Callable[[np.random.Generator, int], Any]


def quadratic_stage_cost(xp: Any, x: Any, u: Any, goal: Any, weights: Sequence[float],
                         ctrl_penalty: float) -> Any:
    """c(x, u) = ½ Σᵢ wᵢ (xᵢ − goalᵢ)² + ½ ρ ‖u‖², for any namespace of :mod:`system`.

    x: [..., n], u: [..., m], goal: [..., n] (broadcast against x) -> [...].
    """
    xs, gs, us = xp.unstack(x, axis=-1), xp.unstack(goal, axis=-1), xp.unstack(u, axis=-1)
    state_part = 0.0
    for xi, gi, wi in zip(xs, gs, weights):
        if wi:
            d = xi - gi
            state_part = state_part + wi * (d * d)
    ctrl_part = 0.0
    for ui in us:
        ctrl_part = ctrl_part + ui * ui
    return 0.5 * state_part + (0.5 * ctrl_penalty) * ctrl_part


class RolloutResult(NamedTuple):
    """Batched closed-loop rollout. B systems, S steps."""

    x: torch.Tensor  #: [B, S+1, n] visited states (x[:, 0] = x0)
    u: torch.Tensor  #: [B, S, m] controls applied (after clipping into the box)
    cost: torch.Tensor  #: [B, S] stage cost c(x_t, u_t)
    violation: torch.Tensor  #: [B, S] L∞ distance of the requested control outside the box
    total_cost: torch.Tensor  #: [B] sum of stage costs (non-finite where diverged)
    diverged: torch.Tensor  #: [B] bool, state became non-finite


def _check_finite_array(name: str, a: Any) -> None:
    if isinstance(a, torch.Tensor):
        ok = bool(torch.isfinite(a).all())
    else:
        ok = bool(np.isfinite(a).all())
    if not ok:
        raise ValueError(f"{name} contains NaN or inf")


@dataclass(frozen=True, eq=False)
class ControlSystem:
    """A discrete-time controlled system with a quadratic stage cost and box control bounds.

    Attributes mirror SPEC §2: ``n_state``, ``n_ctrl``, ``dt``, ``max_episode_steps``, ``goal``,
    ``weights`` (torch float64 ``[n]``), ``ctrl_penalty``, ``bounds_in_dist``/``bounds_ood``
    (``(lo [m], hi [m])`` numpy arrays).
    """

    env_id: str
    short_name: str
    n_state: int
    n_ctrl: int
    dt: float
    max_episode_steps: int
    state_labels: tuple[str, ...]
    ctrl_labels: tuple[str, ...]
    step_fn: StepFn = field(repr=False)
    goal_values: tuple[float, ...] = field(repr=False)
    weight_values: tuple[float, ...] = field(repr=False)
    ctrl_penalty: float = 0.0
    bounds_in_dist_values: tuple[float, float] = (-1.0, 1.0)
    bounds_ood_values: tuple[float, float] = (-0.5, 0.5)
    sampler: Sampler = field(default=None, repr=False)  # type: ignore[assignment]
    goal_conditioned: bool = False

    # -- constants as arrays -------------------------------------------------------------------
    @property
    def goal(self) -> torch.Tensor:
        """Default goal state, torch float64 [n] (Reacher: zeros; its goals are sampled)."""
        return torch.tensor(self.goal_values, dtype=torch.float64)

    @property
    def weights(self) -> torch.Tensor:
        """State weights w, torch float64 [n]."""
        return torch.tensor(self.weight_values, dtype=torch.float64)

    def _box(self, values: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = values
        m = self.n_ctrl
        return np.full(m, lo, dtype=np.float64), np.full(m, hi, dtype=np.float64)

    @property
    def bounds_in_dist(self) -> tuple[np.ndarray, np.ndarray]:
        """In-distribution box (lo [m], hi [m]), float64."""
        return self._box(self.bounds_in_dist_values)

    @property
    def bounds_ood(self) -> tuple[np.ndarray, np.ndarray]:
        """Out-of-distribution box (lo [m], hi [m]), float64."""
        return self._box(self.bounds_ood_values)

    # -- the one definition, exposed -----------------------------------------------------------
    def _check_xu(self, x: Any, u: Any) -> Any:
        for name, a, k in (("x", x, self.n_state), ("u", u, self.n_ctrl)):
            if not (isinstance(a, (np.ndarray, torch.Tensor))):
                raise TypeError(f"{self.env_id}: {name} must be a numpy array or torch tensor, "
                                f"got {type(a).__name__}")
            floating = a.is_floating_point() if isinstance(a, torch.Tensor) else \
                np.issubdtype(a.dtype, np.floating)
            if not floating:
                raise TypeError(f"{self.env_id}: {name} must have a floating dtype, got {a.dtype}")
            if a.ndim < 1 or a.shape[-1] != k:
                raise ValueError(f"{self.env_id}: {name} must have shape [B, {k}], "
                                 f"got {tuple(a.shape)}")
        if isinstance(x, torch.Tensor) != isinstance(u, torch.Tensor):
            raise TypeError(f"{self.env_id}: x and u must both be numpy or both torch")
        if tuple(x.shape[:-1]) != tuple(u.shape[:-1]):
            raise ValueError(f"{self.env_id}: batch shapes of x {tuple(x.shape)} and "
                             f"u {tuple(u.shape)} differ")
        return array_api_compat.array_namespace(x, u)

    def dynamics(self, x: Any, u: Any) -> Any:
        """x' = f(x, u). x: [B, n], u: [B, m] (numpy or torch, same kind) -> [B, n], same kind.

        Differentiable on torch tensors; float32 and float64 supported.
        """
        xp = self._check_xu(x, u)
        return self.step_fn(xp, x, u)

    def _goal_like(self, x: Any, goal: Any) -> Any:
        if goal is None:
            goal = self.goal_values
        if isinstance(x, torch.Tensor):
            return torch.as_tensor(goal, dtype=x.dtype, device=x.device)
        return np.asarray(goal, dtype=x.dtype)

    def stage_cost(self, x: Any, u: Any, goal: Any = None) -> Any:
        """c(x, u) = ½ Σ wᵢ (xᵢ − goalᵢ)² + ½ ρ ‖u‖².

        x: [B, n], u: [B, m], goal: [B, n], [n] or None (the default goal) -> [B].
        """
        xp = self._check_xu(x, u)
        g = self._goal_like(x, goal)
        if g.shape[-1] != self.n_state:
            raise ValueError(f"{self.env_id}: goal must have shape [B, {self.n_state}] or "
                             f"[{self.n_state}], got {tuple(g.shape)}")
        return quadratic_stage_cost(xp, x, u, g, self.weight_values, self.ctrl_penalty)

    def final_cost(self, x: Any, goal: Any = None) -> Any:
        """State part of the stage cost, the horizon's terminal cost ℓ_f. x: [B, n] -> [B]."""
        xp = array_api_compat.array_namespace(x)
        g = self._goal_like(x, goal)
        return quadratic_stage_cost(xp, x, x[..., :0], g, self.weight_values, 0.0)

    def quadratic_cost_terms(self, goal: Any = None, dtype: torch.dtype = torch.float64,
                             ) -> tuple[torch.Tensor, torch.Tensor]:
        """The stage cost as ½ τᵀCτ + cᵀτ (+ const), τ = (x, u), for the solvers.

        goal: [B, n] or [n] or None. Returns C [n+m, n+m] and c [..., n+m] (torch).
        """
        m = self.n_ctrl
        diag = torch.tensor(list(self.weight_values) + [self.ctrl_penalty] * m, dtype=dtype)
        C = torch.diag(diag)
        g = torch.as_tensor(self.goal_values if goal is None else goal, dtype=dtype)
        w = torch.tensor(self.weight_values, dtype=dtype)
        c_x = -w * g
        c = torch.cat([c_x, torch.zeros(*c_x.shape[:-1], m, dtype=dtype)], dim=-1)
        return C, c

    # -- initial states ------------------------------------------------------------------------
    def sample_initial_states(self, n: int, generator: np.random.Generator | int | None = None):
        """Draw n initial states, numpy float64 [n, n_state] (Reacher: (states, goals [n, n])).

        generator: a numpy Generator, an int seed, or None (fresh entropy).
        """
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 0:
            raise ValueError(f"n must be a non-negative int, got {n!r}")
        if not isinstance(generator, np.random.Generator):
            generator = np.random.default_rng(generator)
        return self.sampler(generator, int(n))

    # -- batched rollout -----------------------------------------------------------------------
    def rollout(self, policy_fn: Callable[[dict[str, torch.Tensor]], torch.Tensor], x0: Any,
                bounds: tuple[Any, Any] | None = None, steps: int | None = None,
                goal: Any = None, dtype: torch.dtype | None = None) -> RolloutResult:
        """Step B systems at once in torch with per-element bounds; no Python loop over B.

        policy_fn(obs) -> u [B, m], where obs holds torch tensors like the env's observation:
        ``state`` [B, n], ``u_lower``/``u_upper`` [B, m] (and ``goal`` [B, n] if goal-conditioned).
        x0: [B, n]. bounds: (lo, hi), each scalar, [m] or [B, m]; default the in-dist box.
        steps: default ``max_episode_steps``. Controls are clipped into the box (like the env's
        ``constraint_mode="clip"``); ``violation`` reports how far outside the request was.
        """
        x = torch.as_tensor(x0)
        if dtype is not None:
            x = x.to(dtype)
        elif not x.is_floating_point():
            x = x.to(torch.float64)
        if x.ndim != 2 or x.shape[1] != self.n_state:
            raise ValueError(f"{self.env_id}: x0 must have shape [B, {self.n_state}], "
                             f"got {tuple(x.shape)}")
        _check_finite_array("x0", x)
        B = x.shape[0]
        steps = self.max_episode_steps if steps is None else steps
        if not isinstance(steps, int) or steps < 0:
            raise ValueError(f"steps must be a non-negative int, got {steps!r}")
        lo, hi = self.bounds_in_dist if bounds is None else bounds
        lo = torch.as_tensor(lo, dtype=x.dtype).expand(B, self.n_ctrl).clone()
        hi = torch.as_tensor(hi, dtype=x.dtype).expand(B, self.n_ctrl).clone()
        _check_finite_array("bounds", torch.stack([lo, hi]))
        if not bool((lo < hi).all()):
            raise ValueError(f"{self.env_id}: bounds need lo < hi elementwise")
        g = self._goal_like(x, goal).expand(B, self.n_state)
        obs = {"state": x, "u_lower": lo, "u_upper": hi}
        if self.goal_conditioned:
            obs["goal"] = g
        xp = array_api_compat.array_namespace(x)
        xs, us, requests = [x], [], []
        for _ in range(steps):  # the recursion; everything else is vectorised over (B, t)
            obs["state"] = x
            u_req = torch.as_tensor(policy_fn(obs), dtype=x.dtype)
            if u_req.shape != (B, self.n_ctrl):
                raise ValueError(f"policy_fn must return [B, {self.n_ctrl}], got "
                                 f"{tuple(u_req.shape)}")
            u = torch.clamp(u_req, lo, hi)
            x = self.step_fn(xp, x, u)
            xs.append(x)
            us.append(u)
            requests.append(u_req)
        X = torch.stack(xs, dim=1)
        if not us:
            empty = x.new_zeros(B, 0)
            return RolloutResult(X, x.new_zeros(B, 0, self.n_ctrl), empty, empty,
                                 x.new_zeros(B), ~torch.isfinite(x).all(dim=1))
        U = torch.stack(us, dim=1)
        viol = (torch.stack(requests, dim=1) - U).abs().amax(dim=2)
        cost = quadratic_stage_cost(xp, X[:, :-1], U, g[:, None], self.weight_values,
                                    self.ctrl_penalty)
        diverged = ~torch.isfinite(X).all(dim=2).all(dim=1)
        return RolloutResult(X, U, cost, viol, cost.sum(dim=1), diverged)
