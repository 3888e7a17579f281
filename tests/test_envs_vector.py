"""The native vector envs: identical to B single envs stepped alike, with Gymnasium's autoreset."""

import gymnasium as gym
import numpy as np
import pytest
from reference_dynamics import ANALYTIC_IDS, ref_step

import kcpo_gym  # noqa: F401
from kcpo_gym.envs import system

B = 5


def make_vec(env_id, **kw):
    return gym.make_vec(env_id, num_envs=B, vectorization_mode="vector_entry_point", **kw)


def problem(env_id, seed=0):
    env_system = system(env_id)
    drawn = env_system.sample_initial_states(B, seed)
    x0, goal = drawn if env_system.goal_conditioned else (drawn, None)
    lo, hi = env_system.bounds_in_dist
    scale = np.linspace(0.4, 1.0, B)[:, None]
    lo_b, hi_b = lo * scale, hi * scale[::-1]  # per-sub-env, asymmetric across the batch
    return x0, goal, lo_b, hi_b


@pytest.mark.parametrize("env_id", ANALYTIC_IDS)
@pytest.mark.parametrize("mode", ["clip", "allow"])
@pytest.mark.parametrize("obs_dtype", ["float32", "float64"])
def test_identical_to_single_envs(env_id, mode, obs_dtype):
    env_system = system(env_id)
    x0, goal, lo, hi = problem(env_id)
    vec = make_vec(env_id, constraint_mode=mode, obs_dtype=obs_dtype)
    options = {"state": x0, "u_bounds": (lo, hi)} | ({"goal": goal} if goal is not None else {})
    vobs, _ = vec.reset(seed=0, options=options)
    singles = []
    for b in range(B):
        env = gym.make(env_id, constraint_mode=mode, obs_dtype=obs_dtype)
        opt = {"state": x0[b], "u_bounds": (lo[b], hi[b])}
        if goal is not None:
            opt["goal"] = goal[b]
        obs, _ = env.reset(seed=0, options=opt)
        for k in obs:
            np.testing.assert_array_equal(vobs[k][b], obs[k])
        singles.append(env)
    rng = np.random.default_rng(1)
    span = env_system.bounds_in_dist[1] - env_system.bounds_in_dist[0]
    for _ in range(25):
        u = rng.uniform(lo - 0.3 * span, hi + 0.3 * span).astype(np.float32)  # some outside
        vobs, vr, vterm, vtrunc, vinfo = vec.step(u)
        for b, env in enumerate(singles):
            obs, r, term, trunc, info = env.step(u[b])
            for k in obs:  # bit-identical observations
                np.testing.assert_array_equal(vobs[k][b], obs[k])
            assert vr[b] == r and vterm[b] == term and vtrunc[b] == trunc
            assert vinfo["constraint_violation"][b] == info["constraint_violation"]
            assert vinfo["violating_steps"][b] == info["violating_steps"]
    assert (vinfo["violating_steps"] > 0).all()


@pytest.mark.parametrize("env_id", ANALYTIC_IDS)
def test_transitions_follow_the_transcription(env_id):
    x0, goal, lo, hi = problem(env_id, seed=3)
    vec = make_vec(env_id, obs_dtype="float64")
    options = {"state": x0, "u_bounds": (lo, hi)} | ({"goal": goal} if goal is not None else {})
    vec.reset(seed=0, options=options)
    u = np.random.default_rng(2).uniform(lo, hi)
    x = vec.unwrapped.states
    g = vec.unwrapped.goals
    obs, r, *_ = vec.step(u)
    for b in range(B):
        x_next, cost = ref_step(env_id, x[b], u[b], g[b])
        np.testing.assert_allclose(obs["state"][b], x_next, rtol=1e-12, atol=1e-12)
        assert r[b] == pytest.approx(-cost, rel=1e-12, abs=1e-12)


def test_raise_mode_and_float32_bounds():
    vec = make_vec("KCPO/Reacher-v0", constraint_mode="raise", obs_dtype="float64")
    obs, _ = vec.reset(seed=0, options={"u_bounds": (-0.1, 0.3)})
    u = np.tile(np.array([-0.1, 0.3], np.float32), (B, 1))  # float32(-0.1) < -0.1: round-off
    _, _, _, _, info = vec.step(u)
    assert (info["constraint_violation"] == 0).all()
    u[2, 0] = -0.2
    with pytest.raises(ValueError, match="sub-env 2.*violates"):
        vec.step(u)


