"""The control-system description shared by env, expert, rollout helper and tests.

Each analytic env module defines its true dynamics once, as a function ``step_fn(xp, x, u)``
written against the array API: ``xp`` is an array namespace (numpy, torch via
``array_api_compat``, or :data:`SCALAR_MATH` for a single system on Python floats), ``x`` is
``[..., n]`` and ``u`` is ``[..., m]``.  Components are read with ``xp.unstack(x, axis=-1)`` and
the result is assembled with ``xp.stack(..., axis=-1)``, so the same code runs

* on torch tensors ``[B, n]`` (differentiable, float32 or float64) for batches and autograd,
* on numpy arrays ``[B, n]``,
* on a tuple of Python floats in the env's ``step()``, where per-call numpy/torch overhead would
  cost more than the arithmetic itself (a single ``step()`` must be as fast as Gymnasium's
  ``Pendulum-v1``).

:class:`ControlSystem` wraps that function with the cost, goal, bounds, initial-state sampler,
feedback law and expert settings of the env.  A system whose dynamics are a physics engine
subclasses it and overrides :meth:`ControlSystem.dynamics`, :meth:`ControlSystem.step_one` and
:meth:`ControlSystem.jacobians` (``differentiable = False``: torch autograd does not reach an
engine, so the expert takes its Jacobians instead).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import array_api_compat
import numpy as np
import torch

from kcpo_gym.core.validation import check_box, check_finite, check_int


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

def _numpy_unstack(x: np.ndarray, axis: int = -1) -> tuple[np.ndarray, ...]:
    return tuple(np.moveaxis(x, axis, 0)) if axis not in (-1, x.ndim - 1) else \
        tuple(x[..., i] for i in range(x.shape[-1]))


def _numpy_stack(xs: Sequence[np.ndarray], axis: int = -1) -> np.ndarray:
    if axis not in (-1, np.ndim(xs[0])):
        return np.stack(xs, axis=axis)
    shape = np.broadcast_shapes(*(np.shape(v) for v in xs))
    # Component-major memory (a Fortran-order [B, n]): each component is one contiguous row,
    # so the next step's unstack reads, and this fill writes, contiguous memory.
    out = np.empty((len(xs),) + shape, dtype=np.result_type(*xs)).T if len(shape) == 1 else \
        np.empty(shape + (len(xs),), dtype=np.result_type(*xs))
    for i, v in enumerate(xs):
        out[..., i] = v
    return out


#: The numpy array namespace with lean ``unstack``/``stack`` (column views and a column fill
#: instead of ``moveaxis`` and a generic stack: a third of a vector-env step at B = 4096).
NUMPY_MATH = SimpleNamespace(
    sin=np.sin, cos=np.cos, atan2=np.arctan2, tanh=np.tanh, exp=np.exp, sqrt=np.sqrt,
    unstack=_numpy_unstack, stack=_numpy_stack,
)

StepFn = Callable[[Any, Any, Any], Any]
Sampler = Callable[[np.random.Generator, int], Any]
#: ``feedback_law(state [B, n], u_lower [B, m], u_upper [B, m], goal [B, n] or None) -> u [B, m]``
#: (numpy float64; the policy layer clips the result into the box).
FeedbackLaw = Callable[[np.ndarray, np.ndarray, np.ndarray, "np.ndarray | None"], np.ndarray]

#: How far (relative) a (cos θ, sin θ) pair of a given state may be off the unit circle.
UNIT_CIRCLE_TOL = 1e-6


def quadratic_stage_cost(xp: Any, x: Any, u: Any, goal: Any, weights: Sequence[float],
                         ctrl_penalty: float) -> Any:
    """c(x, u) = ½ Σᵢ wᵢ (xᵢ − goalᵢ)² + ½ ρ ‖u‖², for any namespace of :mod:`system`.

    x: [..., n], u: [..., m], goal: [..., n] (broadcast against x) or a sequence of n numbers
    -> [...]. Terms that are exact no-ops (a zero goal component, a unit weight) are skipped.
    """
    xs, us = xp.unstack(x, axis=-1), xp.unstack(u, axis=-1)
    gs = goal if isinstance(goal, (tuple, list)) else xp.unstack(goal, axis=-1)
    state_part = 0.0
    for xi, gi, wi in zip(xs, gs, weights):
        if wi:
            d = xi if isinstance(gi, float) and gi == 0.0 else xi - gi
            state_part = state_part + (d * d if wi == 1.0 else wi * (d * d))
    ctrl_part = 0.0
    for ui in us:
        ctrl_part = ctrl_part + ui * ui
    return 0.5 * state_part + (0.5 * ctrl_penalty) * ctrl_part


@dataclass(frozen=True, eq=False)
class ControlSystem:
    """A discrete-time controlled system with a quadratic stage cost and box control bounds.

    Attributes:
        env_id, short_name: the Gymnasium id (``"KCPO/Pendulum-v0"``) and the dataset-id prefix
            (``"pendulum"``).
        n_state, n_ctrl, dt, max_episode_steps: dimensions, time step, episode length.
        goal, weights, ctrl_penalty: the cost c(x, u) = ½ Σ wᵢ (xᵢ − goalᵢ)² + ½ρ‖u‖²
            (``goal``/``weights`` as torch float64 ``[n]``).
        bounds_in_dist, bounds_ood: the default boxes ``(lo [m], hi [m])`` (numpy float64).
        goal_conditioned: goals are drawn per episode (and observed).
        unit_pairs: index pairs ``(i, j)`` of state components that are (cos θ, sin θ) of an
            angle; a given state must have them on the unit circle.
        feedback_law: the env's hand-designed controller (see :data:`FeedbackLaw`).
        expert_tol, expert_max_iter: the Box-DDP expert's default stopping tolerance (its
            certificate, see :func:`kcpo_gym.control.box_ddp`) and iteration cap for this env.
        mpc_horizon: the horizon of the long-horizon Box-DDP MPC, one of the leaderboard's
            closed-loop reference controllers (None: not run, e.g. on a physics engine, where
            one closed-loop step of it takes a minute).
        success_cost: an episode succeeds when the state part of the cost at its final state,
            ½ Σ wᵢ (xᵢ − goalᵢ)², is at most this.
        twin_of: the env id whose engine twin this system is (the same state, control,
            parameters, cost and boxes in another simulator: a policy of either env may act in
            the other, see :func:`kcpo_gym.envs.twins`), or None. Equal dimensions alone do not
            make a twin.
        differentiable: :meth:`dynamics` supports torch autograd (analytic systems); otherwise
            :meth:`jacobians` gives the linearisation.
    """

    env_id: str
    short_name: str
    n_state: int
    n_ctrl: int
    dt: float
    max_episode_steps: int
    state_labels: tuple[str, ...]
    ctrl_labels: tuple[str, ...]
    step_fn: StepFn | None = field(repr=False)
    goal_values: tuple[float, ...] = field(repr=False)
    weight_values: tuple[float, ...] = field(repr=False)
    ctrl_penalty: float = 0.0
    bounds_in_dist_values: tuple[float, float] = (-1.0, 1.0)
    bounds_ood_values: tuple[float, float] = (-0.5, 0.5)
    sampler: Sampler = field(default=None, repr=False)  # type: ignore[assignment]
    goal_conditioned: bool = False
    unit_pairs: tuple[tuple[int, int], ...] = ()
    feedback_law: FeedbackLaw = field(default=None, repr=False)  # type: ignore[assignment]
    expert_tol: float = 1e-3
    expert_max_iter: int = 500
    mpc_horizon: int | None = 40
    success_cost: float = 0.05
    twin_of: str | None = None

    differentiable = True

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
        """Validate ``x [..., n]``, ``u [..., m]``; return their array namespace."""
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
        if isinstance(x, np.ndarray):
            return NUMPY_MATH
        return array_api_compat.array_namespace(x, u)

    def dynamics(self, x: Any, u: Any) -> Any:
        """x' = f(x, u). x: [B, n], u: [B, m] (numpy or torch, same kind) -> [B, n], same kind.

        Differentiable on torch tensors; float32 and float64 supported.
        """
        xp = self._check_xu(x, u)
        return self.step_fn(xp, x, u)

    def step_one(self, x: tuple[float, ...], u: Sequence[float]) -> tuple[float, ...]:
        """One step of one system on Python floats (what ``env.step`` calls): x [n], u [m]."""
        return self.step_fn(SCALAR_MATH, x, u)

    def jacobians(self, x: Any, u: Any) -> tuple[Any, Any]:
        """``(A [B, n, n], B [B, n, m])``, the Jacobians of :meth:`dynamics` at ``x [B, n]``,
        ``u [B, m]`` (same kind as the input). Analytic systems: torch autograd."""
        as_numpy = isinstance(x, np.ndarray)
        xt = torch.as_tensor(x, dtype=torch.float64)
        ut = torch.as_tensor(u, dtype=torch.float64)
        self._check_xu(xt, ut)
        Ja, Jb = torch.func.vmap(torch.func.jacrev(
            lambda a, b: self.dynamics(a[None], b[None])[0], argnums=(0, 1)))(xt, ut)
        return (Ja.numpy(), Jb.numpy()) if as_numpy else (Ja, Jb)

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

    # -- states --------------------------------------------------------------------------------
    def check_state(self, x: Any, name: str = "state") -> np.ndarray:
        """Validate a user-given state ``[n]`` or batch ``[B, n]`` in this system's representation
        (finite; (cos θ, sin θ) pairs on the unit circle within :data:`UNIT_CIRCLE_TOL`).
        Returns it as float64 numpy; ``ValueError`` naming ``name`` otherwise."""
        check_finite(f"{self.env_id}: {name}", x)
        a = np.array(x, dtype=np.float64) if not hasattr(x, "detach") else \
            x.detach().cpu().double().numpy()
        if a.ndim not in (1, 2) or a.shape[-1] != self.n_state:
            raise ValueError(f"{self.env_id}: {name} must have shape [{self.n_state}] or "
                             f"[B, {self.n_state}], got {list(a.shape)}")
        for i, j in self.unit_pairs:
            r = np.hypot(a[..., i], a[..., j])
            if not (np.abs(r - 1.0) <= UNIT_CIRCLE_TOL).all():
                bad = float(np.ravel(r)[np.argmax(np.ravel(np.abs(r - 1.0)))])
                raise ValueError(
                    f"{self.env_id}: {name}: ({self.state_labels[i]}, {self.state_labels[j]}) "
                    f"must lie on the unit circle (radius 1 within {UNIT_CIRCLE_TOL:g}), got "
                    f"radius {bad:.9g}")
        return a

    def sample_initial_states(self, n: int, generator: np.random.Generator | int | None = None):
        """Draw n initial states, numpy float64 [n, n_state] (Reacher: (states, goals [n, n])).

        generator: a numpy Generator, an int seed, or None (fresh entropy).
        """
        n = check_int("n", n, minimum=0)
        if not isinstance(generator, np.random.Generator):
            generator = np.random.default_rng(generator)
        return self.sampler(generator, n)

    def check_box(self, lo: Any, hi: Any, shape: tuple[int, ...] | None = None,
                  name: str = "u_bounds") -> tuple[np.ndarray, np.ndarray]:
        """:func:`kcpo_gym.core.validation.check_box` for this system's ``m``, naming the env."""
        return check_box(lo, hi, self.n_ctrl, shape=shape, name=name, where=self.env_id)
