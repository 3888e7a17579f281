"""Goal-conditioned planar 2-link reacher: state (θ₁, θ₂, θ̇₁, θ̇₂), control joint accelerations.

Double integrator per joint, semi-implicit: θ̇' = θ̇ + dt u, θ' = θ + dt θ̇' (dt = 0.05). Each
episode draws goal angles ~ U(−2, 2) with zero goal velocity; the goal is in the observation.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kcpo_gym.envs.base import BoxConstrainedEnv
from kcpo_gym.envs.system import ControlSystem

DT = 0.05
LINK_LENGTHS = (1.0, 1.0)  # drawing only; the dynamics are joint-space


def reacher_dynamics(xp: Any, x: Any, u: Any) -> Any:
    """x: [..., 4] (θ₁, θ₂, θ̇₁, θ̇₂), u: [..., 2] joint accelerations -> x' [..., 4]."""
    th1, th2, w1, w2 = xp.unstack(x, axis=-1)
    a1, a2 = xp.unstack(u, axis=-1)
    w1n, w2n = w1 + DT * a1, w2 + DT * a2
    return xp.stack([th1 + DT * w1n, th2 + DT * w2n, w1n, w2n], axis=-1)


def sample_reacher_states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """θ ~ U(−π, π), θ̇ ~ U(−1, 1); goals: angles ~ U(−2, 2), zero velocity -> ([n, 4], [n, 4])."""
    th = rng.uniform(-np.pi, np.pi, size=(n, 2))
    w = rng.uniform(-1.0, 1.0, size=(n, 2))
    goal_th = rng.uniform(-2.0, 2.0, size=(n, 2))
    states = np.concatenate([th, w], axis=-1)
    goals = np.concatenate([goal_th, np.zeros((n, 2))], axis=-1)
    return states, goals


SYSTEM = ControlSystem(
    env_id="KCPO/Reacher-v0", short_name="reacher", n_state=4, n_ctrl=2, dt=DT,
    max_episode_steps=100, state_labels=("θ₁", "θ₂", "θ̇₁", "θ̇₂"), ctrl_labels=("α₁", "α₂"),
    step_fn=reacher_dynamics, goal_values=(0.0, 0.0, 0.0, 0.0),
    weight_values=(1.0, 1.0, 0.1, 0.1), ctrl_penalty=1e-3,
    bounds_in_dist_values=(-1.0, 1.0), bounds_ood_values=(-0.5, 0.5),
    sampler=sample_reacher_states, goal_conditioned=True,
)


def feedback_controller(obs: dict[str, np.ndarray]) -> np.ndarray:
    """Joint-space PD towards the goal angles. state, goal [..., 4] -> [..., 2]."""
    x = np.asarray(obs["state"], np.float64)
    g = np.asarray(obs["goal"], np.float64)
    u = -2.0 * (x[..., :2] - g[..., :2]) - 2.5 * x[..., 2:]
    return np.clip(u, obs["u_lower"], obs["u_upper"])


class ReacherEnv(BoxConstrainedEnv):
    """Gymnasium env ``KCPO/Reacher-v0``; bounds contract in :mod:`kcpo_gym.envs.base`."""

    system = SYSTEM

    def _arm_points(self, th1: float, th2: float, scale: float, c: float):
        l1, l2 = LINK_LENGTHS
        elbow = (c + scale * l1 * np.cos(th1), c - scale * l1 * np.sin(th1))
        hand = (elbow[0] + scale * l2 * np.cos(th1 + th2),
                elbow[1] - scale * l2 * np.sin(th1 + th2))
        return elbow, hand

    def _draw(self, surface, pygame) -> None:
        size = self.screen_size
        c, scale = size / 2, size / 5.0
        _, goal_hand = self._arm_points(self._goal[0], self._goal[1], scale, c)
        pygame.draw.circle(surface, (60, 170, 60), (int(goal_hand[0]), int(goal_hand[1])), 10)
        elbow, hand = self._arm_points(self._x[0], self._x[1], scale, c)
        pygame.draw.line(surface, (40, 90, 200), (c, c), elbow, 10)
        pygame.draw.line(surface, (40, 90, 200), elbow, hand, 8)
        for p in ((c, c), elbow, hand):
            pygame.draw.circle(surface, (0, 0, 0), (int(p[0]), int(p[1])), 5)
