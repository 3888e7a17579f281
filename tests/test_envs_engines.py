"""The physics-engine variants (MuJoCo reacher, pymunk cart-pole): the env contract of the analytic
envs, engine dynamics vs env.step, engine Jacobians, the analytic twin, the expert, the extras."""

import math
import os
import pickle
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest
import torch
from stored_numbers import CROSS_CPU_STEP_ATOL

# The bounds contract is tested by the same functions as for the analytic envs.
from test_envs_api import test_constraint_modes as constraint_modes_contract
from test_envs_api import test_gymnasium_check_env as gym_check_env_contract
from test_envs_api import test_observation_layout as observation_layout_contract
from test_envs_api import test_reset_options as reset_options_contract
from test_envs_api import test_sb3_check_env as sb3_check_env_contract
from test_envs_api import test_seeded_determinism as determinism_contract
from test_envs_api import test_truncation_at_step_limit as truncation_contract
from test_envs_vector import test_identical_to_single_envs as vector_identity_contract

import kcpo_gym  # noqa: F401
from kcpo_gym.envs import rollout, system
from kcpo_gym.envs.engine import EngineSystem
from kcpo_gym.experts import BoxDDPExpert
from kcpo_gym.policies import FeedbackController, RandomPolicy

MUJOCO = "KCPO/ReacherMujoco-v0"
PYMUNK = "KCPO/CartpoleSwingUpPymunk-v0"
ENGINE_IDS = (MUJOCO, PYMUNK)
TWINS = {MUJOCO: "KCPO/Reacher-v0", PYMUNK: "KCPO/CartpoleSwingUp-v0"}


def draw(env_id, n, seed):
    """(x0 [n, n_state], goal [n, n_state] or None) from the env's sampler."""
    drawn = system(env_id).sample_initial_states(n, seed)
    return drawn if system(env_id).goal_conditioned else (drawn, None)


# -- the env contract ----------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", ENGINE_IDS)
@pytest.mark.parametrize("flatten", [False, True])
def test_check_env(env_id, flatten):
    gym_check_env_contract(env_id, flatten)
    sb3_check_env_contract(env_id, flatten)


@pytest.mark.parametrize("env_id", ENGINE_IDS)
@pytest.mark.parametrize("contract", [observation_layout_contract, determinism_contract,
                                      truncation_contract, constraint_modes_contract,
                                      reset_options_contract], ids=lambda f: f.__name__[5:])
def test_bounds_contract(env_id, contract):
    contract(env_id)


@pytest.mark.parametrize("env_id", ENGINE_IDS)
def test_native_vector_env_identical_to_single_envs(env_id):
    vector_identity_contract(env_id, "clip", "float64")
    vector_identity_contract(env_id, "allow", "float32")


@pytest.mark.parametrize("env_id", ENGINE_IDS)
def test_sync_and_async_vector_envs(env_id):
    for vector_cls in (gym.vector.SyncVectorEnv, gym.vector.AsyncVectorEnv):
        envs = vector_cls([lambda: gym.make(env_id) for _ in range(2)])
        obs, _ = envs.reset(seed=0)
        assert obs["state"].shape == (2, system(env_id).n_state)
        for _ in range(3):
            obs, r, term, trunc, info = envs.step(envs.action_space.sample() * 1.5)
        assert r.shape == (2,) and np.isfinite(r).all() and "constraint_violation" in info
        envs.close()


@pytest.mark.parametrize("env_id", ENGINE_IDS)
def test_reward_is_the_stage_cost_and_dynamics_is_env_step(env_id):
    env_system = system(env_id)
    env = gym.make(env_id, obs_dtype="float64")
    obs, _ = env.reset(seed=3)
    goal = obs.get("goal", np.asarray(env_system.goal_values))
    rng = np.random.default_rng(0)
    for _ in range(8):
        x = env.unwrapped.state
        u = rng.uniform(*env_system.bounds_in_dist)
        obs, r, terminated, _, info = env.step(u)
        # bit-identical to the batched engine call on that row (the state is set exactly)
        np.testing.assert_array_equal(obs["state"], env_system.dynamics(x[None], u[None])[0])
        assert r == -env_system.stage_cost(x[None], u[None], goal[None])[0]
        assert not terminated and info["constraint_violation"] == 0.0


