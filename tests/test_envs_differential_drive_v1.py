"""KCPO/DifferentialDrive-v1: v0's system (one definition) with a wheel-speed box that binds.

Everything but the boxes and the expert settings is v0's (the same step function and system
fields); the env, its vector env and the registry pick it up; v0 keeps the paper's boxes."""

import dataclasses
import math

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env as gym_check_env
from reference_dynamics import ref_diffdrive

import kcpo_gym  # noqa: F401
from kcpo_gym.envs import canonical_env_id, env_ids, system
from kcpo_gym.envs.differential_drive import DifferentialDriveV1Env

V0, V1 = "KCPO/DifferentialDrive-v0", "KCPO/DifferentialDrive-v1"
#: The only fields v1 may change.
CHANGED = {"env_id", "short_name", "bounds_in_dist_values", "bounds_ood_values", "expert_tol"}


def test_v1_is_v0_with_other_boxes():
    s0, s1 = system(V0), system(V1)
    assert s1.env_id == V1 and s1.short_name == "differential-drive-v1"
    for f in dataclasses.fields(s0):
        if f.name not in CHANGED:
            assert getattr(s1, f.name) is getattr(s0, f.name) or \
                getattr(s1, f.name) == getattr(s0, f.name), f.name
    assert s1.step_fn is s0.step_fn and s1.sampler is s0.sampler  # one definition
    assert s1.feedback_law is s0.feedback_law
    np.testing.assert_array_equal(s1.bounds_in_dist[0], [-3.0, -3.0])
    np.testing.assert_array_equal(s1.bounds_in_dist[1], [3.0, 3.0])
    np.testing.assert_array_equal(s1.bounds_ood[1], [1.5, 1.5])
    np.testing.assert_array_equal(s1.bounds_ood[0], [-1.5, -1.5])
    assert s1.expert_tol == 1e-5
    # v0 untouched: the paper's boxes and tolerance
    np.testing.assert_array_equal(s0.bounds_in_dist[1], [100.0, 100.0])
    np.testing.assert_array_equal(s0.bounds_ood[0], [-80.0, -80.0])
    assert s0.expert_tol == 1e-6 and s0.short_name == "differential-drive"
    assert gym.make(V0).action_space.high.tolist() == [100.0, 100.0]


def test_registered_with_short_name_and_vector_env():
    assert V1 in env_ids() and canonical_env_id("differential-drive-v1") == V1
    assert canonical_env_id("differential-drive") == V0
    spec = gym.spec(V1)
    assert spec.max_episode_steps == 100 and spec.vector_entry_point.endswith(
        "DifferentialDriveV1VectorEnv")
    env = gym.make(V1)
    assert env.unwrapped.system is system(V1)
    assert env.action_space == gym.spaces.Box(-3.0, 3.0, (2,), np.float32)
    assert set(env.observation_space.spaces) == {"state", "u_lower", "u_upper"}
    assert env.observation_space["state"].shape == (3,)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["u_upper"], [3.0, 3.0])
    gym_check_env(gym.make(V1, render_mode="rgb_array").unwrapped)
    frame = gym.make(V1, render_mode="rgb_array")
    frame.reset(seed=0)
    assert frame.render().shape[-1] == 3


def test_steps_follow_the_transcription_and_the_box_binds():
    env = gym.make(V1, disable_env_checker=True)
    obs, _ = env.reset(seed=0, options={"state": [0.5, -1.0, 0.3]})
    x = [0.5, -1.0, 0.3]
    for u in ([2.0, 2.5], [10.0, -10.0], [-3.0, 3.0]):
        obs, r, term, trunc, info = env.step(np.array(u, np.float32))
        applied = [min(max(v, -3.0), 3.0) for v in u]
        cost = 0.5 * ((x[0] - 5) ** 2 + (x[1] - 5) ** 2 + 0.1 * x[2] ** 2) + \
            0.5e-4 * sum(v * v for v in applied)
        x = ref_diffdrive(x, applied)
        np.testing.assert_allclose(env.unwrapped.state, x, atol=1e-12)
        assert math.isclose(r, -cost, rel_tol=1e-12)
        assert info["constraint_violation"] == (7.0 if u[0] == 10.0 else 0.0)


def test_vector_env_matches_single_envs():
    B = 4
    rng = np.random.default_rng(3)
    x0 = system(V1).sample_initial_states(B, 1)
    vec = gym.make_vec(V1, num_envs=B, vectorization_mode="vector_entry_point")
    vobs, _ = vec.reset(seed=0, options={"state": x0})
    singles = [gym.make(V1) for _ in range(B)]
    for b, env in enumerate(singles):
        env.reset(seed=0, options={"state": x0[b]})
    for _ in range(10):
        u = rng.uniform(-5.0, 5.0, (B, 2)).astype(np.float32)
        vobs, vr, *_ = vec.step(u)
        for b, env in enumerate(singles):
            obs, r, *_ = env.step(u[b])
            np.testing.assert_array_equal(vobs["state"][b], obs["state"])
            assert vr[b] == r


def test_version_history_documents_the_measured_criteria():
    doc = DifferentialDriveV1Env.__doc__
    assert "## Version History" in doc
    history = doc.split("## Version History", 1)[1]
    assert "v0: the paper's" in history and "v1:" in history
    assert "(−100, 100)" in history and "(−3, 3)" in history and "(−1.5, 1.5)" in history
    for words in ("median", "at a bound", "100 episodes", "success"):
        assert words in history, words
