"""The env modules' dynamics and costs against independent transcriptions of SPEC §2."""

import math

import numpy as np
import pytest
import torch

import kcpo_gym  # noqa: F401  (registers the envs)
from kcpo_gym.envs import ENV_IDS, system


# -- independent reference implementations, one system, plain Python math ----------------------
def ref_pendulum(x, u):
    g, m, l, dt = 10.0, 1.0, 1.0, 0.05
    th = math.atan2(x[1], x[0])
    thdot = x[2] + dt * (3 * g / (2 * l) * math.sin(th) + 3 * u[0] / (m * l * l))
    th = th + dt * thdot
    return [math.cos(th), math.sin(th), thdot]


def ref_cartpole(x, u):
    g, mc, mp, l, dt = 9.8, 1.0, 0.1, 0.5, 0.05
    M = mc + mp
    pos, vel, th, thdot = x[0], x[1], math.atan2(x[3], x[2]), x[4]
    a = (u[0] + mp * l * thdot**2 * math.sin(th)) / M
    thacc = (g * math.sin(th) - math.cos(th) * a) / (l * (4 / 3 - mp * math.cos(th) ** 2 / M))
    xacc = a - mp * l * thacc * math.cos(th) / M
    pos, vel, th, thdot = pos + dt * vel, vel + dt * xacc, th + dt * thdot, thdot + dt * thacc
    return [pos, vel, math.cos(th), math.sin(th), thdot]


def ref_reacher(x, u):
    dt = 0.05
    w1, w2 = x[2] + dt * u[0], x[3] + dt * u[1]
    return [x[0] + dt * w1, x[1] + dt * w2, w1, w2]


def ref_diffdrive(x, u):
    R, L, dt = 0.5, 1.0, 0.25
    v = R / 2 * (u[0] + u[1])
    return [x[0] + dt * v * math.cos(x[2]), x[1] + dt * v * math.sin(x[2]),
            x[2] + dt * R / L * (u[1] - u[0])]


REFERENCE = {
    "KCPO/Pendulum-v0": (ref_pendulum, [1, 0, 0], [1, 1, 0.1], 1e-3, (-2, 2), (-1, 1), 3, 1),
    "KCPO/CartpoleSwingUp-v0": (ref_cartpole, [0, 0, 1, 0, 0], [0.1, 0.1, 1, 1, 0.1], 1e-3,
                                (-10, 10), (-5, 5), 5, 1),
    "KCPO/Reacher-v0": (ref_reacher, [0, 0, 0, 0], [1, 1, 0.1, 0.1], 1e-3, (-1, 1), (-0.5, 0.5),
                        4, 2),
    "KCPO/DifferentialDrive-v0": (ref_diffdrive, [5, 5, 0], [1, 1, 0.1], 1e-4, (-100, 100),
                                  (-80, 80), 3, 2),
}
DT = {"KCPO/Pendulum-v0": 0.05, "KCPO/CartpoleSwingUp-v0": 0.05, "KCPO/Reacher-v0": 0.05,
      "KCPO/DifferentialDrive-v0": 0.25}


def ref_cost(x, u, goal, w, rho):
    return 0.5 * sum(wi * (xi - gi) ** 2 for xi, gi, wi in zip(x, goal, w)) + \
        0.5 * rho * sum(ui * ui for ui in u)


