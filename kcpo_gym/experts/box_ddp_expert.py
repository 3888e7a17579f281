"""Box-DDP experts: control-limited iLQR on an env's true dynamics.

``BoxDDPExpert(env_id, horizon=10)`` plans with :func:`kcpo_gym.control.box_ddp` (the package's one
Box-DDP, compiled) on the env's own dynamics (generated with their Jacobians from an analytic
env's ``step_fn``; a physics engine's step and finite-difference Jacobians through callbacks) and
its stage cost c(x, u) = ½ Σ wᵢ(xᵢ − gᵢ)² + ½ρ‖u‖², with the state part of c as the terminal cost.
Its tolerance and iteration cap default to the env's (``system.expert_tol``,
``system.expert_max_iter``). ``plan`` solves a batch open-loop; the closed-loop use (receding
horizon, warm-started) is :class:`kcpo_gym.policies.ExpertPolicy`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from kcpo_gym.control import box_ddp
from kcpo_gym.core.validation import check_finite, check_int
from kcpo_gym.envs import system as get_system
from kcpo_gym.envs.system import ControlSystem

#: How the one Box-DDP linearises an analytic env's dynamics (recorded in new files' recipes; the
#: files of the retired torch solver recorded "first-order (autograd)").
LINEARIZATION = ("first-order (Jacobians generated symbolically from the env's step_fn, "
                 "kcpo_gym.envs.compiled)")
#: ... and a physics engine's.
ENGINE_LINEARIZATION = "first-order (the engine's finite differences)"


def _batch(name: str, value: Any, width: int, N: int | None) -> torch.Tensor:
    """value ``[N, width]`` or ``[width]`` (shared) as float64 ``[N, width]``; ``N=None`` takes
    the batch size from value."""
    check_finite(name, value)
    t = torch.as_tensor(value if isinstance(value, torch.Tensor) else np.array(value),
                        dtype=torch.float64)  # a copy: dataset arrays are read-only
    if t.ndim == 1:
        t = t.unsqueeze(0)
    if t.ndim != 2 or t.shape[1] != width or (N is not None and t.shape[0] not in (1, N)):
        want = f"[N, {width}] or [{width}]" if N is None else f"[{N}, {width}] or [{width}]"
        raise ValueError(f"{name} must have shape {want}, got {list(t.shape)}")
    return t if N is None else t.expand(N, width)


class BoxDDPExpert:
    """True-dynamics Box-DDP planner for one env.

    Args:
        env_id: a ``KCPO/*`` id (or short name).
        horizon: planning horizon T.
        tol, max_iter: Box-DDP certificate tolerance and iteration cap (default the env's
            ``expert_tol`` / ``expert_max_iter``).
        decrease_tol: the certificate's bound on one more step's predicted decrease (cost
            units; :func:`kcpo_gym.control.box_ddp`); None: the residual alone certifies.
    """

    name = "BoxDDPExpert"

    def __init__(self, env_id: str, horizon: int = 10, tol: float | None = None,
                 max_iter: int | None = None, decrease_tol: float | None = None):
        self.system: ControlSystem = get_system(env_id)
        self.env_id = self.system.env_id
        self.horizon = check_int("horizon", horizon, minimum=1)
        self.tol = float(self.system.expert_tol if tol is None else tol)
        self.max_iter = check_int("max_iter", self.system.expert_max_iter if max_iter is None
                                  else max_iter, minimum=1)
        self.decrease_tol = None if decrease_tol is None else float(decrease_tol)
        if not self.tol > 0:
            raise ValueError(f"tol must be > 0, got {tol!r}")

    @property
    def parameters(self) -> dict[str, Any]:
        """JSON-serialisable description (stored in dataset metadata)."""
        lin = LINEARIZATION if self.system.differentiable else ENGINE_LINEARIZATION
        params = {"env_id": self.env_id, "horizon": self.horizon, "tol": self.tol,
                  "max_iter": self.max_iter, "linearization": lin,
                  "terminal_cost": "state part of the stage cost",
                  "certificate": "scaled projected-gradient residual <= tol"}
        if self.decrease_tol is not None:  # absent: the files written before it existed
            params["decrease_tol"] = self.decrease_tol
            params["certificate"] += (", and one more full Box-DDP step predicts a decrease "
                                      "<= decrease_tol")
        return params

    def plan(self, x0: Any, u_lower: Any, u_upper: Any, goal: Any = None,
             u_init: Any = None):
        """Open-loop Box-DDP plans for a batch.

        x0: [N, n]; u_lower, u_upper: [N, m], [m] or scalar; goal: [N, n], [n] or None (the
        env's default goal); u_init: [N, T, m] warm start or None.
        Returns the :func:`box_ddp` result (x [N, T+1, n], u [N, T, m], converged [N],
        iterations [N], ...) with ``cost`` [N] replaced by the env's own cost of the plan
        (Σ_{t<T} c(x_t, u_t) + state part of c at x_T, constants included).
        """
        system = self.system
        n, m, T = system.n_state, system.n_ctrl, self.horizon
        x0 = _batch("x0", x0, n, None)
        N = x0.shape[0]
        lo, hi = system.check_box(u_lower, u_upper, shape=(N,), name="u_lower/u_upper")
        lo, hi = torch.from_numpy(lo), torch.from_numpy(hi)
        g = None if goal is None else _batch("goal", goal, n, N)
        C, c = system.quadratic_cost_terms(g)
        c = c.expand(N, n + m) if c.ndim == 1 else c
        if u_init is not None:
            check_finite("u_init", u_init)
            u_init = torch.as_tensor(np.array(u_init) if not isinstance(u_init, torch.Tensor)
                                     else u_init, dtype=torch.float64)
            if u_init.shape not in ((N, T, m), (T, m)):
                raise ValueError(f"u_init must have shape [{N}, {T}, {m}], "
                                 f"got {list(u_init.shape)}")
            u_init = torch.clamp(u_init.expand(N, T, m), lo[:, None], hi[:, None])
        sol = box_ddp(self.env_id, x0, C, c, lo[:, None].expand(N, T, m),
                      hi[:, None].expand(N, T, m), horizon=T, C_final=C[:n, :n],
                      c_final=c[:, :n], u_init=u_init, max_iter=self.max_iter, tol=self.tol,
                      decrease_tol=self.decrease_tol)
        return sol._replace(cost=self.plan_cost(sol.x, sol.u, g))

    def plan_cost(self, x: torch.Tensor, u: torch.Tensor, goal: torch.Tensor | None = None
                  ) -> torch.Tensor:
        """Σ_{t<T} c(x_t, u_t) + ℓ_f(x_T). x: [N, T+1, n], u: [N, T, m], goal [N, n] -> [N]."""
        system = self.system
        g = None if goal is None else goal[:, None]
        stage = system.stage_cost(x[:, :-1], u, g).sum(dim=1)
        return stage + system.final_cost(x[:, -1], goal)