@pytest.mark.parametrize("env_id", ENGINE_IDS)
def test_termination_on_a_diverging_state(env_id):
    huge = {MUJOCO: [0.0, 0.0, 1e12, 0.0], PYMUNK: [0.0, 1e308, 0.0, 1.0, 0.0]}[env_id]
    env = gym.make(env_id, obs_dtype="float64")
    env.reset(seed=0, options={"state": huge})
    obs, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
    assert terminated and not truncated and info["diverged"] is True
    assert not np.isfinite(obs["state"]).all()
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(env.action_space.shape))
    # the engine is not poisoned: the next episode steps as a fresh system would
    x0, _ = draw(env_id, 1, 5)
    obs, _ = env.reset(seed=0, options={"state": x0[0]})
    obs, *_ = env.step(np.zeros(env.action_space.shape))
    u0 = np.zeros((1, system(env_id).n_ctrl))
    np.testing.assert_array_equal(obs["state"], system(env_id).dynamics(x0, u0)[0])


@pytest.mark.parametrize("env_id", ENGINE_IDS)
def test_render_rgb_array_headless(env_id):
    kwargs = {"render_backend": "pygame"} if env_id == MUJOCO else {}
    env = gym.make(env_id, render_mode="rgb_array", **kwargs)
    env.reset(seed=0)
    a = env.render()
    env.step(env.action_space.high)
    env.step(env.action_space.high)
    b = env.render()
    assert a.shape == (500, 500, 3) and a.dtype == np.uint8
    assert a.min() < 128 and a.max() == 255
    assert not np.array_equal(a, b)
    env.close()


def test_mujoco_renderer_headless_or_stated_fallback():
    """With MUJOCO_GL=egl MuJoCo's own renderer draws the scene; where no OpenGL context can be
    made, "mujoco" says how to get one and "auto" falls back to the pygame drawing."""
    code = textwrap.dedent(f"""
        import gymnasium as gym, numpy as np, kcpo_gym
        env = gym.make({MUJOCO!r}, render_mode="rgb_array", render_backend="mujoco")
        env.reset(seed=0)
        try:
            a = env.render()
        except RuntimeError as err:
            assert "MUJOCO_GL" in str(err), err
            env = gym.make({MUJOCO!r}, render_mode="rgb_array")
            env.reset(seed=0)
            a = env.render()
            assert env.unwrapped.render_backend == "pygame"
            print("fallback", a.shape)
        else:
            env.step(np.full(2, 4.0, np.float32)); env.step(np.full(2, 4.0, np.float32))
            b = env.render()
            pg = gym.make({MUJOCO!r}, render_mode="rgb_array", render_backend="pygame")
            pg.reset(seed=0)
            assert a.shape == (500, 500, 3) and a.dtype == np.uint8
            assert not np.array_equal(a, b) and not np.array_equal(a, pg.render())
            print("mujoco", a.shape)
        env.close()
    """)
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl", SDL_VIDEODRIVER="dummy")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "(500, 500, 3)" in out.stdout


def test_bad_render_backend():
    with pytest.raises(ValueError, match="render_backend"):
        gym.make(MUJOCO, render_backend="opengl")


# -- the engine systems --------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", ENGINE_IDS)
def test_dynamics_batched_numpy_and_torch(env_id):
    env_system = system(env_id)
    assert not env_system.differentiable
    x, _ = draw(env_id, 40, 1)
    u = np.random.default_rng(1).uniform(*env_system.bounds_in_dist, size=(40, env_system.n_ctrl))
    y = env_system.dynamics(x, u)
    assert y.shape == x.shape and y.dtype == np.float64 and np.isfinite(y).all()
    assert not np.allclose(y, x)
    # rows are independent: any batch composition, leading dims, one row at a time
    np.testing.assert_array_equal(env_system.dynamics(x[::-1], u[::-1]), y[::-1])
    np.testing.assert_array_equal(env_system.dynamics(x.reshape(4, 10, -1),
                                                      u.reshape(4, 10, -1)), y.reshape(4, 10, -1))
    for i in (0, 17):
        np.testing.assert_array_equal(env_system.step_one(tuple(x[i]), list(u[i])), y[i])
        # the fast single-row path is the generic one (dynamics of one row), bit for bit
        assert env_system.step_one(tuple(x[i]), list(u[i])) == \
            EngineSystem.step_one(env_system, tuple(x[i]), list(u[i]))
    # a non-finite row gives NaN, the others are untouched
    xb = x.copy()
    xb[3, 0] = math.nan
    yb = env_system.dynamics(xb, u)
    assert np.isnan(yb[3]).all()
    np.testing.assert_array_equal(np.delete(yb, 3, 0), np.delete(y, 3, 0))
    # torch (CPU, no grad) in -> torch out, same dtype
    yt = env_system.dynamics(torch.from_numpy(x), torch.from_numpy(u))
    assert isinstance(yt, torch.Tensor) and yt.dtype == torch.float64
    np.testing.assert_array_equal(yt.numpy(), y)
    y32 = env_system.dynamics(torch.from_numpy(x).float(), torch.from_numpy(u).float())
    assert y32.dtype == torch.float32
    assert env_system.dynamics(x.astype(np.float32), u.astype(np.float32)).dtype == np.float32
    with pytest.raises(TypeError, match="autograd does not reach"):
        env_system.dynamics(torch.from_numpy(x).requires_grad_(), torch.from_numpy(u))
    with pytest.raises(ValueError, match="shape"):
        env_system.dynamics(x[:, :-1], u)
    with pytest.raises(TypeError, match="numpy array or torch tensor"):
        env_system.dynamics(x.tolist(), u)


