"""Torque-limited pendulum swing-up, ``KCPO/Pendulum-v0``."""

from __future__ import annotations

from typing import Any

import numpy as np

from kcpo_gym.envs.base import BoxConstrainedEnv
from kcpo_gym.envs.system import ControlSystem
from kcpo_gym.envs.vector import BoxConstrainedVectorEnv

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


def pendulum_feedback(state: np.ndarray, u_lower: np.ndarray, u_upper: np.ndarray,
                      goal: np.ndarray | None) -> np.ndarray:
    """Energy-shaping swing-up blended into PD stabilisation at the top. state [B, 3] -> [B, 1].

    dE/dt = 3 u θ̇ for E = ½θ̇² − 15(1 − cos θ), so u = −k E θ̇ pumps E to 0 (upright at rest).
    """
    cos_th, sin_th, thdot = state.T
    th = np.arctan2(sin_th, cos_th)
    energy = 0.5 * thdot**2 - 1.5 * G / LENGTH * (1.0 - cos_th)
    swing = -2.0 * energy * thdot
    pd = -(10.0 * th + 3.0 * thdot)
    return np.where(np.abs(th) < 0.6, pd, swing)[:, None]


SYSTEM = ControlSystem(
    env_id="KCPO/Pendulum-v0", short_name="pendulum", n_state=3, n_ctrl=1, dt=DT,
    max_episode_steps=100, state_labels=("cos θ", "sin θ", "θ̇"), ctrl_labels=("torque",),
    step_fn=pendulum_dynamics, goal_values=(1.0, 0.0, 0.0), weight_values=(1.0, 1.0, 0.1),
    ctrl_penalty=1e-3, bounds_in_dist_values=(-2.0, 2.0), bounds_ood_values=(-1.0, 1.0),
    sampler=sample_pendulum_states, unit_pairs=((0, 1),), feedback_law=pendulum_feedback,
    expert_tol=1e-3, expert_max_iter=500, mpc_horizon=40, success_cost=0.05,
)


class PendulumEnv(BoxConstrainedEnv):
    """Swing a pendulum up and hold it upright with a torque limited by a per-episode box.

    ## Description
    A rigid pendulum (g = 10, m = 1, l = 1) pivots at one end; θ = 0 is upright. The torque box
    changes from episode to episode and is part of the observation. There is no hidden torque
    clamp: the episode's box is the only limit.

    ## Dynamics
    Semi-implicit Euler with dt = 0.05 on the angle θ = atan2(sin θ, cos θ)::

        θ̇' = θ̇ + dt (3g/(2l) sin θ + 3u/(m l²)),   θ' = θ + dt θ̇'

    ## Action Space
    ``Box(lo, hi, (1,), float32)``: the torque. ``lo, hi`` is the ``u_bounds`` make-kwarg
    (default the in-distribution box (−2, 2)); each episode's box lies inside it.

    ## Observation Space
    ``Dict(state=Box(3), u_lower=Box(1), u_upper=Box(1))``: state (cos θ, sin θ, θ̇) and the
    episode's box (float32; ``obs_dtype="float64"`` available; ``flatten=True`` for a flat Box).

    ## Rewards
    −c(x_t, u_t) with c(x, u) = ½ Σᵢ wᵢ (xᵢ − goalᵢ)² + ½ ρ u², goal (1, 0, 0) (upright at
    rest), w = (1, 1, 0.1), ρ = 1e-3; u_t is the torque applied (after clipping).

    ## Starting State
    θ ~ U(−π/2, π/2), θ̇ ~ U(−1, 1); ``reset(options={"state": (cos θ, sin θ, θ̇)})`` sets it
    exactly (the (cos θ, sin θ) pair must lie on the unit circle).

    ## Episode End
    Truncation after 100 steps; termination only if the state becomes non-finite
    (``info["diverged"]``). An episode counts as a success when ½ Σ wᵢ (xᵢ − goalᵢ)² ≤ 0.05 at
    its end (about ``|θ| ≤ 0.3`` at rest).

    ## Bounds
    In-distribution (−2, 2), out-of-distribution (−1, 1).

    ## Arguments
    See :class:`~kcpo_gym.envs.base.BoxConstrainedEnv`: ``u_bounds``, ``u_bounds_sampler``,
    ``constraint_mode``, ``flatten``, ``render_mode``, ``obs_dtype``.

    ## Version History
    * v0: initial version.
    """

    system = SYSTEM

    def _draw(self, surface, pygame) -> None:
        size = self.screen_size
        cx, cy, r = size // 2, size // 2 - 20, size * 0.35
        cos_th, sin_th, _ = self._x
        tip = (cx + r * sin_th, cy - r * cos_th)
        pygame.draw.line(surface, (204, 77, 77), (cx, cy), tip, 12)
        pygame.draw.circle(surface, (120, 40, 40), (int(tip[0]), int(tip[1])), 14)
        pygame.draw.circle(surface, (0, 0, 0), (cx, cy), 5)


class PendulumVectorEnv(BoxConstrainedVectorEnv):
    """B Pendulum systems in one numpy call: ``gym.make_vec(id, num_envs=B,
    vectorization_mode="vector_entry_point")``; see :mod:`kcpo_gym.envs.vector`."""

    system = SYSTEM
