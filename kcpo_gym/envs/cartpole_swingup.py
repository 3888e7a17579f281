"""Cart-pole swing-up, ``KCPO/CartpoleSwingUp-v0``."""

from __future__ import annotations

from typing import Any

import numpy as np

from kcpo_gym.envs.base import BoxConstrainedEnv
from kcpo_gym.envs.system import ControlSystem
from kcpo_gym.envs.vector import BoxConstrainedVectorEnv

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


def cartpole_feedback(state: np.ndarray, u_lower: np.ndarray, u_upper: np.ndarray,
                      goal: np.ndarray | None) -> np.ndarray:
    """Energy-pumping swing-up, PD balance near upright. state [B, 5] -> [B, 1]."""
    pos, vel, cos_th, sin_th, thdot = state.T
    th = np.arctan2(sin_th, cos_th)
    # Pole energy relative to upright rest (per unit m_p l): ½ (4/3) l θ̇² − g (1 − cos θ).
    energy = 0.5 * (4.0 / 3.0) * LENGTH * thdot**2 - G * (1.0 - cos_th)
    swing = 8.0 * energy * thdot * cos_th - 1.0 * pos - 1.0 * vel
    balance = 40.0 * th + 8.0 * thdot + 1.0 * pos + 2.0 * vel
    return np.where(np.abs(th) < 0.5, balance, swing)[:, None]


SYSTEM = ControlSystem(
    env_id="KCPO/CartpoleSwingUp-v0", short_name="cartpole-swingup", n_state=5, n_ctrl=1, dt=DT,
    max_episode_steps=100, state_labels=("x", "ẋ", "cos θ", "sin θ", "θ̇"), ctrl_labels=("force",),
    step_fn=cartpole_dynamics, goal_values=(0.0, 0.0, 1.0, 0.0, 0.0),
    weight_values=(0.1, 0.1, 1.0, 1.0, 0.1), ctrl_penalty=1e-3,
    bounds_in_dist_values=(-10.0, 10.0), bounds_ood_values=(-5.0, 5.0),
    sampler=sample_cartpole_states, unit_pairs=((2, 3),), feedback_law=cartpole_feedback,
    expert_tol=1e-4, expert_max_iter=500, mpc_horizon=40, success_cost=0.05,
)


class CartpoleSwingUpEnv(BoxConstrainedEnv):
    """Swing a pole up on a cart and balance it, pushing the cart with a per-episode force box.

    ## Description
    A cart (m_c = 1) on a frictionless track carries a pole (m_p = 0.1, half-length l = 0.5,
    g = 9.8) on a pivot; θ = 0 is upright. The force box changes from episode to episode and is
    part of the observation.

    ## Dynamics
    With M = m_c + m_p, explicit Euler with dt = 0.05 on (x, ẋ, θ, θ̇)::

        a  = (u + m_p l θ̇² sin θ) / M
        θ̈  = (g sin θ − cos θ · a) / (l (4/3 − m_p cos²θ / M))
        ẍ  = a − m_p l θ̈ cos θ / M
        x' = x + dt ẋ,  ẋ' = ẋ + dt ẍ,  θ' = θ + dt θ̇,  θ̇' = θ̇ + dt θ̈

    ## Action Space
    ``Box(lo, hi, (1,), float32)``: the force on the cart; ``lo, hi`` is ``u_bounds`` (default
    the in-distribution box (−10, 10)).

    ## Observation Space
    ``Dict(state=Box(5), u_lower=Box(1), u_upper=Box(1))``: state (x, ẋ, cos θ, sin θ, θ̇) and the
    episode's box.

    ## Rewards
    −c(x_t, u_t), c(x, u) = ½ Σᵢ wᵢ (xᵢ − goalᵢ)² + ½ ρ u², goal (0, 0, 1, 0, 0),
    w = (0.1, 0.1, 1, 1, 0.1), ρ = 1e-3.

    ## Starting State
    x, ẋ ~ U(−0.5, 0.5), θ ~ U(−π, π), θ̇ ~ U(−1, 1); ``reset(options={"state": ...})`` sets it
    exactly ((cos θ, sin θ) on the unit circle).

    ## Episode End
    Truncation after 100 steps; termination only on a non-finite state (``info["diverged"]``).
    An episode counts as a success when ½ Σ wᵢ (xᵢ − goalᵢ)² ≤ 0.05 at its end (the pole
    within about 0.3 rad of upright, the cart near the centre).

    ## Bounds
    In-distribution (−10, 10), out-of-distribution (−5, 5).

    ## Arguments
    See :class:`~kcpo_gym.envs.base.BoxConstrainedEnv`.

    ## Version History
    * v0: initial version.
    """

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


class CartpoleSwingUpVectorEnv(BoxConstrainedVectorEnv):
    """B CartpoleSwingUp systems in one numpy call: ``gym.make_vec(id, num_envs=B,
    vectorization_mode="vector_entry_point")``; see :mod:`kcpo_gym.envs.vector`."""

    system = SYSTEM