@pytest.mark.parametrize("env_id", ENGINE_IDS)
def test_a_diverging_row_does_not_touch_the_others(env_id):
    env_system = system(env_id)
    x, _ = draw(env_id, 6, 2)
    u = np.zeros((6, env_system.n_ctrl))
    alone = env_system.dynamics(x, u)
    x_bad = x.copy()
    x_bad[2] = {MUJOCO: [0.0, 0.0, 1e12, 0.0], PYMUNK: [0.0, 1e308, 0.0, 1.0, 0.0]}[env_id]
    y = env_system.dynamics(x_bad, u)
    assert np.isnan(y[2]).all()
    np.testing.assert_array_equal(np.delete(y, 2, 0), np.delete(alone, 2, 0))
    np.testing.assert_array_equal(env_system.dynamics(x, u), alone)  # and later calls neither


@pytest.mark.parametrize("env_id", ENGINE_IDS)
def test_jacobians_match_finite_differences_of_dynamics(env_id):
    env_system = system(env_id)
    n, m = env_system.n_state, env_system.n_ctrl
    x, _ = draw(env_id, 12, 3)
    u = np.random.default_rng(3).uniform(*env_system.bounds_in_dist, size=(12, m))
    A, B = env_system.jacobians(x, u)
    assert A.shape == (12, n, n) and B.shape == (12, n, m)
    h = 1e-6
    A_fd, B_fd = np.empty_like(A), np.empty_like(B)
    for j in range(n):
        d = np.zeros(n)
        d[j] = h
        A_fd[:, :, j] = (env_system.dynamics(x + d, u) - env_system.dynamics(x - d, u)) / (2 * h)
    for j in range(m):
        d = np.zeros(m)
        d[j] = h
        B_fd[:, :, j] = (env_system.dynamics(x, u + d) - env_system.dynamics(x, u - d)) / (2 * h)
    np.testing.assert_allclose(A, A_fd, atol=1e-6)
    np.testing.assert_allclose(B, B_fd, atol=1e-6)
    assert np.abs(B).max() > 1e-3  # the control moves the state
    At, Bt = env_system.jacobians(torch.from_numpy(x), torch.from_numpy(u))
    assert isinstance(At, torch.Tensor)
    np.testing.assert_array_equal(At.numpy(), A)
    np.testing.assert_array_equal(Bt.numpy(), B)


def test_cartpole_jacobian_reads_the_angle_as_dynamics_does():
    """dynamics reads (cos θ, sin θ) by its direction: the Jacobian has no radial component."""
    env_system = system(PYMUNK)
    x, _ = draw(PYMUNK, 5, 4)
    A, _ = env_system.jacobians(x, np.zeros((5, 1)))
    radial = np.einsum("bij,bj->bi", A[:, :, 2:4], x[:, 2:4])
    np.testing.assert_allclose(radial, 0.0, atol=1e-9)
    scaled = x.copy()
    scaled[:, 2:4] *= 1.0 + 1e-7
    np.testing.assert_allclose(env_system.dynamics(scaled, np.zeros((5, 1))),
                               env_system.dynamics(x, np.zeros((5, 1))), atol=1e-12)


def test_system_pickles_without_its_engine_state():
    env_system = system(PYMUNK)
    x, _ = draw(PYMUNK, 3, 0)
    u = np.ones((3, 1))
    expected = env_system.dynamics(x, u)
    copy = pickle.loads(pickle.dumps(env_system))
    np.testing.assert_array_equal(copy.dynamics(x, u), expected)


def _cartpole_ode(s, force):
    """The analytic model's continuous-time equations (its documented constants), s = (x, ẋ, θ,
    θ̇) [B, 4] -> ds/dt."""
    g, mc, mp, half = 9.8, 1.0, 0.1, 0.5
    total = mc + mp
    _, vel, th, thdot = s.T
    a = (force + mp * half * thdot**2 * np.sin(th)) / total
    thacc = (g * np.sin(th) - np.cos(th) * a) / (half * (4 / 3 - mp * np.cos(th) ** 2 / total))
    return np.stack([vel, a - mp * half * thacc * np.cos(th) / total, thdot, thacc], axis=1)


