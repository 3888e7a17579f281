"""RiccatiNet: KCPO's Koopman autoencoder with an unconstrained LQR solve and a tanh squash."""

from __future__ import annotations

import torch
from torch import Tensor

from kcpo_gym.policies.base import Policy, squash_into_box
from kcpo_gym.policies.defaults import default_latent_dim
from kcpo_gym.policies.networks import AutoencoderLoss, KoopmanModel

__all__ = ["RiccatiNetPolicy", "finite_horizon_lqr"]

def finite_horizon_lqr(z0: Tensor, A: Tensor, B: Tensor, C: Tensor, c: Tensor, horizon: int,
                       C_final: Tensor | None = None, c_final: Tensor | None = None) -> Tensor:
    """The unconstrained optimum of a time-invariant LQ problem by the Riccati recursion.

    ``min Σ_{t<T} ½ τ_tᵀ C τ_t + cᵀ τ_t + ½ z_Tᵀ C_f z_T + c_fᵀ z_T``, ``τ_t = (z_t, u_t)``,
    ``z_{t+1} = A z_t + B u_t``. z0: ``[N, z]``, A: ``[N, z, z]``, B: ``[N, z, m]``, C:
    ``[N, z+m, z+m]`` (symmetric, control block positive definite), c: ``[N, z+m]``, C_final
    ``[N, z, z]``, c_final ``[N, z]`` (default 0). Returns ``u [N, T, m]``; differentiable
    (plain autograd through the ``T`` steps).

    Backward over t with the value function ``½ zᵀP z + pᵀz`` and ``F = [A B]``:
    ``Q = C + FᵀPF``, ``q = c + Fᵀp``, gains ``[K k] = −Q_uu⁻¹ [Q_ux q_u]``,
    ``[P p] = [Q_xx q_x] + Q_xu [K k]``; then ``u_t = K_t z_t + k_t`` forward.
    """
    N, z = z0.shape
    F = torch.cat([A, B], -1)  # [N, z, z+m]
    Ft = F.transpose(-1, -2)
    P = torch.zeros_like(A) if C_final is None else C_final
    p = torch.zeros_like(z0).unsqueeze(-1) if c_final is None else c_final.unsqueeze(-1)
    c = c.unsqueeze(-1)
    gains = []
    for _ in range(horizon):
        G = Ft @ torch.cat([P @ F, p], -1)  # [FᵀPF | Fᵀp]
        Q, q = C + G[..., :-1], c + G[..., -1:]
        Qux, Quu = Q[:, z:, :z], Q[:, z:, z:]
        chol = torch.linalg.cholesky(0.5 * (Quu + Quu.transpose(-1, -2)))
        gain = -torch.cholesky_solve(torch.cat([Qux, q[:, z:]], -1), chol)  # [K | k]
        gains.append(gain)
        value = torch.cat([Q[:, :z, :z], q[:, :z]], -1) + Qux.transpose(-1, -2) @ gain
        P, p = value[..., :z], value[..., z:]
        P = 0.5 * (P + P.transpose(-1, -2))
    us, state = [], z0.unsqueeze(-1)
    one = torch.ones_like(state[:, :1])
    for gain in reversed(gains):
        u = gain @ torch.cat([state, one], 1)
        us.append(u.squeeze(-1))
        state = F @ torch.cat([state, u], 1)
    return torch.stack(us, 1)


