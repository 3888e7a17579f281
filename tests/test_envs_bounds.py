"""Boxes handed to the envs: a single env takes scalars or [m] only (a [B, m] box is the vector
env's), a box that float32 collapses is refused, at make and at reset, single and vector."""

import gymnasium as gym
import numpy as np
import pytest

import kcpo_gym  # noqa: F401
from kcpo_gym.policies import FeedbackController, RandomPolicy

B = 3
COLLAPSED = (1.0, 1.0 + 1e-9)  # lo < hi in float64, one value in float32


def make(env_id, **kw):
    """A single env without the passive checker (which breaks after a refused first reset)."""
    return gym.make(env_id, disable_env_checker=True, **kw)


def make_vec(env_id="KCPO/Pendulum-v0", num_envs=B, **kw):
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kw)


@pytest.mark.parametrize("env_id, shape", [("KCPO/Reacher-v0", (2, 1)),
                                           ("KCPO/Reacher-v0", (2, 2)),
                                           ("KCPO/Reacher-v0", (1, 2)),
                                           ("KCPO/Pendulum-v0", (2, 1)),
                                           ("KCPO/Pendulum-v0", (1, 1))])
def test_single_env_refuses_batched_bounds_at_make(env_id, shape):
    with pytest.raises(ValueError, match=rf"{env_id}: u_bounds must be scalars or length-"):
        gym.make(env_id, u_bounds=(-np.ones(shape), np.ones(shape)))


def test_single_env_refuses_batched_bounds_at_reset():
    env = make("KCPO/Reacher-v0")
    with pytest.raises(ValueError, match=r"KCPO/Reacher-v0: options\['u_bounds'\] must be "
                                         r"scalars or length-2.*vector env"):
        env.reset(seed=0, options={"u_bounds": (-np.ones((2, 1)), np.ones((2, 1)))})
    # a sampler that draws a batch is refused the same way
    bad = make("KCPO/Reacher-v0", u_bounds_sampler=lambda rng: (-np.ones((2, 2)),
                                                                    np.ones((2, 2))))
    with pytest.raises(ValueError, match=r"u_bounds_sampler must be scalars or length-2"):
        bad.reset(seed=0)
    # scalars and [m] still work, and the action space keeps shape (m,)
    ok = make("KCPO/Reacher-v0", u_bounds=([-1.0, -0.5], 1.0))
    assert ok.action_space.shape == (2,)
    obs, _ = ok.reset(seed=0, options={"u_bounds": (-0.5, [0.5, 0.25])})
    np.testing.assert_allclose(obs["u_upper"], [0.5, 0.25])
    ok.step(ok.action_space.sample())


def test_vector_env_takes_batched_bounds_at_make_and_reset():
    lo, hi = np.array([[-1.0], [-2.0], [-0.5]]), np.array([[1.0], [2.0], [0.25]])
    vec = make_vec(u_bounds=(lo, hi))
    # the action space is the smallest box holding every sub-env's box; each starts in its own
    assert vec.single_action_space.shape == (1,)
    np.testing.assert_array_equal(vec.single_action_space.low, [-2.0])
    np.testing.assert_array_equal(vec.single_action_space.high, [2.0])
    obs, _ = vec.reset(seed=0)
    np.testing.assert_array_equal(obs["u_lower"], lo)
    np.testing.assert_array_equal(obs["u_upper"], hi)
    _, _, _, _, info = vec.step(np.full((B, 1), 1.5, np.float32))
    np.testing.assert_allclose(info["constraint_violation"], [0.5, 0.0, 1.25])
    # per-sub-env boxes at reset (inside the action space), and back to the defaults
    obs, _ = vec.reset(seed=1, options={"u_bounds": (lo / 2, hi / 2)})
    np.testing.assert_array_equal(obs["u_upper"], hi / 2)
    obs, _ = vec.reset(seed=2)
    np.testing.assert_array_equal(obs["u_upper"], hi)
    with pytest.raises(ValueError, match=r"u_bounds: shapes \[2, 1\] and \[2, 1\] do not "
                                         r"broadcast to \[3, 1\]"):
        make_vec(u_bounds=(-np.ones((2, 1)), np.ones((2, 1))))


@pytest.mark.parametrize("env_id", ["KCPO/Pendulum-v0", "KCPO/Reacher-v0"])
def test_collapsed_box_refused_by_the_single_env_at_make(env_id):
    with pytest.raises(ValueError, match=rf"{env_id}: u_bounds: the box at index \[0\] holds "
                                         r"no two float32 values"):
        gym.make(env_id, u_bounds=COLLAPSED)


def test_collapsed_box_refused_by_the_single_env_at_reset_per_control():
    env = make("KCPO/Reacher-v0")
    with pytest.raises(ValueError, match=r"KCPO/Reacher-v0: options\['u_bounds'\]: the box at "
                                         r"index \[1\] holds no two float32 values"):
        env.reset(seed=0, options={"u_bounds": ([-1.0, 0.5], [1.0, 0.5 + 1e-9])})


