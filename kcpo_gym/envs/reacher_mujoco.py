"""Goal-conditioned planar 2-link arm on the MuJoCo physics engine, ``KCPO/ReacherMujoco-v0``.

The arm is an MJCF model shipped in the package (``kcpo_gym/envs/assets/reacher_mujoco.xml``):
torque-driven hinges, joint damping, link inertia and Coriolis coupling, so it is its own system
(torques, not the analytic Reacher's joint accelerations) with its own boxes and datasets. Needs
the ``mujoco`` extra (``pip install "kcpo-gym[mujoco]"``).
"""

from __future__ import annotations

import math
import os
import sys
import warnings
from dataclasses import dataclass
from importlib import resources
from typing import Any

import gymnasium as gym
import numpy as np

from kcpo_gym.envs.engine import EngineSystem
from kcpo_gym.envs.reacher import ReacherEnv, sample_reacher_states
from kcpo_gym.envs.vector import BoxConstrainedVectorEnv

DT = 0.05
SUBSTEPS = 5  #: MuJoCo steps of 0.01 s (the MJCF timestep) per env step
MODEL_FILE = "reacher_mujoco.xml"
#: Relative step of MuJoCo's centred finite differences (``mjd_transitionFD``).
FD_EPS = 1e-6
RENDER_BACKENDS = ("auto", "mujoco", "pygame")


