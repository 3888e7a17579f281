"""Box-DDP experts: control-limited iLQR MPC on an env's true dynamics (SPEC §4).

``BoxDDPExpert(env_id, horizon=10)`` plans with :func:`kcpo_gym.control.box_ddp` on the env's own
``step_fn`` (linearized by autograd) and its stage cost c(x, u) = ½ Σ wᵢ(xᵢ − gᵢ)² + ½ρ‖u‖², with
the state part of c as the terminal cost. ``plan`` solves a batch open-loop; ``act`` is the
closed-loop use (receding horizon: the first control of a plan, replanned every step and
warm-started from the previous plan shifted by one step).
"""

from __future__ import annotations

from typing import Any

import array_api_compat.torch as xp_torch
import numpy as np
import torch

from kcpo_gym.control import box_ddp
from kcpo_gym.envs import system as get_system
from kcpo_gym.envs.system import ControlSystem

#: Per-env solver defaults. Paper code: tol 1e-3 pendulum and reacher, 1e-4 cart-pole. It gives
#: none for the differential drive; we use 1e-4 there, since at 1e-3 plans stop up to 14 (of a
#: ±100 box) away from the converged controls (1e-4: 0.2; relative cost gap 1e-6).
EXPERT_DEFAULTS: dict[str, dict[str, float | int]] = {
    "KCPO/Pendulum-v0": {"tol": 1e-3, "max_iter": 500},
    "KCPO/CartpoleSwingUp-v0": {"tol": 1e-4, "max_iter": 500},
    "KCPO/Reacher-v0": {"tol": 1e-3, "max_iter": 500},
    "KCPO/DifferentialDrive-v0": {"tol": 1e-4, "max_iter": 500},
}


def _as_batch(name: str, value: Any, shape_tail: tuple[int, ...], N: int | None,
              scalar_ok: bool = False) -> torch.Tensor:
    """value as float64 [N, *shape_tail]: [*shape_tail] (and, if scalar_ok, a scalar) is shared
    by the batch; N=None takes the batch size from value."""
    t = torch.as_tensor(np.asarray(value, dtype=np.float64) if not isinstance(value, torch.Tensor)
                        else value, dtype=torch.float64)
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or inf")
    if scalar_ok and t.ndim == 0:
        t = t.expand(shape_tail)
    if t.ndim == len(shape_tail):
        t = t.unsqueeze(0)
    if tuple(t.shape[1:]) != shape_tail:
        raise ValueError(f"{name} must have shape [N, {', '.join(map(str, shape_tail))}], "
                         f"got {tuple(t.shape)}")
    if N is not None and t.shape[0] not in (1, N):
        raise ValueError(f"{name} has batch size {t.shape[0]}, expected {N}")
    return t if N is None else t.expand(N, *shape_tail)


