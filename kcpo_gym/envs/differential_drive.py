"""Differential-drive robot: state (x, y, θ), controls the wheel speeds (ω_l, ω_r); goal (5, 5, 0).

x' = x + dt (R/2)(ω_l + ω_r) cos θ,  y' = y + dt (R/2)(ω_l + ω_r) sin θ,
θ' = θ + dt (R/L)(ω_r − ω_l), with R = 0.5, L = 1, dt = 0.25.
The state is integrated (the paper's code returned only the displacement).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kcpo_gym.envs.base import BoxConstrainedEnv
from kcpo_gym.envs.system import ControlSystem

WHEEL_RADIUS, AXLE_LENGTH, DT = 0.5, 1.0, 0.25


def differential_drive_dynamics(xp: Any, x: Any, u: Any) -> Any:
    """x: [..., 3] (x, y, θ), u: [..., 2] (ω_l, ω_r) -> x' [..., 3]."""
    px, py, th = xp.unstack(x, axis=-1)
    wl, wr = xp.unstack(u, axis=-1)
    v = (0.5 * WHEEL_RADIUS) * (wl + wr)
    return xp.stack([px + DT * v * xp.cos(th), py + DT * v * xp.sin(th),
                     th + DT * (WHEEL_RADIUS / AXLE_LENGTH) * (wr - wl)], axis=-1)


def sample_differential_drive_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """x, y ~ U(−5, 5), θ ~ U(−2π, 2π) -> [n, 3]."""
    xy = rng.uniform(-5.0, 5.0, size=(n, 2))
    th = rng.uniform(-2 * np.pi, 2 * np.pi, size=(n, 1))
    return np.concatenate([xy, th], axis=-1)


SYSTEM = ControlSystem(
    env_id="KCPO/DifferentialDrive-v0", short_name="differential-drive", n_state=3, n_ctrl=2,
    dt=DT, max_episode_steps=100, state_labels=("x", "y", "θ"), ctrl_labels=("ω_l", "ω_r"),
    step_fn=differential_drive_dynamics, goal_values=(5.0, 5.0, 0.0),
    weight_values=(1.0, 1.0, 0.1), ctrl_penalty=1e-4,
    bounds_in_dist_values=(-100.0, 100.0), bounds_ood_values=(-80.0, 80.0),
    sampler=sample_differential_drive_states,
)


def feedback_controller(obs: dict[str, np.ndarray]) -> np.ndarray:
    """Go-to-goal: speed ∝ distance·cos(bearing error), turn rate ∝ bearing error. -> [..., 2]."""
    px, py, th = np.moveaxis(np.asarray(obs["state"], np.float64), -1, 0)
    gx, gy = SYSTEM.goal_values[0], SYSTEM.goal_values[1]
    dx, dy = gx - px, gy - py
    dist = np.hypot(dx, dy)
    err = np.arctan2(np.sin(np.arctan2(dy, dx) - th), np.cos(np.arctan2(dy, dx) - th))
    v = 1.5 * dist * np.cos(err)
    w = 3.0 * err
    wl = (v - 0.5 * AXLE_LENGTH * w) / WHEEL_RADIUS
    wr = (v + 0.5 * AXLE_LENGTH * w) / WHEEL_RADIUS
    return np.clip(np.stack([wl, wr], axis=-1), obs["u_lower"], obs["u_upper"])


class DifferentialDriveEnv(BoxConstrainedEnv):
    """Gymnasium env ``KCPO/DifferentialDrive-v0``; bounds contract in :mod:`kcpo_gym.envs.base`."""

    system = SYSTEM

    def _draw(self, surface, pygame) -> None:
        size = self.screen_size
        scale = size / 20.0  # the window shows [−10, 10]²

        def to_px(px: float, py: float) -> tuple[int, int]:
            return int(size / 2 + scale * px), int(size / 2 - scale * py)

        gx, gy = to_px(self._goal[0], self._goal[1])
        pygame.draw.circle(surface, (60, 170, 60), (gx, gy), 8)
        px, py, th = self._x
        c = to_px(px, py)
        pygame.draw.circle(surface, (40, 90, 200), c, int(0.5 * scale * 1.2))
        head = to_px(px + 0.9 * np.cos(th), py + 0.9 * np.sin(th))
        pygame.draw.line(surface, (0, 0, 0), c, head, 3)
