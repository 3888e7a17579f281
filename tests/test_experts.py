"""Box-DDP experts on the true dynamics: bounds, consistency, optimality checks, closed loop."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import kcpo_gym  # noqa: F401
from kcpo_gym.envs import ENV_IDS, system
from kcpo_gym.experts import BoxDDPExpert, draw_initial_states


def problems(env_id, n=24, seed=3):
    x0, goal = draw_initial_states(env_id, seed, {"test": n})["test"]
    return x0, goal


def rollout_cost(expert, x0, u, goal):
    """The env cost of applying u [N, T, m] from x0 with the true dynamics (independent path)."""
    sys = expert.system
    xs = [torch.as_tensor(x0)]
    for t in range(u.shape[1]):
        xs.append(sys.dynamics(xs[-1], u[:, t]))
    X = torch.stack(xs, 1)
    g = None if goal is None else torch.as_tensor(goal)
    return expert.plan_cost(X, u, g)


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("box", ["in_dist", "ood"])
def test_plans_feasible_consistent_and_no_worse_than_alternatives(env_id, box):
    sys = system(env_id)
    expert = BoxDDPExpert(env_id, horizon=10)
    x0, goal = problems(env_id)
    lo, hi = getattr(sys, f"bounds_{box}")
    sol = expert.plan(x0, lo, hi, goal)
    N, T, m, n = x0.shape[0], 10, sys.n_ctrl, sys.n_state
    assert sol.x.shape == (N, T + 1, n) and sol.u.shape == (N, T, m)
    assert sol.cost.shape == (N,) and sol.converged.shape == (N,) and sol.iterations.shape == (N,)
    assert sol.converged.float().mean() >= 0.95
    u = sol.u.detach()
    assert (u >= torch.as_tensor(lo) - 1e-9).all() and (u <= torch.as_tensor(hi) + 1e-9).all()
    np.testing.assert_allclose(sol.x[:, 0].detach().numpy(), x0, atol=1e-12)
    for t in range(T):  # returned states follow the true dynamics
        nxt = sys.dynamics(sol.x[:, t].detach(), u[:, t])
        np.testing.assert_allclose(sol.x[:, t + 1].detach().numpy(), nxt.numpy(), atol=1e-8)
    np.testing.assert_allclose(sol.cost.detach().numpy(),
                               rollout_cost(expert, x0, u, goal).numpy(), rtol=1e-9)
    zero = rollout_cost(expert, x0, torch.zeros(N, T, m, dtype=torch.float64).clamp(
        torch.as_tensor(lo), torch.as_tensor(hi)), goal)
    assert (sol.cost <= zero + 1e-6).all()
    rng = np.random.default_rng(0)
    for _ in range(20):
        rand = torch.as_tensor(rng.uniform(lo, hi, size=(N, T, m)))
        assert (sol.cost <= rollout_cost(expert, x0, rand, goal) + 1e-6).all()


def test_ood_bounds_bind():
    sys = system("KCPO/CartpoleSwingUp-v0")
    expert = BoxDDPExpert("KCPO/CartpoleSwingUp-v0")
    x0, _ = problems("KCPO/CartpoleSwingUp-v0")
    sol = expert.plan(x0, *sys.bounds_ood)
    at_bound = (sol.u.abs() >= sys.bounds_ood[1][0] - 1e-6).float().mean()
    assert at_bound > 0.1


def test_plan_warm_start_and_per_element_bounds():
    expert = BoxDDPExpert("KCPO/Pendulum-v0")
    x0, _ = problems("KCPO/Pendulum-v0", n=8)
    lo = -np.linspace(0.3, 2.0, 8)[:, None]
    hi = np.linspace(0.5, 2.0, 8)[:, None]
    cold = expert.plan(x0, lo, hi)
    assert (cold.u >= torch.as_tensor(lo)[:, None] - 1e-9).all()
    assert (cold.u <= torch.as_tensor(hi)[:, None] + 1e-9).all()
    warm = expert.plan(x0, lo, hi, u_init=cold.u)
    assert (warm.iterations <= cold.iterations).all()
    np.testing.assert_allclose(warm.cost.numpy(), cold.cost.numpy(), rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("kwargs, match", [
    ({"x0": np.zeros((2, 4))}, "x0 must have shape"),
    ({"x0": np.full((2, 3), np.nan)}, "x0 contains NaN"),
    ({"u_lower": 1.0, "u_upper": -1.0}, "u_lower must be < u_upper"),
    ({"u_lower": np.zeros((3, 1))}, "u_lower has batch size 3"),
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


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_closed_loop_act_in_env(env_id):
    sys = system(env_id)
    expert = BoxDDPExpert(env_id)
    env = gym.make(env_id, constraint_mode="raise", max_episode_steps=40)
    obs, _ = env.reset(seed=0, options={"u_bounds": sys.bounds_ood})
    expert.reset()
    total = 0.0
    for _ in range(40):
        a = expert.act(obs)
        assert a.dtype == np.float32 and a.shape == (sys.n_ctrl,)
        obs, r, terminated, truncated, info = env.step(a)  # raise mode: never out of the box
        total += r
        if terminated or truncated:
            break
    assert info["violating_steps"] == 0 and truncated
    # better than doing nothing
    env.reset(seed=0, options={"u_bounds": sys.bounds_ood})
    idle = sum(env.step(np.zeros(sys.n_ctrl, np.float32))[1] for _ in range(40))
    assert total > idle


def test_act_batched_for_vector_envs():
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("KCPO/Reacher-v0") for _ in range(3)])
    obs, _ = envs.reset(seed=0)
    expert = BoxDDPExpert("KCPO/Reacher-v0")
    a = expert.act(obs)
    assert a.shape == (3, 2)
    obs, *_ = envs.step(a)
    envs.close()


def test_reacher_expert_equals_the_exact_box_qp():
    """Reacher is linear-quadratic, so Box-DDP's fixed point is the box_lq optimum."""
    from kcpo_gym.control import box_lq

    sys = system("KCPO/Reacher-v0")
    x0, goal = problems("KCPO/Reacher-v0", n=32)
    lo, hi = sys.bounds_ood
    sol = BoxDDPExpert("KCPO/Reacher-v0", tol=1e-10).plan(x0, lo, hi, goal)
    dt = sys.dt
    A = torch.eye(4, dtype=torch.float64)
    A[0, 2] = A[1, 3] = dt
    B = torch.tensor([[dt * dt, 0], [0, dt * dt], [dt, 0], [0, dt]], dtype=torch.float64)
    C, c = sys.quadratic_cost_terms(torch.as_tensor(goal))
    exact = box_lq(torch.as_tensor(x0), A, B, C, c, torch.as_tensor(lo), torch.as_tensor(hi),
                   C_final=C[:4, :4], c_final=c[:, :4], horizon=10)
    assert exact.converged.all()
    np.testing.assert_allclose(sol.u.numpy(), exact.u.numpy(), atol=1e-6)