def random_xu(env_id, rng, B):
    sys = system(env_id)
    x = sys.sample_initial_states(B, rng)
    if sys.goal_conditioned:
        x = x[0]
    lo, hi = sys.bounds_in_dist
    u = rng.uniform(1.5 * lo, 1.5 * hi, size=(B, sys.n_ctrl))
    return x, u


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_system_attributes(env_id):
    ref, goal, w, rho, ind, ood, n, m = REFERENCE[env_id]
    sys = system(env_id)
    assert (sys.n_state, sys.n_ctrl, sys.max_episode_steps) == (n, m, 100)
    assert sys.dt == DT[env_id]
    assert sys.goal.tolist() == goal and sys.weights.tolist() == w
    assert sys.ctrl_penalty == rho
    assert isinstance(sys.goal, torch.Tensor) and isinstance(sys.weights, torch.Tensor)
    for (lo, hi), box in ((sys.bounds_in_dist, ind), (sys.bounds_ood, ood)):
        assert isinstance(lo, np.ndarray) and lo.shape == (m,)
        assert lo.tolist() == [box[0]] * m and hi.tolist() == [box[1]] * m
    assert system(f"kcpo_gym:{env_id}") is sys
    assert system(sys.short_name) is sys


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_dynamics_match_independent_reference(env_id):
    ref = REFERENCE[env_id][0]
    sys = system(env_id)
    rng = np.random.default_rng(1)
    x, u = random_xu(env_id, rng, 64)
    expected = np.array([ref(xi.tolist(), ui.tolist()) for xi, ui in zip(x, u)])
    got_np = sys.dynamics(x, u)
    assert isinstance(got_np, np.ndarray) and got_np.shape == x.shape
    np.testing.assert_allclose(got_np, expected, rtol=1e-12, atol=1e-12)
    got_t = sys.dynamics(torch.from_numpy(x), torch.from_numpy(u))
    assert isinstance(got_t, torch.Tensor) and got_t.dtype == torch.float64
    np.testing.assert_allclose(got_t.numpy(), expected, rtol=1e-12, atol=1e-12)
    got_32 = sys.dynamics(torch.from_numpy(x).float(), torch.from_numpy(u).float())
    assert got_32.dtype == torch.float32
    np.testing.assert_allclose(got_32.numpy(), expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_stage_cost_matches_reference(env_id):
    _, goal, w, rho, *_ = REFERENCE[env_id]
    sys = system(env_id)
    rng = np.random.default_rng(2)
    x, u = random_xu(env_id, rng, 16)
    g = rng.normal(size=x.shape)
    np.testing.assert_allclose(sys.stage_cost(x, u), [ref_cost(a, b, goal, w, rho)
                                                      for a, b in zip(x, u)], rtol=1e-12)
    np.testing.assert_allclose(sys.stage_cost(x, u, goal=g),
                               [ref_cost(a, b, gg, w, rho) for a, b, gg in zip(x, u, g)],
                               rtol=1e-12)
    ct = sys.stage_cost(torch.from_numpy(x), torch.from_numpy(u))
    assert ct.shape == (16,)
    np.testing.assert_allclose(sys.final_cost(x), [ref_cost(a, [], goal, w, 0) for a in x],
                               rtol=1e-12)
    # The quadratic form the solvers get equals the cost up to a constant.
    C, c = sys.quadratic_cost_terms()
    tau = torch.cat([torch.from_numpy(x), torch.from_numpy(u)], 1)
    quad = 0.5 * torch.einsum("bi,ij,bj->b", tau, C, tau) + tau @ c
    const = ref_cost([0.0] * sys.n_state, [0.0] * sys.n_ctrl, goal, w, rho)
    np.testing.assert_allclose(quad.numpy() + const, ct.numpy(), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_dynamics_differentiable(env_id):
    sys = system(env_id)
    rng = np.random.default_rng(3)
    x, u = random_xu(env_id, rng, 4)
    xt = torch.from_numpy(x).requires_grad_()
    ut = torch.from_numpy(u).requires_grad_()
    assert torch.autograd.gradcheck(sys.dynamics, (xt, ut))
    J = torch.autograd.functional.jacobian(lambda uu: sys.dynamics(xt.detach(), uu).sum(0), ut)
    assert J.shape == (sys.n_state, 4, sys.n_ctrl) and torch.isfinite(J).all()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_initial_state_sampler(env_id):
    sys = system(env_id)
    a = sys.sample_initial_states(500, 7)
    b = sys.sample_initial_states(500, np.random.default_rng(7))
    if sys.goal_conditioned:
        (a, ga), (b, gb) = a, b
        assert ga.shape == (500, 4) and np.array_equal(ga, gb)
        assert (np.abs(ga[:, :2]) <= 2).all() and (ga[:, 2:] == 0).all()
    assert a.shape == (500, sys.n_state) and np.array_equal(a, b)
    if env_id == "KCPO/Pendulum-v0":
        th = np.arctan2(a[:, 1], a[:, 0])
        assert (np.abs(th) <= np.pi / 2).all() and (np.abs(a[:, 2]) <= 1).all()
        assert np.allclose(a[:, 0] ** 2 + a[:, 1] ** 2, 1)
    if env_id == "KCPO/CartpoleSwingUp-v0":
        assert (np.abs(a[:, :2]) <= 0.5).all() and np.abs(np.arctan2(a[:, 3], a[:, 2])).max() > 3
    if env_id == "KCPO/DifferentialDrive-v0":
        assert (np.abs(a[:, :2]) <= 5).all() and np.abs(a[:, 2]).max() > np.pi
    with pytest.raises(ValueError, match="n must be"):
        sys.sample_initial_states(-1)


@pytest.mark.parametrize("bad, match", [
    ((np.zeros((2, 4)), np.zeros((2, 1))), "x must have shape"),
    ((np.zeros((2, 3)), np.zeros((2, 2))), "u must have shape"),
    ((np.zeros((2, 3)), np.zeros((3, 1))), "batch shapes"),
    (([1.0, 0, 0], np.zeros(1)), "x must be a numpy array or torch tensor"),
    ((np.zeros((2, 3)), torch.zeros(2, 1)), "must both be numpy or both torch"),
    ((np.zeros((2, 3), dtype=int), np.zeros((2, 1))), "x must have a floating dtype"),
    ((torch.zeros(2, 3), torch.zeros(2, 1, dtype=torch.int64)), "u must have a floating dtype"),
])
def test_dynamics_bad_input(bad, match):
    with pytest.raises((ValueError, TypeError), match=match):
        system("KCPO/Pendulum-v0").dynamics(*bad)


def test_unknown_env_id():
    with pytest.raises(ValueError, match="unknown env_id 'nope'"):
        system("nope")
    with pytest.raises(TypeError, match="env_id must be a str"):
        system(3)
