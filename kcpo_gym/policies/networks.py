"""Network pieces shared by the learned policies: :func:`mlp` and the Koopman autoencoder
:class:`KoopmanModel` (encoder, decoder and the auxiliary nets that turn an initial state into a
latent linear-quadratic control problem), used by KCPO and RiccatiNet.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

__all__ = ["KoopmanModel", "LatentProblem", "mlp"]


def mlp(sizes: Sequence[int], activation: type[nn.Module]) -> nn.Sequential:
    """Linear layers ``sizes[0] -> sizes[1] -> ... -> sizes[-1]`` with ``activation`` between
    them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


class LatentProblem(NamedTuple):
    """A batch of latent LQ problems (time-invariant), in the shapes of
    :func:`kcpo_gym.control.box_lq`: ``N`` samples, latent size ``z``, ``m`` controls."""

    z0: Tensor  #: [N, z] latent initial state enc(x_init)
    A: Tensor  #: [N, z, z] Koopman operator (block-diagonal 2x2 scaled rotations)
    B: Tensor  #: [N, z, m] control matrix
    C: Tensor  #: [N, z+m, z+m] stage cost L Lᵀ (+ floor on the control block)
    c: Tensor  #: [N, z+m] linear stage cost


class KoopmanModel(nn.Module):
    """Koopman autoencoder with auxiliary nets for dynamics and cost (after Lusch et al.'s
    auxiliary-network design, extended to the control cost as in KCPO).

    * encoder ``input_dim -> h -> h -> z`` and decoder ``z -> h -> h -> h -> input_dim`` (GELU);
    * five auxiliary nets ``aux_input_dim -> a -> a -> out`` (GELU) read the initial state:
      ``(a_k, b_k)`` per 2x2 block of ``A = blockdiag(r_k [[cos b_k dt, −sin b_k dt],
      [sin b_k dt, cos b_k dt]])`` with ``r_k = exp(κ tanh(a_k dt / κ))`` (``exp(a_k dt)`` for
      small ``a_k dt``; the growth per step bounded by ``e^κ``, ``κ = max_log_growth``, so that a
      state far from the data cannot give ``|A^T|`` beyond float64's reach: unbounded, a
      cart-pole network drifted to ``|λ| = 880`` per step and a condensed Hessian of 1e57);
      ``B`` (``z·m``); the diagonal and the strictly lower part of
      a lower-triangular ``L`` with ``C = L Lᵀ + cost_floor·I`` on the control block (positive
      semidefinite, control block positive definite, to the round-off of the dtype it is formed
      in); and ``c`` (``z + m``).

    Args:
        input_dim: width of the network input (state, or state and goal).
        n_ctrl: ``m``.
        latent_dim: ``z`` (even: one 2x2 block per pair).
        dt: the env's time step (scales the block exponents, as in continuous time).
        hidden_dim: ``h``; aux_hidden_dim: ``a``.
        aux_input_dim: width of what the auxiliary nets read (default ``input_dim``).
        cost_floor: added to the diagonal of the control block of ``C``.
        max_log_growth: ``κ``, the bound on each block's log-growth per step.
    """

    def __init__(self, input_dim: int, n_ctrl: int, latent_dim: int, dt: float,
                 hidden_dim: int = 80, aux_hidden_dim: int = 170,
                 aux_input_dim: int | None = None, cost_floor: float = 1e-4,
                 max_log_growth: float = 0.5):
        super().__init__()
        if latent_dim < 2 or latent_dim % 2:
            raise ValueError(f"latent_dim must be even and >= 2 (2x2 blocks), got {latent_dim}")
        if not cost_floor > 0:
            raise ValueError(f"cost_floor must be > 0, got {cost_floor}")
        if not max_log_growth > 0:
            raise ValueError(f"max_log_growth must be > 0, got {max_log_growth}")
        self.max_log_growth = float(max_log_growth)
        z, m, h, a = latent_dim, n_ctrl, hidden_dim, aux_hidden_dim
        d = z + m
        aux_in = input_dim if aux_input_dim is None else aux_input_dim
        self.latent_dim, self.n_ctrl, self.dt, self.cost_floor = z, m, float(dt), float(cost_floor)
        self.encoder = mlp([input_dim, h, h, z], nn.GELU)
        self.decoder = mlp([z, h, h, h, input_dim], nn.GELU)
        self.dynamics_net = mlp([aux_in, a, a, z], nn.GELU)
        self.control_net = mlp([aux_in, a, a, z * m], nn.GELU)
        self.cost_diag_net = mlp([aux_in, a, a, d], nn.GELU)
        self.cost_lower_net = mlp([aux_in, a, a, d * (d - 1) // 2], nn.GELU)
        self.cost_linear_net = mlp([aux_in, a, a, d], nn.GELU)
        # flat positions of the 2x2 blocks of A (cos, −sin, sin, cos per block) and of the
        # diagonal, then the strictly lower part, of L
        k = torch.arange(z // 2)
        r0, r1 = 2 * k * z + 2 * k, (2 * k + 1) * z + 2 * k
        self.register_buffer("_block_index", torch.stack([r0, r0 + 1, r1, r1 + 1], -1).flatten(),
                             persistent=False)
        rows, cols = torch.tril_indices(d, d, offset=-1)
        self.register_buffer("_tril_index", torch.cat([torch.arange(d) * (d + 1), rows * d + cols]),
                             persistent=False)
        floor = torch.zeros(d, d)
        floor[z:, z:] = torch.eye(m) * self.cost_floor
        self.register_buffer("_floor", floor, persistent=False)

    def problem(self, features: Tensor, aux_features: Tensor | None = None,
                cost_dtype: torch.dtype | None = None) -> LatentProblem:
        """The latent LQ problem for initial-state features ``[N, input_dim]`` (the auxiliary
        nets read ``aux_features [N, aux_input_dim]``, default the same); ``C`` is formed in
        ``cost_dtype`` (default the networks' dtype)."""
        aux = features if aux_features is None else aux_features
        N, z, m = features.shape[0], self.latent_dim, self.n_ctrl
        d = z + m
        z0 = self.encoder(features)
        ab = self.dynamics_net(aux).view(N, z // 2, 2)
        kappa = self.max_log_growth
        radius = torch.exp(kappa * torch.tanh(ab[..., 0] * (self.dt / kappa)))
        angle = ab[..., 1] * self.dt
        cos, sin = radius * torch.cos(angle), radius * torch.sin(angle)
        blocks = torch.stack([cos, -sin, sin, cos], -1).view(N, 2 * z)
        zeros = features.new_zeros(N, z * z)
        A = zeros.index_copy(1, self._block_index, blocks).view(N, z, z)
        B = self.control_net(aux).view(N, z, m)
        entries = torch.cat([self.cost_diag_net(aux), self.cost_lower_net(aux)], -1)
        L = features.new_zeros(N, d * d).index_copy(1, self._tril_index, entries).view(N, d, d)
        L = L.to(cost_dtype or L.dtype)
        C = torch.baddbmm(self._floor.to(L.dtype), L, L.transpose(-1, -2))
        c = self.cost_linear_net(aux)
        return LatentProblem(z0, A, B, C, c)

    def reconstruction_loss(self, features: Tensor) -> Tensor:
        """``MSE(dec(enc(f)), f)`` over features ``[..., input_dim]`` (e.g. an expert plan's
        states ``[N, T+1, input_dim]``)."""
        return torch.mean((self.decoder(self.encoder(features)) - features) ** 2)


class AutoencoderLoss:
    """Mixin for the policies built on :class:`KoopmanModel` (``self.model``): the training loss
    is the imitation MSE of the plan (:meth:`kcpo_gym.policies.Policy.loss`) plus the
    autoencoder's reconstruction MSE over the expert plan's states ``x [B, T+1, n]`` (with the
    goal, for a goal-conditioned env)."""

    def loss(self, batch):
        goal = batch.get("goal")
        states = self.network_input(batch["x"].to(self.dtype),
                                    None if goal is None else goal.to(self.dtype))
        return super().loss(batch) + self.model.reconstruction_loss(states)
