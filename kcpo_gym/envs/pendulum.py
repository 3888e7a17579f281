"""Torque-limited pendulum swing-up: state (cos θ, sin θ, θ̇), θ = 0 upright, control a torque.

θ̇' = θ̇ + dt (3g/(2l) sin θ + 3u/(m l²)),  θ' = θ + dt θ̇'   (g=10, m=1, l=1, dt=0.05).
No hidden torque clamp: the episode's box is the only limit.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kcpo_gym.envs.base import BoxConstrainedEnv
from kcpo_gym.envs.system import ControlSystem

G, MASS, LENGTH, DT = 10.0, 1.0, 1.0, 0.05


def pendulum_dynamics(xp: Any, x: Any, u: Any) -> Any:
    """x: [..., 3] (cos θ, sin θ, θ̇), u: [..., 1] torque -> x' [..., 3]."""
    cos_th, sin_th, thdot = xp.unstack(x, axis=-1)
    (torque,) = xp.unstack(u, axis=-1)
    # θ = atan2(sin θ, cos θ) without atan2 (slow on tensors): normalise, then add angles.
    r = xp.sqrt(cos_th * cos_th + sin_th * sin_th)
    c, s = cos_th / r, sin_th / r
    thdot_next = thdot + DT * (3.0 * G / (2.0 * LENGTH) * s + 3.0 / (MASS * LENGTH**2) * torque)
    cd, sd = xp.cos(DT * thdot_next), xp.sin(DT * thdot_next)
    return xp.stack([c * cd - s * sd, s * cd + c * sd, thdot_next], axis=-1)


def sample_pendulum_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """θ ~ U(−π/2, π/2), θ̇ ~ U(−1, 1) -> [n, 3]."""
    th = rng.uniform(-np.pi / 2, np.pi / 2, size=n)
    thdot = rng.uniform(-1.0, 1.0, size=n)
    return np.stack([np.cos(th), np.sin(th), thdot], axis=-1)


SYSTEM = ControlSystem(
    env_id="KCPO/Pendulum-v0", short_name="pendulum", n_state=3, n_ctrl=1, dt=DT,
    max_episode_steps=100, state_labels=("cos θ", "sin θ", "θ̇"), ctrl_labels=("torque",),
    step_fn=pendulum_dynamics, goal_values=(1.0, 0.0, 0.0), weight_values=(1.0, 1.0, 0.1),
    ctrl_penalty=1e-3, bounds_in_dist_values=(-2.0, 2.0), bounds_ood_values=(-1.0, 1.0),
    sampler=sample_pendulum_states,
)


def feedback_controller(obs: dict[str, np.ndarray]) -> np.ndarray:
    """Energy-shaping swing-up blended into PD stabilisation at the top. state [..., 3] -> [..., 1].

    dE/dt = 3 u θ̇ for E = ½θ̇² − 15(1 − cos θ), so u = −k E θ̇ pumps E to 0 (upright at rest).
    """
    cos_th, sin_th, thdot = np.moveaxis(np.asarray(obs["state"], dtype=np.float64), -1, 0)
    th = np.arctan2(sin_th, cos_th)
    energy = 0.5 * thdot**2 - 1.5 * G / LENGTH * (1.0 - cos_th)
    swing = -2.0 * energy * thdot
    pd = -(10.0 * th + 3.0 * thdot)
    u = np.where(np.abs(th) < 0.6, pd, swing)
    return np.clip(u, obs["u_lower"][..., 0], obs["u_upper"][..., 0])[..., None]


class PendulumEnv(BoxConstrainedEnv):
    """Gymnasium env ``KCPO/Pendulum-v0``; see :mod:`kcpo_gym.envs.base` for the bounds contract."""

    system = SYSTEM

    def _draw(self, surface, pygame) -> None:
        size = self.screen_size
        cx, cy, r = size // 2, size // 2 - 20, size * 0.35
        cos_th, sin_th, _ = self._x
        tip = (cx + r * sin_th, cy - r * cos_th)
        pygame.draw.line(surface, (204, 77, 77), (cx, cy), tip, 12)
        pygame.draw.circle(surface, (120, 40, 40), (int(tip[0]), int(tip[1])), 14)
        pygame.draw.circle(surface, (0, 0, 0), (cx, cy), 5)