def test_pymunk_cartpole_follows_the_analytic_twin():
    """Same parameters, another integrator (pymunk substeps vs one explicit Euler step): over
    0.25 s the states stay close and move the same way; and pymunk is the analytic model's
    continuous-time physics (masses, the rod's 4/3 inertia, gravity, signs): much closer to a
    fine RK4 integration of its equations than the analytic Euler step is."""
    engine, analytic = system(PYMUNK), system("KCPO/CartpoleSwingUp-v0")
    x0, _ = draw(PYMUNK, 200, 7)
    u = np.random.default_rng(7).uniform(-10.0, 10.0, size=(5, 200, 1))
    xe, xa = x0, x0
    s = np.stack([x0[:, 0], x0[:, 1], np.arctan2(x0[:, 3], x0[:, 2]), x0[:, 4]], axis=1)
    h = 0.05 / 200
    for t in range(5):
        xe, xa = engine.dynamics(xe, u[t]), analytic.dynamics(xa, u[t])
        for _ in range(200):
            k1 = _cartpole_ode(s, u[t, :, 0])
            k2 = _cartpole_ode(s + h / 2 * k1, u[t, :, 0])
            k3 = _cartpole_ode(s + h / 2 * k2, u[t, :, 0])
            k4 = _cartpole_ode(s + h * k3, u[t, :, 0])
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    exact = np.stack([s[:, 0], s[:, 1], np.cos(s[:, 2]), np.sin(s[:, 2]), s[:, 3]], axis=1)
    gap = np.abs(xe - xa).max(axis=0)
    assert (gap < [0.06, 0.06, 0.12, 0.12, 0.4]).all(), gap
    engine_error = np.abs(xe - exact).max(axis=0)
    assert (engine_error < [0.01, 0.005, 0.02, 0.02, 0.04]).all(), engine_error
    assert (engine_error < 0.3 * np.abs(xa - exact).max(axis=0)).all()
    th0, the, tha = (np.arctan2(s[:, 3], s[:, 2]) for s in (x0, xe, xa))
    for moved_e, moved_a in ((xe[:, 0] - x0[:, 0], xa[:, 0] - x0[:, 0]),
                             (np.angle(np.exp(1j * (the - th0))),
                              np.angle(np.exp(1j * (tha - th0))))):
        clear = np.abs(moved_a) > 0.02
        assert clear.mean() > 0.5
        assert (np.sign(moved_e[clear]) == np.sign(moved_a[clear])).all()
    # the same physics: identical parameters and sampler, so the same constants and cost
    for attr in ("goal_values", "weight_values", "ctrl_penalty", "bounds_in_dist_values",
                 "bounds_ood_values", "dt", "max_episode_steps", "unit_pairs", "sampler"):
        assert getattr(engine, attr) == getattr(analytic, attr), attr


def test_policies_of_the_analytic_twin_run_closed_loop_in_the_engine():
    """Model mismatch: a controller for the analytic cart-pole, evaluated in the pymunk twin
    through rollout (the native vector env) and gym.make_vec."""
    x0, _ = draw(PYMUNK, 8, 11)
    analytic_policy = FeedbackController("KCPO/CartpoleSwingUp-v0")
    res = rollout(PYMUNK, analytic_policy, x0, steps=100)
    twin = rollout("KCPO/CartpoleSwingUp-v0", analytic_policy, x0, steps=100)
    rand = rollout(PYMUNK, RandomPolicy(PYMUNK, seed=0), x0, steps=100)
    assert not res.diverged.any() and (res.violation == 0).all()
    assert res.total_cost.mean() < rand.total_cost.mean()
    assert abs(res.total_cost.mean() - twin.total_cost.mean()) < 0.5 * twin.total_cost.mean()
    vec = gym.make_vec(PYMUNK, num_envs=4, vectorization_mode="vector_entry_point")
    obs, _ = vec.reset(seed=0)
    obs, r, *_ = vec.step(analytic_policy.act(obs))
    assert r.shape == (4,) and np.isfinite(r).all()


