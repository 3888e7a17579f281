"""Cart-pole swing-up: state (x, ẋ, cos θ, sin θ, θ̇), θ = 0 upright, control a force on the cart.

a = (u + m_p l θ̇² sin θ)/M,  θ̈ = (g sin θ − cos θ·a) / (l (4/3 − m_p cos²θ / M)),
ẍ = a − m_p l θ̈ cos θ / M, explicit Euler on (x, ẋ, θ, θ̇) with dt = 0.05
(g=9.8, m_c=1, m_p=0.1, l=0.5, M = m_c + m_p).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kcpo_gym.envs.base import BoxConstrainedEnv
from kcpo_gym.envs.system import ControlSystem

G, M_CART, M_POLE, LENGTH, DT = 9.8, 1.0, 0.1, 0.5, 0.05
M_TOTAL = M_CART + M_POLE


def cartpole_dynamics(xp: Any, x: Any, u: Any) -> Any:
    """x: [..., 5] (x, ẋ, cos θ, sin θ, θ̇), u: [..., 1] force -> x' [..., 5]."""
    pos, vel, cos_th, sin_th, thdot = xp.unstack(x, axis=-1)
    (force,) = xp.unstack(u, axis=-1)
    # θ = atan2(sin θ, cos θ) without atan2 (slow on tensors): normalise, then add angles.
    r = xp.sqrt(cos_th * cos_th + sin_th * sin_th)
    cos_t, sin_t = cos_th / r, sin_th / r
    a = (force + M_POLE * LENGTH * thdot * thdot * sin_t) / M_TOTAL
    thacc = (G * sin_t - cos_t * a) / (LENGTH * (4.0 / 3.0 - M_POLE * cos_t * cos_t / M_TOTAL))
    xacc = a - M_POLE * LENGTH * thacc * cos_t / M_TOTAL
    cd, sd = xp.cos(DT * thdot), xp.sin(DT * thdot)
    return xp.stack([pos + DT * vel, vel + DT * xacc, cos_t * cd - sin_t * sd,
                     sin_t * cd + cos_t * sd, thdot + DT * thacc], axis=-1)


def sample_cartpole_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """x, ẋ ~ U(−0.5, 0.5), θ ~ U(−π, π), θ̇ ~ U(−1, 1) -> [n, 5]."""
    pos = rng.uniform(-0.5, 0.5, size=n)
    vel = rng.uniform(-0.5, 0.5, size=n)
    th = rng.uniform(-np.pi, np.pi, size=n)
    thdot = rng.uniform(-1.0, 1.0, size=n)
    return np.stack([pos, vel, np.cos(th), np.sin(th), thdot], axis=-1)


SYSTEM = ControlSystem(
    env_id="KCPO/CartpoleSwingUp-v0", short_name="cartpole-swingup", n_state=5, n_ctrl=1, dt=DT,
    max_episode_steps=100, state_labels=("x", "ẋ", "cos θ", "sin θ", "θ̇"), ctrl_labels=("force",),
    step_fn=cartpole_dynamics, goal_values=(0.0, 0.0, 1.0, 0.0, 0.0),
    weight_values=(0.1, 0.1, 1.0, 1.0, 0.1), ctrl_penalty=1e-3,
    bounds_in_dist_values=(-10.0, 10.0), bounds_ood_values=(-5.0, 5.0),
    sampler=sample_cartpole_states,
)


def feedback_controller(obs: dict[str, np.ndarray]) -> np.ndarray:
    """Energy-pumping swing-up, PD balance near upright. state [..., 5] -> [..., 1]."""
    pos, vel, cos_th, sin_th, thdot = np.moveaxis(np.asarray(obs["state"], np.float64), -1, 0)
    th = np.arctan2(sin_th, cos_th)
    # Pole energy relative to upright rest (per unit m_p l): ½ (4/3) l θ̇² − g (1 − cos θ).
    energy = 0.5 * (4.0 / 3.0) * LENGTH * thdot**2 - G * (1.0 - cos_th)
    swing = 8.0 * energy * thdot * cos_th - 1.0 * pos - 1.0 * vel
    balance = 40.0 * th + 8.0 * thdot + 1.0 * pos + 2.0 * vel
    u = np.where(np.abs(th) < 0.5, balance, swing)
    return np.clip(u, obs["u_lower"][..., 0], obs["u_upper"][..., 0])[..., None]


class CartpoleSwingUpEnv(BoxConstrainedEnv):
    """Gymnasium env ``KCPO/CartpoleSwingUp-v0``; bounds contract in :mod:`kcpo_gym.envs.base`."""

    system = SYSTEM

    def _draw(self, surface, pygame) -> None:
        size = self.screen_size
        scale = size / 6.0  # 6 m of track across the window
        pos, _, cos_th, sin_th, _ = self._x
        cy = size // 2 + 40
        cx = size / 2 + scale * max(min(pos, 2.9), -2.9)
        pygame.draw.line(surface, (0, 0, 0), (0, cy), (size, cy), 2)
        cart_w, cart_h = 0.5 * scale, 0.25 * scale
        pygame.draw.rect(surface, (60, 60, 60), (cx - cart_w / 2, cy - cart_h / 2, cart_w, cart_h))
        pole = 2 * LENGTH * scale
        tip = (cx + pole * sin_th, cy - pole * cos_th)
        pygame.draw.line(surface, (204, 153, 102), (cx, cy), tip, 8)
        pygame.draw.circle(surface, (129, 132, 203), (int(cx), int(cy)), 5)