def test_autoreset_next_step_and_truncation():
    vec = make_vec("KCPO/Pendulum-v0", max_episode_steps=3)
    vec.reset(seed=0)
    zeros = np.zeros((B, 1), np.float32)
    for t in range(1, 4):
        obs, r, term, trunc, info = vec.step(zeros)
        assert trunc.all() == (t == 3) and not term.any()
    obs, r, term, trunc, info = vec.step(np.full((B, 1), np.nan, np.float32))  # ignored: reset
    assert (r == 0).all() and not trunc.any() and not term.any()
    assert (info["violating_steps"] == 0).all()
    obs, r, term, trunc, info = vec.step(zeros)
    assert (r < 0).all() and not trunc.any()
    assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP


def test_divergence_terminates_only_that_sub_env():
    env_system = system("KCPO/CartpoleSwingUp-v0")
    x0 = env_system.sample_initial_states(B, 0)
    x0[1, 4] = 1e30
    vec = make_vec("KCPO/CartpoleSwingUp-v0")
    vec.reset(seed=0, options={"state": x0})
    for _ in range(10):
        obs, r, term, trunc, info = vec.step(np.zeros((B, 1), np.float32))
        if term.any():
            break
    assert term.tolist() == [False, True, False, False, False]
    assert info["diverged"].tolist() == term.tolist()


def test_reset_mask_flatten_sampler_and_goals():
    vec = make_vec("KCPO/Reacher-v0", flatten=True,
                   u_bounds_sampler={"lower": [-1.0, -0.2], "upper": [0.2, 1.0]})
    obs, _ = vec.reset(seed=4)
    ref = gym.wrappers.FlattenObservation(gym.make("KCPO/Reacher-v0"))
    assert obs.shape == (B,) + ref.observation_space.shape
    assert vec.single_observation_space.contains(obs[0].astype(np.float32))
    lo = obs[:, 8:10]  # flattened keys in sorted order: goal, state, u_lower, u_upper
    assert len(set(lo[:, 0].tolist())) == B and (lo >= -1).all() and (lo <= -0.2).all()
    before = vec.unwrapped.states
    mask = np.array([True, False, True, False, False])
    vec.reset(options={"reset_mask": mask})
    after = vec.unwrapped.states
    assert (after[~mask] == before[~mask]).all() and (after[mask] != before[mask]).all()


@pytest.mark.parametrize("kwargs, options, match", [
    ({}, {"u_bounds": (np.full((B, 1), -3.0), 1.0)}, "inside the action space"),
    ({}, {"state": np.zeros((B, 2))}, r"must have shape \[3\]"),
    ({}, {"state": np.zeros((B, 3))}, "unit circle"),
    ({}, {"goal": np.zeros(3)}, "only for goal-conditioned"),
    ({}, {"reset_mask": [1, 0]}, "reset_mask"),
    ({}, {"bounds": 1}, "unknown reset options"),
])
def test_bad_reset_options(kwargs, options, match):
    vec = make_vec("KCPO/Pendulum-v0", **kwargs)
    with pytest.raises(ValueError, match=match):
        vec.reset(seed=0, options=options)


def test_bad_construction_and_actions():
    with pytest.raises(ValueError, match="u_bounds needs lo < hi"):
        make_vec("KCPO/Pendulum-v0", u_bounds=(1, -1))
    with pytest.raises(ValueError, match="constraint_mode"):
        make_vec("KCPO/Pendulum-v0", constraint_mode="x")
    vec = make_vec("KCPO/Pendulum-v0")
    with pytest.raises(gym.error.ResetNeeded):
        vec.step(np.zeros((B, 1)))
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must have shape \(5, 1\)"):
        vec.step(np.zeros((B, 2)))
    with pytest.raises(ValueError, match="actions must be finite"):
        vec.step(np.full((B, 1), np.inf))
