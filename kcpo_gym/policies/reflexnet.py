"""ReflexNet: an MLP from the initial state to the whole control sequence."""

from __future__ import annotations

import torch
from torch import nn

from kcpo_gym.policies.base import Policy, squash_into_box
from kcpo_gym.policies.networks import mlp

__all__ = ["ReflexNetBoxPolicy", "ReflexNetPolicy"]


class ReflexNetPolicy(Policy):
    """ReflexNet: ``u_{0..T-1} = squash(MLP(x_init))`` (after Kurtz et al.'s "reflex" network,
    with the box enforced by ``tanh``).

    ## Plan
    MLP ``input -> h -> h -> 2h -> 4h -> T·m`` (GELU), reshaped to ``[B, T, m]``, then
    ``u = mid + half·tanh(y)`` on ``[u_lower, u_upper]`` (the paper's ``tanh(y)·u_upper`` for a
    symmetric box, right for an asymmetric one).

    ## Loss
    ``MSE(u, u_expert)``.

    ## Arguments
    * ``env_id``, ``horizon`` (T, default 10).
    * ``hidden_dim`` (256): ``h``.
    * ``bounds_input`` (False): the MLP also reads the box ``(u_lower, u_upper)``.

    ## Version History
    * v0: initial release (architecture of the paper's code, affine squash onto ``[lo, hi]``).
    """

    name = "reflexnet"

    def __init__(self, env_id: str, horizon: int = 10, hidden_dim: int = 256,
                 bounds_input: bool = False):
        super().__init__(env_id, horizon)
        h = int(hidden_dim)
        self.bounds_input = bool(bounds_input)
        width = self.input_dim + (2 * self.n_ctrl if self.bounds_input else 0)
        self.net = mlp([width, h, h, 2 * h, 4 * h, self.horizon * self.n_ctrl], nn.GELU)
        self._config = {"hidden_dim": h, "bounds_input": self.bounds_input}

    def _plan(self, x_init, u_lower, u_upper, goal):
        features = self.network_input(x_init, goal)
        if self.bounds_input:
            features = torch.cat([features, u_lower, u_upper], -1)
        y = self.net(features).view(-1, self.horizon, self.n_ctrl)
        return squash_into_box(y, u_lower, u_upper)


class ReflexNetBoxPolicy(ReflexNetPolicy):
    """``reflexnet+box``: :class:`ReflexNetPolicy` with ``bounds_input=True``, a
    leaderboard row of its own: the box ``(u_lower, u_upper) [B, m]`` is an input of the
    network, the output still squashed into it. ``bounds_input`` other than True is a
    ``ValueError``."""

    name = "reflexnet+box"

    def __init__(self, env_id: str, horizon: int = 10, hidden_dim: int = 256,
                 bounds_input: bool = True):
        from kcpo_gym.policies.registry import require_box_input

        super().__init__(env_id, horizon, hidden_dim=hidden_dim,
                         bounds_input=require_box_input(self.name, bounds_input))
