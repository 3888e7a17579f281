"""KCPO: Koopman Constrained Policy Optimization."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from kcpo_gym.control import box_lq
from kcpo_gym.policies.base import Policy
from kcpo_gym.policies.defaults import default_latent_dim
from kcpo_gym.policies.networks import AutoencoderLoss, KoopmanModel

__all__ = ["KCPOPolicy", "PlanDiagnostics"]

class PlanDiagnostics(NamedTuple):
    """The solver's report on the latest plan (detached)."""

    converged: Tensor  #: [B] bool, the box-LQ solution is certified
    kkt_residual: Tensor  #: [B] scaled KKT residual
    active: Tensor  #: [B, T, m] bool, controls on a bound


class KCPOPolicy(AutoencoderLoss, Policy):
    """KCPO: a Koopman autoencoder whose latent linear-quadratic problem is solved exactly,
    inside the box, by the differentiable box-LQ layer.

    ## Plan
    The encoder lifts the initial state to ``z₀ = enc(x_init)``; auxiliary nets read ``x_init``
    and give the latent dynamics ``A`` (block-diagonal scaled rotations), ``B`` and the stage cost
    ``C = L Lᵀ`` (+ a floor on the control block), ``c`` (see
    :class:`~kcpo_gym.policies.networks.KoopmanModel`). The plan is the exact optimum
    ``u* = box_lq(z₀, A, B, C, c, u_lower, u_upper)`` of that convex QP, so the box holds by
    construction, for any box given at call time. With ``terminal_cost`` the final latent state
    is charged the state part of the stage cost (``C[:z, :z]``, ``c[:z]``), as the experts charge
    theirs. The layer computes in float64 inside; plans come back in the networks' float32.

    ## Loss
    ``MSE(u*, u_expert) + MSE(dec(enc(x_t)), x_t)`` over the expert plan's states ``t = 0..T``;
    gradients reach the auxiliary nets and the encoder through the layer's implicit
    differentiation. A batch element the layer could not certify gets zero gradient (see
    :func:`kcpo_gym.control.box_lq`); :attr:`last_diagnostics` reports it.

    ## Arguments
    * ``env_id``, ``horizon`` (T, default 10).
    * ``latent_dim``: z (default per env: pendulum 2, cartpole-swingup 8, reacher 4,
      differential-drive 4).
    * ``hidden_dim`` (80): encoder/decoder width; ``aux_hidden_dim`` (170): auxiliary nets'.
    * ``cost_floor`` (1e-4): added to the control block of ``C``.
    * ``terminal_cost`` (True): charge ``x_T`` the state part of the stage cost.
    * ``max_log_growth`` (0.5): bound κ on the latent blocks' log-growth per step,
      ``r = exp(κ tanh(a dt / κ))`` (the paper's code: ``exp(a dt)``, unbounded; bounded, a
      network queried far from its data cannot produce a problem beyond float64).

    Goal-conditioned envs (Reacher): every net reads (state, goal) and the autoencoder
    reconstructs both.

    ## Version History
    * v0: initial release (architecture of the paper's code; latent C formed in float64; the
      block growth bounded by ``max_log_growth``).

    Example::

        >>> import torch
        >>> from kcpo_gym import policies
        >>> p = policies.make("kcpo", "pendulum", horizon=10)
        >>> x = torch.tensor([[1.0, 0.0, 0.5]])
        >>> u = p.plan(x, torch.tensor([[-0.3]]), torch.tensor([[0.2]]))
        >>> bool(((u >= -0.3) & (u <= 0.2)).all()), tuple(u.shape)
        (True, (1, 10, 1))
    """

    name = "kcpo"

    def __init__(self, env_id: str, horizon: int = 10, latent_dim: int | None = None,
                 hidden_dim: int = 80, aux_hidden_dim: int = 170, cost_floor: float = 1e-4,
                 terminal_cost: bool = True, max_log_growth: float = 0.5):
        super().__init__(env_id, horizon)
        z = default_latent_dim("kcpo", self.system) if latent_dim is None else int(latent_dim)
        self.model = KoopmanModel(self.input_dim, self.n_ctrl, z, self.system.dt,
                                  hidden_dim=hidden_dim, aux_hidden_dim=aux_hidden_dim,
                                  cost_floor=cost_floor,
                                  max_log_growth=max_log_growth)
        self.terminal_cost = bool(terminal_cost)
        self._config = {"latent_dim": z, "hidden_dim": int(hidden_dim),
                        "aux_hidden_dim": int(aux_hidden_dim), "cost_floor": float(cost_floor),
                        "max_log_growth": float(max_log_growth),
                        "terminal_cost": self.terminal_cost}
        self.last_diagnostics: PlanDiagnostics | None = None

    def _plan(self, x_init, u_lower, u_upper, goal):
        features = self.network_input(x_init, goal)
        # C = L Lᵀ + floor in float64: a float32 product is positive semidefinite only to its
        # round-off (~1e-7 |C|), which the condensed Hessian amplifies by |A^t B|² until it is
        # no longer positive definite (seen on barely trained networks).
        p = self.model.problem(features, cost_dtype=torch.float64)
        z = self.model.latent_dim
        final = {"C_final": p.C[:, :z, :z], "c_final": p.c[:, :z]} if self.terminal_cost else {}
        sol = box_lq(p.z0, p.A, p.B, p.C, p.c, u_lower, u_upper, horizon=self.horizon, **final)
        self.last_diagnostics = PlanDiagnostics(sol.converged, sol.kkt_residual.detach(),
                                                sol.active)
        # (C is float64, so the layer answers in float64; rounding to the networks' dtype
        # stays inside the box, whose bounds are values of that dtype)
        return sol.u.to(self.dtype)

