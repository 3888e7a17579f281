"""Differential-drive robot driving to a goal pose: ``KCPO/DifferentialDrive-v0`` (the paper's
±100 rad/s wheel-speed box) and ``KCPO/DifferentialDrive-v1`` (the same system with a box that
binds; see :class:`DifferentialDriveV1Env`)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from kcpo_gym.envs.base import BoxConstrainedEnv
from kcpo_gym.envs.system import ControlSystem
from kcpo_gym.envs.vector import BoxConstrainedVectorEnv

WHEEL_RADIUS, AXLE_LENGTH, DT = 0.5, 1.0, 0.25
GOAL = (5.0, 5.0, 0.0)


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


def differential_drive_feedback(state: np.ndarray, u_lower: np.ndarray, u_upper: np.ndarray,
                                goal: np.ndarray | None) -> np.ndarray:
    """Go-to-goal: speed ∝ distance·cos(bearing error), turn rate ∝ bearing error. -> [B, 2]."""
    px, py, th = state.T
    gx, gy = GOAL[0], GOAL[1]
    dx, dy = gx - px, gy - py
    dist = np.hypot(dx, dy)
    bearing = np.arctan2(dy, dx)
    err = np.arctan2(np.sin(bearing - th), np.cos(bearing - th))
    v = 1.5 * dist * np.cos(err)
    w = 3.0 * err
    wl = (v - 0.5 * AXLE_LENGTH * w) / WHEEL_RADIUS
    wr = (v + 0.5 * AXLE_LENGTH * w) / WHEEL_RADIUS
    return np.stack([wl, wr], axis=-1)


SYSTEM = ControlSystem(
    env_id="KCPO/DifferentialDrive-v0", short_name="differential-drive", n_state=3, n_ctrl=2,
    dt=DT, max_episode_steps=100, state_labels=("x", "y", "θ"), ctrl_labels=("ω_l", "ω_r"),
    step_fn=differential_drive_dynamics, goal_values=GOAL,
    weight_values=(1.0, 1.0, 0.1), ctrl_penalty=1e-4,
    bounds_in_dist_values=(-100.0, 100.0), bounds_ood_values=(-80.0, 80.0),
    sampler=sample_differential_drive_states, feedback_law=differential_drive_feedback,
    # The paper's code gives no tolerance here. This problem is ill-conditioned (ρ = 1e-4 on a
    # ±100 box): at a certificate of 1e-4 plans lie up to 14 from the optimum (cost gap 0.3%),
    # at 1e-6 within 0.013.
    expert_tol=1e-6, expert_max_iter=500, mpc_horizon=20, success_cost=0.05,
)


class DifferentialDriveEnv(BoxConstrainedEnv):
    """Drive a two-wheeled robot to the pose (5, 5, 0) with box-limited wheel speeds.

    ## Description
    A unicycle-like robot with wheel radius R = 0.5 and axle length L = 1 is driven by its left
    and right wheel speeds. The speed box changes from episode to episode and is observed. The
    state is integrated (the paper's code returned only the displacement).

    ## Dynamics
    Explicit Euler with dt = 0.25::

        x' = x + dt (R/2)(ω_l + ω_r) cos θ,   y' = y + dt (R/2)(ω_l + ω_r) sin θ,
        θ' = θ + dt (R/L)(ω_r − ω_l)

    ## Action Space
    ``Box(lo, hi, (2,), float32)``: wheel speeds (ω_l, ω_r); default box (−100, 100).

    ## Observation Space
    ``Dict(state=Box(3), u_lower=Box(2), u_upper=Box(2))``: state (x, y, θ) and the box.

    ## Rewards
    −c(x_t, u_t), c(x, u) = ½ Σᵢ wᵢ (xᵢ − goalᵢ)² + ½ ρ ‖u‖², goal (5, 5, 0), w = (1, 1, 0.1),
    ρ = 1e-4.

    ## Starting State
    x, y ~ U(−5, 5), θ ~ U(−2π, 2π).

    ## Episode End
    Truncation after 100 steps; termination only on a non-finite state (``info["diverged"]``).
    An episode counts as a success when ½ Σ wᵢ (xᵢ − goalᵢ)² ≤ 0.05 at its end (within about
    0.3 of the goal position).

    ## Bounds
    In-distribution (−100, 100), out-of-distribution (−80, 80), per wheel.

    ## Arguments
    See :class:`~kcpo_gym.envs.base.BoxConstrainedEnv`.

    ## Version History
    * v0: initial version.
    """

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


class DifferentialDriveVectorEnv(BoxConstrainedVectorEnv):
    """B DifferentialDrive systems in one numpy call: ``gym.make_vec(id, num_envs=B,
    vectorization_mode="vector_entry_point")``; see :mod:`kcpo_gym.envs.vector`."""

    system = SYSTEM


#: ``KCPO/DifferentialDrive-v1``: v0's system (its step function, cost, goal, sampler and feedback
#: law, the same objects) with a wheel-speed box that binds and the expert settings that suit it.
SYSTEM_V1 = dataclasses.replace(
    SYSTEM, env_id="KCPO/DifferentialDrive-v1", short_name="differential-drive-v1",
    bounds_in_dist_values=(-3.0, 3.0), bounds_ood_values=(-1.5, 1.5),
    # v0's 1e-6 was set for ρ = 1e-4 on a ±100 box (the certificate scales by 1 + |bound|). On
    # the ±3 box a T=10 plan at 1e-5 lies within 1.4e-3 of a 1e-10 re-solve (cost gap 9e-10;
    # at 1e-4: 1.7e-2 and 2e-7), as close as the other envs' labels.
    expert_tol=1e-5,
)


class DifferentialDriveV1Env(DifferentialDriveEnv):
    """``KCPO/DifferentialDrive-v1``: :class:`DifferentialDriveEnv` with a wheel-speed box that
    binds.

    ## Description
    Every equation, the cost, the goal, the initial-state sampler and the feedback controller are
    v0's (one definition: the same step function and system fields). Only the boxes and the
    expert tolerance change. With v0's ±100 rad/s (v ≤ 50 m/s, 12.5 m a step) the expert reaches
    the goal in two steps and the box barely matters; at ±3 rad/s (v ≤ 1.5 m/s, 0.375 m a step)
    the robot needs tens of steps and drives at its limits.

    ## Action Space
    ``Box(lo, hi, (2,), float32)``: wheel speeds (ω_l, ω_r); default box (−3, 3).

    ## Bounds
    In-distribution (−3, 3), out-of-distribution (−1.5, 1.5), per wheel.

    ## Expert
    Box-DDP tolerance 1e-5 (v0: 1e-6, set for a ±100 box); the MPC reference's horizon stays
    v0's H = 20 (``differential-drive-v1/mpc-H20-T10-v0`` is labelled by it).

    ## Version History
    * v0: the paper's system and boxes, in-dist (−100, 100), OOD (−80, 80) rad/s.
    * v1: the same system with in-dist (−3, 3) and OOD (−1.5, 1.5) rad/s, where the box binds.
      Measured with the H = 20 Box-DDP MPC in closed loop on 100 episodes from the sampler's
      starts (the train starts of ``differential-drive-v1/mpc-H20-T10-v0``), in-dist / OOD:
      success 100% / 100%, a median of 25 / 50 steps to reach the goal, and 72% / 67% of the
      controls at a bound over each episode's first 20 steps (``benchmarks/datasets.py
      --mpc``; the criteria: a median of >= 20 steps and >= 40% at a bound).

    See :class:`DifferentialDriveEnv` for the dynamics, observation, reward, start and end.
    """

    system = SYSTEM_V1


class DifferentialDriveV1VectorEnv(BoxConstrainedVectorEnv):
    """B DifferentialDrive-v1 systems in one numpy call: ``gym.make_vec(
    "KCPO/DifferentialDrive-v1", num_envs=B, vectorization_mode="vector_entry_point")``; see
    :mod:`kcpo_gym.envs.vector`."""

    system = SYSTEM_V1