def test_collapsed_box_refused_at_reset_pendulum():
    env = make("KCPO/Pendulum-v0", u_bounds=(-2.0, 2.0))
    with pytest.raises(ValueError, match=r"KCPO/Pendulum-v0: options\['u_bounds'\]: the box at "
                                         r"index \[0\] holds no two float32 values"):
        env.reset(seed=0, options={"u_bounds": COLLAPSED})
    sampled = make("KCPO/Pendulum-v0", u_bounds_sampler=lambda rng: COLLAPSED)
    with pytest.raises(ValueError, match=r"u_bounds_sampler: the box .*no two float32"):
        sampled.reset(seed=0)
    # a range spec whose draws could collapse is refused at make
    with pytest.raises(ValueError, match=r"u_bounds_sampler ranges.*no two float32"):
        gym.make("KCPO/Pendulum-v0", u_bounds_sampler={"lower": [0.5, 1.0],
                                                       "upper": [1.0 + 1e-9, 2.0]})
    # a narrow box that float32 resolves is fine, and every policy acts inside it
    narrow = (1.0, 1.0 + 1e-6)
    obs, _ = env.reset(seed=0, options={"u_bounds": narrow})
    assert obs["u_lower"][0] < obs["u_upper"][0]
    for policy in (FeedbackController("KCPO/Pendulum-v0"), RandomPolicy("KCPO/Pendulum-v0")):
        _, _, _, _, info = env.step(policy.act(obs))
        assert info["constraint_violation"] == 0.0


@pytest.mark.parametrize("obs_dtype", ["float32", "float64"])
def test_collapsed_box_refused_by_the_vector_env(obs_dtype):
    with pytest.raises(ValueError, match=r"KCPO/Pendulum-v0: u_bounds: the box at index "
                                         r"\[0, 0\] holds no two float32 values"):
        make_vec(u_bounds=COLLAPSED, obs_dtype=obs_dtype)
    rows_lo, rows_hi = np.array([[-1.0], [1.0], [-1.0]]), np.array([[1.0], [1.0 + 1e-9], [1.0]])
    with pytest.raises(ValueError, match=r"u_bounds: the box at index \[1, 0\] holds no two"):
        make_vec(u_bounds=(rows_lo, rows_hi), obs_dtype=obs_dtype)
    vec = make_vec(u_bounds=(-2.0, 2.0), obs_dtype=obs_dtype)
    with pytest.raises(ValueError, match=r"options\['u_bounds'\]: the box at index \[1, 0\] "
                                         r"holds no two float32 values"):
        vec.reset(seed=0, options={"u_bounds": (rows_lo, rows_hi)})
    with pytest.raises(ValueError, match=r"options\['u_bounds'\]: .*no two float32"):
        vec.reset(seed=0, options={"u_bounds": COLLAPSED})
    sampled = make_vec(u_bounds_sampler=lambda rng: COLLAPSED, obs_dtype=obs_dtype)
    with pytest.raises(ValueError, match=r"u_bounds_sampler: .*no two float32"):
        sampled.reset(seed=0)


def test_episode_box_inside_the_action_space_within_round_off_only():
    env = make("KCPO/Pendulum-v0", u_bounds=(-1.0, 1.0))
    # a bound a hair outside (float32 round-off) is clamped onto the action space
    obs, info = env.reset(seed=0, options={"u_bounds": (-1.0 - 1e-8, 0.5)})
    assert info["u_lower"][0] == -1.0
    # a box that lies outside, even if only by round-off, is refused
    with pytest.raises(ValueError, match=r"options\['u_bounds'\].*inside the action space"):
        env.reset(seed=0, options={"u_bounds": (1.0 + 1e-7, 1.0 + 5e-7)})
    vec = make_vec(u_bounds=(-1.0, 1.0))
    with pytest.raises(ValueError, match=r"options\['u_bounds'\].*inside the action space"):
        vec.reset(seed=0, options={"u_bounds": (-1.5, 1.0)})


@pytest.mark.parametrize("env_id", ["KCPO/Pendulum-v0", "KCPO/Reacher-v0"])
def test_a_bound_float32_cannot_hold_is_refused_by_the_envs(env_id):
    huge = r"u_bounds'?\]? (lo|hi) must be within float32's range"
    with pytest.raises(ValueError, match=rf"{env_id}: {huge}"):
        make(env_id, u_bounds=(-1e39, 1e39))
    with pytest.raises(ValueError, match=rf"{env_id}: .*{huge}"):
        make(env_id).reset(seed=0, options={"u_bounds": (-1.0, 1e39)})
    with pytest.raises(ValueError, match=huge):
        make_vec(env_id, u_bounds=(-1e39, 1.0))
    with pytest.raises(ValueError, match=huge):
        make_vec(env_id).reset(seed=0, options={"u_bounds": (np.full((B, 1), -1e39), 1.0)})
