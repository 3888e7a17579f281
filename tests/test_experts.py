"""Box-DDP experts on the true dynamics: bounds, consistency, optimality, closed loop."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from reference_dynamics import ANALYTIC_IDS, ref_step

import kcpo_gym  # noqa: F401
from kcpo_gym.envs import system
from kcpo_gym.experts import BoxDDPExpert, draw_initial_states
from kcpo_gym.policies import ExpertPolicy


def problems(env_id, n=24, seed=3):
    x0, goal = draw_initial_states(env_id, seed, {"test": n})["test"]
    return x0, goal


def transcription_cost(env_id, x0, u, goal):
    """Cost of applying u [N, T, m] from x0, by the independent transcription, with the
    terminal cost (the state part of c)."""
    env_system = system(env_id)
    out = []
    for i in range(x0.shape[0]):
        x, total = list(x0[i]), 0.0
        g = None if goal is None else list(goal[i])
        for t in range(u.shape[1]):
            x, c = ref_step(env_id, x, list(u[i, t]), g)
            total += c
        total += ref_step(env_id, x, [0.0] * env_system.n_ctrl, g)[1]
        out.append(total)
    return np.array(out)


@pytest.mark.parametrize("env_id", ANALYTIC_IDS)
@pytest.mark.parametrize("box", ["in_dist", "ood"])
def test_plans_feasible_consistent_and_near_the_tight_optimum(env_id, box):
    env_system = system(env_id)
    expert = BoxDDPExpert(env_id, horizon=10)
    x0, goal = problems(env_id)
    lo, hi = getattr(env_system, f"bounds_{box}")
    sol = expert.plan(x0, lo, hi, goal)
    N, T, m, n = x0.shape[0], 10, env_system.n_ctrl, env_system.n_state
    assert sol.x.shape == (N, T + 1, n) and sol.u.shape == (N, T, m)
    assert bool(sol.converged.all()) and bool((sol.kkt_residual <= expert.tol).all())
    u = sol.u.numpy()
    assert (u >= lo).all() and (u <= hi).all()
    np.testing.assert_allclose(sol.x[:, 0].numpy(), x0, atol=1e-12)
    cost = transcription_cost(env_id, x0, u, goal)
    np.testing.assert_allclose(sol.cost.numpy(), cost, rtol=1e-9, atol=1e-9)
    # A tight re-solve (certificate 1e-9) from the plan can lower the cost only a little.
    tight = BoxDDPExpert(env_id, horizon=10, tol=1e-9, max_iter=300)
    with warnings.catch_warnings():  # some elements stall before 1e-9: fine, they stay feasible
        warnings.simplefilter("ignore", RuntimeWarning)
        better = tight.plan(x0, lo, hi, goal, u_init=sol.u)
    gap = (sol.cost.numpy() - better.cost.numpy()) / np.maximum(np.abs(better.cost.numpy()), 1)
    assert (gap >= -1e-9).all() and gap.max() < 1e-4, gap.max()


def test_ood_bounds_bind():
    env_system = system("KCPO/CartpoleSwingUp-v0")
    expert = BoxDDPExpert("KCPO/CartpoleSwingUp-v0")
    x0, _ = problems("KCPO/CartpoleSwingUp-v0")
    sol = expert.plan(x0, *env_system.bounds_ood)
    at_bound = (sol.u.abs() >= env_system.bounds_ood[1][0] - 1e-6).float().mean()
    assert at_bound > 0.1


def test_settings_come_from_the_system():
    for env_id in ANALYTIC_IDS:
        expert = BoxDDPExpert(env_id)
        assert expert.tol == system(env_id).expert_tol
        assert expert.max_iter == system(env_id).expert_max_iter
    assert BoxDDPExpert("KCPO/CartpoleSwingUp-v0").tol == 1e-4  # the paper code's value
    assert BoxDDPExpert("pendulum", tol=1e-6).tol == 1e-6


def test_plan_warm_start_and_per_element_bounds():
    expert = BoxDDPExpert("KCPO/Pendulum-v0")
    x0, _ = problems("KCPO/Pendulum-v0", n=8)
    lo = -np.linspace(0.3, 2.0, 8)[:, None]
    hi = np.linspace(0.5, 2.0, 8)[:, None]
    cold = expert.plan(x0, lo, hi)
    assert (cold.u.numpy() >= lo[:, None]).all() and (cold.u.numpy() <= hi[:, None]).all()
    warm = expert.plan(x0, lo, hi, u_init=cold.u)
    assert (warm.iterations == 0).all()  # the cold plan is already certified
    np.testing.assert_array_equal(warm.u.numpy(), cold.u.numpy())


@pytest.mark.parametrize("kwargs, match", [
    ({"x0": np.zeros((2, 4))}, "x0 must have shape"),
    ({"x0": np.full((2, 3), np.nan)}, "x0 must be finite"),
    ({"u_lower": 1.0, "u_upper": -1.0}, "needs lo < hi"),
    ({"u_lower": np.zeros((3, 1))}, "do not broadcast"),
    ({"u_init": np.zeros((2, 4, 1))}, "u_init must have shape"),
])
def test_plan_bad_input(kwargs, match):
    args = {"x0": np.zeros((2, 3)), "u_lower": -1.0, "u_upper": 1.0} | kwargs
    with pytest.raises(ValueError, match=match):
        BoxDDPExpert("KCPO/Pendulum-v0").plan(**args)


def test_bad_expert_parameters():
    with pytest.raises(ValueError, match="horizon"):
        BoxDDPExpert("KCPO/Pendulum-v0", horizon=0)
    with pytest.raises(ValueError, match="tol"):
        BoxDDPExpert("KCPO/Pendulum-v0", tol=-1)
    with pytest.raises(TypeError, match="max_iter"):
        BoxDDPExpert("KCPO/Pendulum-v0", max_iter=2.5)


@pytest.mark.parametrize("env_id", ANALYTIC_IDS)
def test_closed_loop_expert_policy_in_env(env_id):
    env_system = system(env_id)
    policy = ExpertPolicy(env_id)
    env = gym.make(env_id, constraint_mode="raise", max_episode_steps=40)
    obs, _ = env.reset(seed=0, options={"u_bounds": env_system.bounds_ood})
    policy.reset()
    total = 0.0
    for _ in range(40):
        a = policy.act(obs)
        assert a.dtype == np.float32 and a.shape == (env_system.n_ctrl,)
        obs, r, terminated, truncated, info = env.step(a)  # raise mode: never out of the box
        total += r
        assert bool(policy.last_plan.converged.all())
        if terminated or truncated:
            break
    assert info["violating_steps"] == 0 and truncated
    env.reset(seed=0, options={"u_bounds": env_system.bounds_ood})
    idle = sum(env.step(np.zeros(env_system.n_ctrl, np.float32))[1] for _ in range(40))
    assert total > idle  # better than doing nothing


def test_expert_policy_batched_for_vector_envs():
    vec = gym.make_vec("KCPO/Reacher-v0", num_envs=3, vectorization_mode="vector_entry_point")
    obs, _ = vec.reset(seed=0)
    policy = ExpertPolicy("KCPO/Reacher-v0")
    a = policy.act(obs)
    assert a.shape == (3, 2)
    obs, *_ = vec.step(a)
    warm_before = policy._warm.copy()
    policy.act(obs)  # warm-started from the shifted plan
    assert policy._warm.shape == warm_before.shape
    policy.reset()
    assert policy._warm is None


def test_reacher_expert_equals_the_exact_box_qp():
    """Reacher is linear-quadratic, so Box-DDP's fixed point is the box_lq optimum."""
    from kcpo_gym.control import box_lq

    env_system = system("KCPO/Reacher-v0")
    x0, goal = problems("KCPO/Reacher-v0", n=32)
    lo, hi = env_system.bounds_ood
    sol = BoxDDPExpert("KCPO/Reacher-v0", tol=1e-10).plan(x0, lo, hi, goal)
    dt = env_system.dt
    A = torch.eye(4, dtype=torch.float64)
    A[0, 2] = A[1, 3] = dt
    B = torch.tensor([[dt * dt, 0], [0, dt * dt], [dt, 0], [0, dt]], dtype=torch.float64)
    C, c = env_system.quadratic_cost_terms(torch.as_tensor(goal))
    exact = box_lq(torch.as_tensor(x0), A, B, C, c, torch.as_tensor(lo), torch.as_tensor(hi),
                   C_final=C[:4, :4], c_final=c[:, :4], horizon=10)
    assert exact.converged.all()
    np.testing.assert_allclose(sol.u.numpy(), exact.u.numpy(), atol=1e-6)