class _MujocoScratch:
    """The compiled model and the MjData the system steps (one per use, reused)."""

    def __init__(self, mujoco: Any):
        self.mujoco = mujoco
        path = resources.files("kcpo_gym.envs") / "assets" / MODEL_FILE
        with resources.as_file(path) as file:
            self.model = model = mujoco.MjModel.from_xml_path(str(file))
        if abs(model.opt.timestep * SUBSTEPS - DT) > 1e-12:
            raise RuntimeError(f"{MODEL_FILE}: timestep {model.opt.timestep} x {SUBSTEPS} "
                               f"substeps != dt {DT}")
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.n_full = mujoco.mj_stateSize(model, self.spec)
        if (model.nq, model.nv, model.nu, model.na) != (2, 2, 2, 0) or \
                self.n_full != 1 + model.nq + model.nv:
            raise RuntimeError(f"{MODEL_FILE}: unexpected model sizes")
        self.roll_data = mujoco.MjData(model)
        self.one_data = mujoco.MjData(model)
        self.fd_data = mujoco.MjData(model)
        from mujoco import rollout

        self.rollout = rollout.rollout
        # The time after one env step from t = 0. MuJoCo resets a simulation it finds unstable
        # (NaN, inf or huge values), which restarts the clock: a step that ends at another
        # time diverged.
        d = mujoco.MjData(model)
        mujoco.mj_step(model, d, nstep=SUBSTEPS)
        self.step_time = float(d.time)
        # ... and one that raised MuJoCo's bad-value warnings (checked on the single-step path,
        # where a reset in the first substep would still end at step_time).
        warning = mujoco.mjtWarning
        self.bad_value_warnings = tuple(int(w) for w in (
            warning.mjWARN_BADQPOS, warning.mjWARN_BADQVEL, warning.mjWARN_BADQACC))

    def step_batch(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x [K, 4], u [K, 2] -> x' [K, 4] by ``mujoco.rollout`` (NaN rows where it diverged)."""
        K = x.shape[0]
        initial = np.zeros((K, self.n_full))
        initial[:, 1:] = x  # (time = 0, qpos, qvel)
        states, _ = self.rollout(self.model, self.roll_data, initial, u[:, None, :],
                                 nstep=SUBSTEPS)
        last = states[:, -1]
        out = last[:, 1:].copy()
        out[last[:, 0] != self.step_time] = np.nan
        return out

    def step_one(self, x: tuple[float, ...], u: Any) -> tuple[float, ...]:
        d = self.one_data
        warnings = [d.warning[i] for i in self.bad_value_warnings]
        for w in warnings:
            w.number = 0
        d.time = 0.0
        d.qpos[:] = x[:2]
        d.qvel[:] = x[2:]
        d.ctrl[:] = u
        self.mujoco.mj_step(self.model, d, nstep=SUBSTEPS)
        if d.time != self.step_time or any(w.number for w in warnings):
            return (math.nan,) * 4
        return (*d.qpos.tolist(), *d.qvel.tolist())

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Chain of ``mjd_transitionFD`` (centred) over the substeps: for x_{k+1} = f(x_k, u),
        A = A_S ⋯ A_1 and B = Σ_k A_S ⋯ A_{k+1} B_k. x [K, 4], u [K, 2]."""
        mujoco, model, d = self.mujoco, self.model, self.fd_data
        K = x.shape[0]
        A_out, B_out = np.empty((K, 4, 4)), np.empty((K, 4, 2))
        A_sub, B_sub = np.zeros((4, 4)), np.zeros((4, 2))
        for k in range(K):
            d.time = 0.0
            d.qpos[:] = x[k, :2]
            d.qvel[:] = x[k, 2:]
            d.ctrl[:] = u[k]
            A, B = np.eye(4), np.zeros((4, 2))
            for _ in range(SUBSTEPS):
                mujoco.mjd_transitionFD(model, d, FD_EPS, True, A_sub, B_sub, None, None)
                A = A_sub @ A
                B = A_sub @ B + B_sub
                mujoco.mj_step(model, d)
            A_out[k], B_out[k] = A, B
        return A_out, B_out


@dataclass(frozen=True, eq=False)
class MujocoReacherSystem(EngineSystem):
    """The MJCF arm stepped by MuJoCo; state (θ₁, θ₂, θ̇₁, θ̇₂) = (qpos, qvel), u = ctrl
    (the motors' torques, gear 1)."""

    def scratch(self) -> _MujocoScratch:
        """The compiled model and its scratch data (built on first use)."""
        return self._scratch("mujoco", lambda: _MujocoScratch(self.require_engine()))

    def _step_batch(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.scratch().step_batch(x, u)

    def step_one(self, x: tuple[float, ...], u: Any) -> tuple[float, ...]:
        """One step on Python floats, exactly :meth:`dynamics` of that row."""
        scratch = self.scratch()
        with self._lock:
            return scratch.step_one(x, u)

    def _jacobians_batch(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.scratch().jacobians(x, u)


#: Joint-space PD gains of the feedback controller (torques).
PD_GAINS = ((8.0, 2.0), (8.0, 1.5))


def reacher_mujoco_feedback(state: np.ndarray, u_lower: np.ndarray, u_upper: np.ndarray,
                            goal: np.ndarray | None) -> np.ndarray:
    """Joint-space PD torques towards the goal angles. state, goal [B, 4] -> [B, 2]."""
    kp, kd = np.array(PD_GAINS[0]), np.array(PD_GAINS[1])
    return -kp * (state[:, :2] - goal[:, :2]) - kd * state[:, 2:]


SYSTEM = MujocoReacherSystem(
    env_id="KCPO/ReacherMujoco-v0", short_name="reacher-mujoco", n_state=4, n_ctrl=2, dt=DT,
    max_episode_steps=100, state_labels=("θ₁", "θ₂", "θ̇₁", "θ̇₂"), ctrl_labels=("τ₁", "τ₂"),
    step_fn=None, goal_values=(0.0, 0.0, 0.0, 0.0), weight_values=(1.0, 1.0, 0.1, 0.1),
    ctrl_penalty=1e-3, bounds_in_dist_values=(-4.0, 4.0), bounds_ood_values=(-2.0, 2.0),
    sampler=sample_reacher_states, goal_conditioned=True, feedback_law=reacher_mujoco_feedback,
    expert_tol=1e-3, expert_max_iter=500, success_cost=0.02,
    mpc_horizon=None,  # no long-horizon MPC reference through the engine (too slow)
    twin_of=None,  # nobody's twin: torques, where Reacher-v0's controls are accelerations
    engine="mujoco", engine_min_version="3.1.6", extra="mujoco", substeps=SUBSTEPS,
)


def _headless_without_gl() -> bool:
    """Linux without a display and no headless MuJoCo backend chosen (MUJOCO_GL)."""
    backend = os.environ.get("MUJOCO_GL", "").lower()
    return sys.platform.startswith("linux") and backend in ("", "glfw") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class ReacherMujocoEnv(ReacherEnv):
    """Move a torque-driven MuJoCo arm to a goal configuration under a per-episode torque box.

    ## Description
    A planar two-link arm in MJCF (shipped with the package): two hinge joints about the
    vertical axis, each link a 1 m, 1 kg capsule, joint damping 0.1 N·m·s/rad, a motor on each
    joint with no ctrlrange of its own (the env enforces the episode's box). The goal angles are
    drawn per episode and observed, as in ``KCPO/Reacher-v0``, but the control is the joint
    torques of a real rigid-body arm (inertia, Coriolis coupling, damping), so the box binds
    differently. Needs ``pip install "kcpo-gym[mujoco]"``.

    ## Dynamics
    One env step (dt = 0.05) is 5 MuJoCo steps of 0.01 s (semi-implicit Euler) with the
    torques held. The MuJoCo state is set exactly from x at every step (qpos = (θ₁, θ₂),
    qvel = (θ̇₁, θ̇₂), time 0; contacts are disabled, so no solver warm start carries over):
    x' depends on (x, u) only, and ``system.dynamics`` (``mujoco.rollout``) gives exactly what
    ``step`` gives. ``system.jacobians`` chains MuJoCo's centred ``mjd_transitionFD`` over the
    5 substeps. A step MuJoCo finds unstable (NaN, inf or huge values; MuJoCo then resets its
    data) gives a NaN state: the episode terminates (``info["diverged"]``).

    ## Action Space
    ``Box(lo, hi, (2,), float32)``: joint torques (τ₁, τ₂) in N·m; default box (−4, 4).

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
    In-distribution (−4, 4) N·m, out-of-distribution (−2, 2) N·m, per joint: the Box-DDP expert
    (T = 10) has 52% of its controls at a bound with the in-distribution box and 70% with the
    out-of-distribution one (test splits of ``reacher-mujoco/boxddp-T10-v0``).

    ## Arguments
    See :class:`~kcpo_gym.envs.base.BoxConstrainedEnv`: ``u_bounds``, ``u_bounds_sampler``,
    ``constraint_mode``, ``flatten``, ``render_mode``, ``obs_dtype``; and ``render_backend``:
    ``"mujoco"`` (MuJoCo's own renderer; headless it needs ``MUJOCO_GL=egl`` or ``osmesa`` set
    before mujoco is imported), ``"pygame"`` (a 2-D drawing), or ``"auto"`` (default: MuJoCo's
    renderer when it can open an OpenGL context, else pygame, with a warning).

    ## Version History
    * v0: initial version.
    """

    system = SYSTEM

    def __init__(self, *args: Any, render_backend: str = "auto", **kwargs: Any):
        self.system.require_engine()  # the extra's error before anything else
        if render_backend not in RENDER_BACKENDS:
            raise ValueError(f"{self.system.env_id}: render_backend must be one of "
                             f"{RENDER_BACKENDS}, got {render_backend!r}")
        super().__init__(*args, **kwargs)
        self.render_backend = render_backend
        self._renderer = None
        self._render_data = None

    def _mujoco_renderer(self):
        """MuJoCo's renderer, or None where it cannot run ("auto" falls back to pygame)."""
        if self._renderer is None and self.render_backend != "pygame":
            mujoco = self.system.require_engine()
            model = self.system.scratch().model
            if self.render_backend == "auto" and _headless_without_gl():
                self.render_backend = "pygame"
                gym.logger.warn(f"{self.system.env_id}: no display and MUJOCO_GL unset: "
                                "drawing with pygame (set MUJOCO_GL=egl or osmesa for "
                                "MuJoCo's renderer)")
                return None
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    self._renderer = mujoco.Renderer(model, self.screen_size, self.screen_size)
            except Exception as err:  # no OpenGL context of any kind
                if self.render_backend == "mujoco":
                    raise RuntimeError(f"{self.system.env_id}: MuJoCo's renderer cannot run "
                                       f"here ({err}); headless, set MUJOCO_GL=egl or osmesa "
                                       f"before importing mujoco, or use "
                                       f"render_backend='pygame'") from err
                self.render_backend = "pygame"
                gym.logger.warn(f"{self.system.env_id}: MuJoCo's renderer is unavailable "
                                f"({err}); drawing with pygame")
                return None
            self._render_data = mujoco.MjData(model)
        return self._renderer

    def _draw(self, surface, pygame) -> None:
        renderer = self._mujoco_renderer()
        if renderer is None:
            super()._draw(surface, pygame)
            return
        mujoco, model, d = self.system.require_engine(), self.system.scratch().model, \
            self._render_data
        d.qpos[:] = self._x[:2]
        d.qvel[:] = self._x[2:]
        g1, g2 = self._goal[0], self._goal[1]
        d.mocap_pos[0] = (math.cos(g1) + math.cos(g1 + g2), math.sin(g1) + math.sin(g1 + g2), 0.0)
        mujoco.mj_forward(model, d)
        renderer.update_scene(d, camera="top")
        image = renderer.render()  # [H, W, 3] uint8
        pygame.surfarray.blit_array(surface, np.ascontiguousarray(image.transpose(1, 0, 2)))

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()


class ReacherMujocoVectorEnv(BoxConstrainedVectorEnv):
    """B MuJoCo arms per ``mujoco.rollout`` call: ``gym.make_vec(id, num_envs=B,
    vectorization_mode="vector_entry_point")``; see :mod:`kcpo_gym.envs.vector`."""

    system = SYSTEM

    def __init__(self, *args: Any, render_backend: str = "auto", **kwargs: Any):
        # render_backend is accepted (and unused: the vector env does not render) so that
        # gym.make_vec takes the single env's kwargs.
        self.system.require_engine()
        super().__init__(*args, **kwargs)