# -- the expert on the engine --------------------------------------------------------------------
@pytest.mark.parametrize("env_id", ENGINE_IDS)
def test_expert_plans_on_the_engine_certified_and_cheaper_than_zero_or_random(env_id):
    env_system = system(env_id)
    expert = BoxDDPExpert(env_id, horizon=10)
    assert expert.tol == env_system.expert_tol and "finite differences" in \
        expert.parameters["linearization"]
    x0, goal = draw(env_id, 16, 5)
    rng = np.random.default_rng(5)
    for lo, hi in (env_system.bounds_in_dist, env_system.bounds_ood):
        sol = expert.plan(x0, lo, hi, goal)
        assert bool(sol.converged.all()), sol.kkt_residual
        u = sol.u.numpy()
        assert (u >= lo).all() and (u <= hi).all()
        assert sol.active.float().mean() > 0.1  # the box binds

        def cost_of(controls):
            xs = [x0]
            for t in range(10):
                xs.append(env_system.dynamics(xs[-1], controls[:, t]))
            return expert.plan_cost(torch.from_numpy(np.stack(xs, 1)),
                                    torch.from_numpy(controls),
                                    None if goal is None else torch.from_numpy(goal)).numpy()

        np.testing.assert_allclose(cost_of(u), sol.cost.numpy(), rtol=1e-9)  # replays exactly
        assert (sol.cost.numpy() <= cost_of(np.clip(np.zeros_like(u), lo, hi)) + 1e-9).all()
        for _ in range(5):
            assert (sol.cost.numpy() <= cost_of(rng.uniform(lo, hi, size=u.shape)) + 1e-9).all()


@pytest.mark.parametrize("env_id", ENGINE_IDS)
def test_published_dataset_replays_through_the_engine(env_id):
    import kcpo_gym.data as kd
    from kcpo_gym.experts import dataset_id_for

    env_system = system(env_id)
    with kd.load(dataset_id_for(env_id, 10)) as ds:
        summary = ds.summary()
        for split in ds.splits:
            assert summary[split]["converged_fraction"] >= 0.99, (split, summary[split])
            s = ds[split]
            x, u = s["x"], s["u"]
            for t in range(ds.horizon):
                # the files were written on another CPU model, whose numpy sin/cos can differ
                # from this one's in the last bit (tests/stored_numbers.py)
                np.testing.assert_allclose(x[:, t + 1], env_system.dynamics(x[:, t], u[:, t]),
                                           rtol=CROSS_CPU_STEP_ATOL, atol=CROSS_CPU_STEP_ATOL)
        assert summary["test"]["at_bound_fraction"] > 0.1
        assert summary["test_ood"]["at_bound_fraction"] > summary["test"]["at_bound_fraction"]


# -- the extras ----------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id, engine, extra", [(MUJOCO, "mujoco", "kcpo-gym[mujoco]"),
                                                   (PYMUNK, "pymunk", "kcpo-gym[pymunk]")])
def test_missing_engine_names_the_extra(env_id, engine, extra, monkeypatch):
    monkeypatch.setitem(sys.modules, engine, None)  # `import engine` now raises ImportError
    # ... and the system has not built its engine scratch yet (restored after the test)
    monkeypatch.delitem(system(env_id).__dict__, "_engine_scratch", raising=False)
    for make in (lambda: gym.make(env_id),
                 lambda: gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point"),
                 lambda: system(env_id).dynamics(*(np.zeros((1, k)) for k in (
                     system(env_id).n_state, system(env_id).n_ctrl)))):
        with pytest.raises(gym.error.DependencyNotInstalled, match=extra.replace("[", r"\[")):
            make()


def test_too_old_engine_names_the_extra(monkeypatch):
    import importlib.metadata

    real = importlib.metadata.version
    monkeypatch.setattr(importlib.metadata, "version",
                        lambda name: "7.3.1" if name == "pymunk" else real(name))
    with pytest.raises(gym.error.DependencyNotInstalled,
                       match=r"pymunk>=7\.4\.0, found 7\.3\.1: pip install \"kcpo-gym\[pymunk\]"):
        gym.make(PYMUNK)


def test_kcpo_gym_imports_without_the_engines():
    code = textwrap.dedent(f"""
        import sys
        sys.modules["mujoco"] = None
        sys.modules["pymunk"] = None
        import gymnasium as gym, kcpo_gym
        from kcpo_gym.envs import env_ids, system
        assert {MUJOCO!r} in env_ids() and {PYMUNK!r} in env_ids()
        assert system("cartpole-swingup-pymunk").n_state == 5
        gym.make("KCPO/Pendulum-v0").reset(seed=0)
        for env_id, extra in (({MUJOCO!r}, "mujoco"), ({PYMUNK!r}, "pymunk")):
            try:
                gym.make(env_id)
            except gym.error.DependencyNotInstalled as err:
                assert f"kcpo-gym[{{extra}}]" in str(err), err
            else:
                raise AssertionError("made " + env_id + " without its engine")
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-3000:]