class RiccatiNetPolicy(AutoencoderLoss, Policy):
    """RiccatiNet: the same Koopman autoencoder and auxiliary nets as KCPO, but the latent
    problem is solved without the box by a differentiable finite-horizon Riccati recursion, and
    the result is squashed into the box by ``tanh`` (after Yin et al.'s Koopman LQR policy).

    ## Plan
    ``v = finite_horizon_lqr(enc(x_init), A, B, C, c)`` with the learned ``C = L Lᵀ`` whose
    control block ``R = C_uu`` is a learned positive-definite matrix (its own rows of ``L`` and
    a floor), then ``u = mid + half·tanh(v)`` on ``[u_lower, u_upper]``.

    ## Loss
    ``MSE(u, u_expert) + MSE(dec(enc(x_t)), x_t)`` over the expert plan's states, as KCPO.

    ## Arguments
    * ``env_id``, ``horizon`` (T, default 10).
    * ``latent_dim``: z (default per env: pendulum 2, cartpole-swingup 8, reacher 4,
      differential-drive 6).
    * ``hidden_dim`` (80), ``aux_hidden_dim`` (170), ``cost_floor`` (1e-4), ``terminal_cost``
      (True), ``max_log_growth`` (0.5): as :class:`~kcpo_gym.policies.kcpo.KCPOPolicy`.
    * ``bounds_input`` (False): the auxiliary nets also read the box ``(u_lower, u_upper)``.

    ## Version History
    * v0: initial release (R learned positive definite, where the paper's code's R = MᵀM of an
      orthogonal M was always the identity; affine squash onto ``[lo, hi]``).
    """

    name = "riccatinet"

    def __init__(self, env_id: str, horizon: int = 10, latent_dim: int | None = None,
                 hidden_dim: int = 80, aux_hidden_dim: int = 170, cost_floor: float = 1e-4,
                 terminal_cost: bool = True, max_log_growth: float = 0.5,
                 bounds_input: bool = False):
        super().__init__(env_id, horizon)
        z = default_latent_dim("riccatinet", self.system) if latent_dim is None else int(latent_dim)
        self.bounds_input = bool(bounds_input)
        aux_in = self.input_dim + (2 * self.n_ctrl if self.bounds_input else 0)
        self.model = KoopmanModel(self.input_dim, self.n_ctrl, z, self.system.dt,
                                  hidden_dim=hidden_dim, aux_hidden_dim=aux_hidden_dim,
                                  aux_input_dim=aux_in, cost_floor=cost_floor,
                                  max_log_growth=max_log_growth)
        self.terminal_cost = bool(terminal_cost)
        self._config = {"latent_dim": z, "hidden_dim": int(hidden_dim),
                        "aux_hidden_dim": int(aux_hidden_dim), "cost_floor": float(cost_floor),
                        "max_log_growth": float(max_log_growth),
                        "terminal_cost": self.terminal_cost, "bounds_input": self.bounds_input}

    def _plan(self, x_init, u_lower, u_upper, goal):
        features = self.network_input(x_init, goal)
        aux = torch.cat([features, u_lower, u_upper], -1) if self.bounds_input else features
        p = self.model.problem(features, aux)
        z = self.model.latent_dim
        final = (p.C[:, :z, :z], p.c[:, :z]) if self.terminal_cost else (None, None)
        v = finite_horizon_lqr(p.z0, p.A, p.B, p.C, p.c, self.horizon, *final)
        return squash_into_box(v, u_lower, u_upper)



class RiccatiNetBoxPolicy(RiccatiNetPolicy):
    """``riccatinet+box``: :class:`RiccatiNetPolicy` with ``bounds_input=True``, a
    leaderboard row of its own: the box ``(u_lower, u_upper) [B, m]`` is an input of the
    network, the output still squashed into it. ``bounds_input`` other than True is a
    ``ValueError``."""

    name = "riccatinet+box"

    def __init__(self, env_id: str, horizon: int = 10, latent_dim: int | None = None,
                 hidden_dim: int = 80, aux_hidden_dim: int = 170, cost_floor: float = 1e-4,
                 terminal_cost: bool = True, max_log_growth: float = 0.5,
                 bounds_input: bool = True):
        from kcpo_gym.policies.registry import require_box_input

        super().__init__(env_id, horizon, latent_dim=latent_dim, hidden_dim=hidden_dim,
                         aux_hidden_dim=aux_hidden_dim, cost_floor=cost_floor,
                         terminal_cost=terminal_cost, max_log_growth=max_log_growth,
                         bounds_input=require_box_input(self.name, bounds_input))
