"""Goal-conditioned planar 2-link reacher, ``KCPO/Reacher-v0``."""

from __future__ import annotations

from typing import Any

import numpy as np

from kcpo_gym.envs.base import BoxConstrainedEnv
from kcpo_gym.envs.system import ControlSystem
from kcpo_gym.envs.vector import BoxConstrainedVectorEnv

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


def reacher_feedback(state: np.ndarray, u_lower: np.ndarray, u_upper: np.ndarray,
                     goal: np.ndarray | None) -> np.ndarray:
    """Joint-space PD towards the goal angles. state, goal [B, 4] -> [B, 2]."""
    return -2.0 * (state[:, :2] - goal[:, :2]) - 2.5 * state[:, 2:]


SYSTEM = ControlSystem(
    env_id="KCPO/Reacher-v0", short_name="reacher", n_state=4, n_ctrl=2, dt=DT,
    max_episode_steps=100, state_labels=("θ₁", "θ₂", "θ̇₁", "θ̇₂"), ctrl_labels=("α₁", "α₂"),
    step_fn=reacher_dynamics, goal_values=(0.0, 0.0, 0.0, 0.0),
    weight_values=(1.0, 1.0, 0.1, 0.1), ctrl_penalty=1e-3,
    bounds_in_dist_values=(-1.0, 1.0), bounds_ood_values=(-0.5, 0.5),
    sampler=sample_reacher_states, goal_conditioned=True, feedback_law=reacher_feedback,
    expert_tol=1e-3, expert_max_iter=500, mpc_horizon=40, success_cost=0.02,
)


class ReacherEnv(BoxConstrainedEnv):
    """Move a planar 2-link arm to a goal configuration with box-limited joint accelerations.

    ## Description
    Each joint is a double integrator driven by its acceleration; the goal angles are drawn per
    episode and observed. The acceleration box changes from episode to episode and is observed.
    (The links, of length 1, are only drawn: the dynamics are in joint space.)

    ## Dynamics
    Semi-implicit Euler with dt = 0.05, per joint: θ̇' = θ̇ + dt u,  θ' = θ + dt θ̇'.

    ## Action Space
    ``Box(lo, hi, (2,), float32)``: joint accelerations (α₁, α₂); default box (−1, 1).

    ## Observation Space
    ``Dict(state=Box(4), u_lower=Box(2), u_upper=Box(2), goal=Box(4))``: state (θ₁, θ₂, θ̇₁, θ̇₂),
    the episode's box and the goal state (goal angles, zero velocities).

    ## Rewards
    −c(x_t, u_t), c(x, u) = ½ Σᵢ wᵢ (xᵢ − goalᵢ)² + ½ ρ ‖u‖², w = (1, 1, 0.1, 0.1), ρ = 1e-3.

    ## Starting State
    θ ~ U(−π, π), θ̇ ~ U(−1, 1); goal angles ~ U(−2, 2) with zero velocity.
    ``reset(options={"state": ..., "goal": ...})`` sets either exactly.

    ## Episode End
    Truncation after 100 steps; termination only on a non-finite state (``info["diverged"]``).
    An episode counts as a success when ½ Σ wᵢ (xᵢ − goalᵢ)² ≤ 0.02 at its end (both joints
    within about 0.14 rad of the goal, slow).

    ## Bounds
    In-distribution (−1, 1), out-of-distribution (−0.5, 0.5), per joint.

    ## Arguments
    See :class:`~kcpo_gym.envs.base.BoxConstrainedEnv`.

    ## Version History
    * v0: initial version.
    """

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


class ReacherVectorEnv(BoxConstrainedVectorEnv):
    """B Reacher systems in one numpy call: ``gym.make_vec(id, num_envs=B,
    vectorization_mode="vector_entry_point")``; see :mod:`kcpo_gym.envs.vector`."""

    system = SYSTEM
