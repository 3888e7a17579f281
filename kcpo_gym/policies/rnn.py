"""RNN: an LSTM that unrolls the control sequence from the initial state."""

from __future__ import annotations

import torch
from torch import nn

from kcpo_gym.policies.base import Policy, squash_into_box
from kcpo_gym.policies.networks import mlp

__all__ = ["RNNBoxPolicy", "RNNPolicy"]


class RNNPolicy(Policy):
    """RNN: an LSTM cell fed the embedded initial state, then each step's embedded control.

    ## Plan
    ``y₀ = embed_state(x_init)`` (``input -> h -> h -> h``, ReLU); for ``t = 0..T-1``:
    ``(h_t, c_t) = LSTMCell(y_t, (h_{t-1}, c_{t-1}))``, ``u_t = squash(decode(c_t))``
    (``h -> h -> h -> m``, ReLU; ``tanh`` mapped affinely onto ``[u_lower, u_upper]``) and
    ``y_{t+1} = embed_control(u_t)`` (``m -> h -> h -> h``, ReLU). As in the paper's code the
    control is decoded from the cell state ``c_t``.

    ## Loss
    ``MSE(u, u_expert)``.

    ## Arguments
    * ``env_id``, ``horizon`` (T, default 10).
    * ``hidden_dim`` (256): ``h`` (embeddings, LSTM, decoder).
    * ``bounds_input`` (False): the state embedding also reads the box ``(u_lower, u_upper)``.

    ## Version History
    * v0: initial release (architecture of the paper's code, affine squash onto ``[lo, hi]``).
    """

    name = "rnn"

    def __init__(self, env_id: str, horizon: int = 10, hidden_dim: int = 256,
                 bounds_input: bool = False):
        super().__init__(env_id, horizon)
        h, m = int(hidden_dim), self.n_ctrl
        self.bounds_input = bool(bounds_input)
        width = self.input_dim + (2 * m if self.bounds_input else 0)
        self.embed_state = mlp([width, h, h, h], nn.ReLU)
        self.embed_control = mlp([m, h, h, h], nn.ReLU)
        self.decode = mlp([h, h, h, m], nn.ReLU)
        self.cell = nn.LSTMCell(h, h)
        self._config = {"hidden_dim": h, "bounds_input": self.bounds_input}

    def _plan(self, x_init, u_lower, u_upper, goal):
        features = self.network_input(x_init, goal)
        if self.bounds_input:
            features = torch.cat([features, u_lower, u_upper], -1)
        y, memory, controls = self.embed_state(features), None, []
        for _ in range(self.horizon):
            memory = self.cell(y, memory)
            u = squash_into_box(self.decode(memory[1]).unsqueeze(1), u_lower, u_upper)[:, 0]
            controls.append(u)
            y = self.embed_control(u)
        return torch.stack(controls, 1)


class RNNBoxPolicy(RNNPolicy):
    """``rnn+box``: :class:`RNNPolicy` with ``bounds_input=True``, a
    leaderboard row of its own: the box ``(u_lower, u_upper) [B, m]`` is an input of the
    network, the output still squashed into it. ``bounds_input`` other than True is a
    ``ValueError``."""

    name = "rnn+box"

    def __init__(self, env_id: str, horizon: int = 10, hidden_dim: int = 256,
                 bounds_input: bool = True):
        from kcpo_gym.policies.registry import require_box_input

        super().__init__(env_id, horizon, hidden_dim=hidden_dim,
                         bounds_input=require_box_input(self.name, bounds_input))
