"""The env modules' dynamics and costs against independent transcriptions of their equations."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_dynamics import ANALYTIC_IDS, REFERENCE, ref_cost

import kcpo_gym  # noqa: F401  (registers the envs)
from kcpo_gym.envs import system


def random_xu(env_id, rng, B):
    env_system = system(env_id)
    x = env_system.sample_initial_states(B, rng)
    if env_system.goal_conditioned:
        x = x[0]
    lo, hi = env_system.bounds_in_dist
    u = rng.uniform(1.5 * lo, 1.5 * hi, size=(B, env_system.n_ctrl))
    return x, u


@pytest.mark.parametrize("env_id", ANALYTIC_IDS)
def test_system_attributes(env_id):
    ref, goal, w, rho, ind, ood, n, m, dt = REFERENCE[env_id]
    env_system = system(env_id)
    assert (env_system.n_state, env_system.n_ctrl, env_system.max_episode_steps) == (n, m, 100)
    assert env_system.dt == dt
    assert env_system.goal.tolist() == goal and env_system.weights.tolist() == w
    assert env_system.ctrl_penalty == rho
    assert isinstance(env_system.goal, torch.Tensor)
    assert isinstance(env_system.weights, torch.Tensor)
    for (lo, hi), box in ((env_system.bounds_in_dist, ind), (env_system.bounds_ood, ood)):
        assert isinstance(lo, np.ndarray) and lo.shape == (m,)
        assert lo.tolist() == [box[0]] * m and hi.tolist() == [box[1]] * m
    assert system(f"kcpo_gym:{env_id}") is env_system
    assert system(env_system.short_name) is env_system


@pytest.mark.parametrize("env_id", ANALYTIC_IDS)
def test_dynamics_match_independent_reference(env_id):
    ref = REFERENCE[env_id][0]
    env_system = system(env_id)
    rng = np.random.default_rng(1)
    x, u = random_xu(env_id, rng, 64)
    expected = np.array([ref(xi.tolist(), ui.tolist()) for xi, ui in zip(x, u)])
    got_np = env_system.dynamics(x, u)
    assert isinstance(got_np, np.ndarray) and got_np.shape == x.shape
    np.testing.assert_allclose(got_np, expected, rtol=1e-12, atol=1e-12)
    got_t = env_system.dynamics(torch.from_numpy(x), torch.from_numpy(u))
    assert isinstance(got_t, torch.Tensor) and got_t.dtype == torch.float64
    np.testing.assert_allclose(got_t.numpy(), expected, rtol=1e-12, atol=1e-12)
    got_32 = env_system.dynamics(torch.from_numpy(x).float(), torch.from_numpy(u).float())
    assert got_32.dtype == torch.float32
    np.testing.assert_allclose(got_32.numpy(), expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("env_id", ANALYTIC_IDS)
def test_stage_cost_matches_reference(env_id):
    _, goal, w, rho, *_ = REFERENCE[env_id]
    env_system = system(env_id)
    rng = np.random.default_rng(2)
    x, u = random_xu(env_id, rng, 16)
    g = rng.normal(size=x.shape)
    np.testing.assert_allclose(env_system.stage_cost(x, u), [ref_cost(a, b, goal, w, rho)
                                                      for a, b in zip(x, u)], rtol=1e-12)
    np.testing.assert_allclose(env_system.stage_cost(x, u, goal=g),
                               [ref_cost(a, b, gg, w, rho) for a, b, gg in zip(x, u, g)],
                               rtol=1e-12)
    ct = env_system.stage_cost(torch.from_numpy(x), torch.from_numpy(u))
    assert ct.shape == (16,)
    np.testing.assert_allclose(env_system.final_cost(x), [ref_cost(a, [], goal, w, 0) for a in x],
                               rtol=1e-12)
    # The quadratic form the solvers get equals the cost up to a constant.
    C, c = env_system.quadratic_cost_terms()
    tau = torch.cat([torch.from_numpy(x), torch.from_numpy(u)], 1)
    quad = 0.5 * torch.einsum("bi,ij,bj->b", tau, C, tau) + tau @ c
    const = ref_cost([0.0] * env_system.n_state, [0.0] * env_system.n_ctrl, goal, w, rho)
    np.testing.assert_allclose(quad.numpy() + const, ct.numpy(), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("env_id", ANALYTIC_IDS)
def test_dynamics_differentiable(env_id):
    env_system = system(env_id)
    rng = np.random.default_rng(3)
    x, u = random_xu(env_id, rng, 4)
    xt = torch.from_numpy(x).requires_grad_()
    ut = torch.from_numpy(u).requires_grad_()
    assert torch.autograd.gradcheck(env_system.dynamics, (xt, ut))
    J = torch.autograd.functional.jacobian(
        lambda uu: env_system.dynamics(xt.detach(), uu).sum(0), ut)
    assert J.shape == (env_system.n_state, 4, env_system.n_ctrl) and torch.isfinite(J).all()


@pytest.mark.parametrize("env_id", ANALYTIC_IDS)
def test_initial_state_sampler(env_id):
    env_system = system(env_id)
    a = env_system.sample_initial_states(500, 7)
    b = env_system.sample_initial_states(500, np.random.default_rng(7))
    if env_system.goal_conditioned:
        (a, ga), (b, gb) = a, b
        assert ga.shape == (500, 4) and np.array_equal(ga, gb)
        assert (np.abs(ga[:, :2]) <= 2).all() and (ga[:, 2:] == 0).all()
    assert a.shape == (500, env_system.n_state) and np.array_equal(a, b)
    if env_id == "KCPO/Pendulum-v0":
        th = np.arctan2(a[:, 1], a[:, 0])
        assert (np.abs(th) <= np.pi / 2).all() and (np.abs(a[:, 2]) <= 1).all()
        assert np.allclose(a[:, 0] ** 2 + a[:, 1] ** 2, 1)
    if env_id == "KCPO/CartpoleSwingUp-v0":
        assert (np.abs(a[:, :2]) <= 0.5).all() and np.abs(np.arctan2(a[:, 3], a[:, 2])).max() > 3
    if env_id == "KCPO/DifferentialDrive-v0":
        assert (np.abs(a[:, :2]) <= 5).all() and np.abs(a[:, 2]).max() > np.pi
    with pytest.raises(ValueError, match="n must be"):
        env_system.sample_initial_states(-1)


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


# -- property tests: random states, actions and boxes ------------------------------------------


def _state_from(env_id, raw):
    """Map raw floats in [-1, 1] onto a valid state of the env (angles through cos/sin)."""
    r = [3.0 * v for v in raw]
    if env_id == "KCPO/Pendulum-v0":
        return [math.cos(r[0]), math.sin(r[0]), 2 * r[1]]
    if env_id == "KCPO/CartpoleSwingUp-v0":
        return [r[0], r[1], math.cos(r[2]), math.sin(r[2]), 2 * r[3]]
    if env_id == "KCPO/Reacher-v0":
        return r[:4]
    return [3 * r[0], 3 * r[1], r[2]]


@pytest.mark.parametrize("env_id", ANALYTIC_IDS)
@settings(max_examples=60, deadline=None)
@given(raw=st.lists(st.floats(-1, 1), min_size=4, max_size=4),
       u01=st.lists(st.floats(-2, 2), min_size=2, max_size=2),
       box01=st.tuples(st.floats(-1, 0.45), st.floats(0.55, 2)))
def test_property_step_matches_reference_in_every_namespace(env_id, raw, u01, box01):
    """numpy, torch float64 and the env's scalar path all equal the transcription, and the env
    applies exactly the control clipped into a random (asymmetric) box."""
    import gymnasium as gym

    ref, goal, w, rho, ind, *_ = REFERENCE[env_id]
    env_system = system(env_id)
    m = env_system.n_ctrl
    x = _state_from(env_id, raw)
    span = ind[1] - ind[0]
    lo = ind[0] + span * (box01[0] + 1) / 3  # a box strictly inside the in-dist box
    hi = ind[0] + span * (box01[1] + 1) / 3
    u = [ind[0] + span * (v + 2) / 4 for v in u01[:m]]  # may fall outside [lo, hi]
    applied = [min(max(v, lo), hi) for v in u]
    expected = ref(x, applied)
    xa, ua = np.array([x]), np.array([applied])
    np.testing.assert_allclose(env_system.dynamics(xa, ua)[0], expected, rtol=1e-12, atol=1e-12)
    got_t = env_system.dynamics(torch.tensor(xa), torch.tensor(ua))[0].numpy()
    np.testing.assert_allclose(got_t, expected, rtol=1e-12, atol=1e-12)
    env = gym.make(env_id, obs_dtype="float64", disable_env_checker=True)
    env.reset(seed=0, options={"state": x, "u_bounds": (lo, hi)})
    obs, reward, *_, info = env.step(np.array(u))
    np.testing.assert_allclose(obs["state"], expected, rtol=1e-12, atol=1e-12)
    g = env.unwrapped.goal.tolist()
    assert reward == pytest.approx(-ref_cost(x, applied, g, w, rho), rel=1e-12, abs=1e-12)
    excess = max(max(lo - v, v - hi, 0.0) for v in u)
    assert info["constraint_violation"] == pytest.approx(excess, abs=1e-12)


@pytest.mark.parametrize("env_id", ANALYTIC_IDS)
def test_jacobians_match_finite_differences(env_id):
    env_system = system(env_id)
    rng = np.random.default_rng(4)
    x, u = random_xu(env_id, rng, 5)
    A, B = env_system.jacobians(x, u)
    assert A.shape == (5, env_system.n_state, env_system.n_state)
    assert B.shape == (5, env_system.n_state, env_system.n_ctrl)
    eps = 1e-6
    for j in range(env_system.n_state):
        d = np.zeros_like(x)
        d[:, j] = eps
        fd = (env_system.dynamics(x + d, u) - env_system.dynamics(x - d, u)) / (2 * eps)
        np.testing.assert_allclose(A[:, :, j], fd, rtol=1e-5, atol=1e-6)
    for j in range(env_system.n_ctrl):
        d = np.zeros_like(u)
        d[:, j] = eps
        fd = (env_system.dynamics(x, u + d) - env_system.dynamics(x, u - d)) / (2 * eps)
        np.testing.assert_allclose(B[:, :, j], fd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("env_id", ["KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0"])
def test_states_off_the_unit_circle_are_refused(env_id):
    import gymnasium as gym

    env_system = system(env_id)
    x = env_system.sample_initial_states(1, 0)[0].copy()
    i, j = env_system.unit_pairs[0]
    env_system.check_state(x)  # on the circle: fine
    x[i] *= 1.5
    with pytest.raises(ValueError, match="unit circle"):
        env_system.check_state(x)
    env = gym.make(env_id)
    with pytest.raises(ValueError, match=r"options\['state'\].*unit circle"):
        env.reset(options={"state": x})
    # a state read back from a float32 observation is on the circle to float32 precision
    obs, _ = env.reset(seed=0)
    env.reset(options={"state": obs["state"]})