class BoxDDPExpert:
    """True-dynamics Box-DDP MPC expert for one env.

    Args:
        env_id: a ``KCPO/*`` id (or short name).
        horizon: planning horizon T.
        tol, max_iter: Box-DDP stopping tolerance and iteration cap (per-env defaults).
    """

    name = "BoxDDPExpert"

    def __init__(self, env_id: str, horizon: int = 10, tol: float | None = None,
                 max_iter: int | None = None):
        self.system: ControlSystem = get_system(env_id)
        self.env_id = self.system.env_id
        if not isinstance(horizon, int) or isinstance(horizon, bool) or horizon < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon!r}")
        defaults = EXPERT_DEFAULTS[self.env_id]
        self.horizon = horizon
        self.tol = float(defaults["tol"] if tol is None else tol)
        self.max_iter = int(defaults["max_iter"] if max_iter is None else max_iter)
        if not (self.tol > 0) or self.max_iter < 1:
            raise ValueError(f"tol must be > 0 and max_iter >= 1, got {tol!r}, {max_iter!r}")
        self._warm: torch.Tensor | None = None

    @property
    def parameters(self) -> dict[str, Any]:
        """JSON-serialisable description (stored in dataset metadata)."""
        return {"env_id": self.env_id, "horizon": self.horizon, "tol": self.tol,
                "max_iter": self.max_iter, "linearization": "first-order (autograd)",
                "terminal_cost": "state part of the stage cost"}

    def _dynamics(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.system.step_fn(xp_torch, x, u)

    def plan(self, x0: Any, u_lower: Any, u_upper: Any, goal: Any = None,
             u_init: Any = None):
        """Open-loop Box-DDP plans for a batch.

        x0: [N, n]; u_lower, u_upper: [N, m], [m] or scalar; goal: [N, n], [n] or None (the
        env's default goal); u_init: [N, T, m] warm start or None.
        Returns the :func:`box_ddp` result (x [N, T+1, n], u [N, T, m], converged [N],
        iterations [N], ...) with ``cost`` [N] replaced by the env's own cost of the plan
        (Σ_{t<T} c(x_t, u_t) + state part of c at x_T, constants included).
        """
        sys = self.system
        n, m, T = sys.n_state, sys.n_ctrl, self.horizon
        x0 = _as_batch("x0", x0, (n,), None)
        N = x0.shape[0]
        lo = _as_batch("u_lower", u_lower, (m,), N, scalar_ok=True)
        hi = _as_batch("u_upper", u_upper, (m,), N, scalar_ok=True)
        if not bool((lo < hi).all()):
            raise ValueError("u_lower must be < u_upper elementwise")
        g = None if goal is None else _as_batch("goal", goal, (n,), N)
        C, c = sys.quadratic_cost_terms(g)
        c = c.expand(N, n + m) if c.ndim == 1 else c
        if u_init is not None:
            u_init = _as_batch("u_init", u_init, (T, m), N)
            u_init = torch.clamp(u_init, lo[:, None], hi[:, None])
        sol = box_ddp(self._dynamics, x0, C, c, lo[:, None].expand(N, T, m),
                      hi[:, None].expand(N, T, m), horizon=T, C_final=C[:n, :n],
                      c_final=c[:, :n], u_init=u_init, max_iter=self.max_iter, tol=self.tol)
        return sol._replace(cost=self.plan_cost(sol.x, sol.u, g))

    def plan_cost(self, x: torch.Tensor, u: torch.Tensor, goal: torch.Tensor | None = None
                  ) -> torch.Tensor:
        """Σ_{t<T} c(x_t, u_t) + ℓ_f(x_T). x: [N, T+1, n], u: [N, T, m], goal [N, n] -> [N]."""
        sys = self.system
        g = None if goal is None else goal[:, None]
        stage = sys.stage_cost(x[:, :-1], u, g).sum(dim=1)
        return stage + sys.final_cost(x[:, -1], goal)

    # -- closed loop ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start (call at the start of an episode)."""
        self._warm = None

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        """First control of a fresh plan from the observed state; float32 [m] or [B, m].

        obs: the env's Dict observation (``state``, ``u_lower``, ``u_upper``, ``goal``), single or
        batched (a vector env). Warm-started from the previous plan shifted by one step.
        """
        if not isinstance(obs, dict) or "state" not in obs:
            raise TypeError("obs must be the env's Dict observation (use flatten=False)")
        state = np.asarray(obs["state"], dtype=np.float64)
        single = state.ndim == 1
        def batch(a: Any) -> np.ndarray | None:
            return None if a is None else np.atleast_2d(np.asarray(a, np.float64))

        x0, lo, hi = batch(state), batch(obs["u_lower"]), batch(obs["u_upper"])
        goal = batch(obs.get("goal"))
        warm = self._warm
        if warm is not None and warm.shape[0] == x0.shape[0]:
            warm = torch.cat([warm[:, 1:], warm[:, -1:]], dim=1)
        else:
            warm = None
        sol = self.plan(x0, lo, hi, goal, u_init=warm)
        self._warm = sol.u.detach()
        u = sol.u[:, 0].detach().numpy().astype(np.float32)
        # float32 rounding must not push the action outside the box the env enforces
        u = np.minimum(np.maximum(u, lo.astype(np.float32)), hi.astype(np.float32))
        return u[0] if single else u
