"""The Gymnasium API and the bounds contract, on the four analytic envs."""

import json
import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from reference_dynamics import ANALYTIC_IDS, ref_step

import kcpo_gym  # noqa: F401
from kcpo_gym.envs import rollout, system
from kcpo_gym.policies import BasePolicy, FeedbackController

ENV_IDS = ANALYTIC_IDS


def make(env_id, **kw):
    return gym.make(env_id, disable_env_checker=True, **kw)


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("flatten", [False, True])
def test_gymnasium_check_env(env_id, flatten):
    env = gym.make(env_id, flatten=flatten)
    gym_check_env(env.unwrapped, skip_render_check=True)
    env = gym.make(env_id, flatten=flatten, render_mode="rgb_array")
    gym_check_env(env.unwrapped)


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("flatten", [False, True])
def test_sb3_check_env(env_id, flatten):
    from stable_baselines3.common.env_checker import check_env

    check_env(gym.make(env_id, flatten=flatten).unwrapped, warn=False)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_observation_layout(env_id):
    env_system = system(env_id)
    env = make(env_id, u_bounds=(-0.5, 0.7))
    obs, info = env.reset(seed=0)
    keys = {"state", "u_lower", "u_upper"} | ({"goal"} if env_system.goal_conditioned else set())
    assert set(obs) == keys
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (env_system.n_state,)
    assert np.allclose(obs["u_lower"], -0.5) and np.allclose(obs["u_upper"], 0.7)
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (env_system.n_ctrl,)
    assert np.allclose(env.action_space.low, -0.5) and np.allclose(env.action_space.high, 0.7)
    flat = make(env_id, flatten=True)
    fobs, _ = flat.reset(seed=0)
    assert fobs.shape == flat.observation_space.shape and flat.observation_space.contains(fobs)
    ref = gym.wrappers.FlattenObservation(make(env_id))
    robs, _ = ref.reset(seed=0)
    np.testing.assert_array_equal(fobs, robs)
    obs64, _ = make(env_id, obs_dtype="float64").reset(seed=0)
    assert obs64["state"].dtype == np.float64


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_seeded_determinism(env_id):
    def episode(seed):
        env = make(env_id)
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        out = [obs["state"]]
        for _ in range(20):
            obs, r, *_ = env.step(env.action_space.sample())
            out.append(np.append(obs["state"], r))
        return np.concatenate(out)

    np.testing.assert_array_equal(episode(3), episode(3))
    assert not np.array_equal(episode(3), episode(4))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reward_and_state_follow_the_independent_transcription(env_id):
    env_system = system(env_id)
    env = make(env_id, obs_dtype="float64")
    obs, _ = env.reset(seed=5)
    rng = np.random.default_rng(0)
    x, goal = list(obs["state"]), list(obs.get("goal", env_system.goal_values))
    for _ in range(10):
        u = rng.uniform(*env_system.bounds_in_dist)
        obs, r, *_ = env.step(u)
        x_next, cost = ref_step(env_id, x, u, goal)
        assert r == pytest.approx(-cost, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(obs["state"], x_next, rtol=1e-12, atol=1e-12)
        x = list(obs["state"])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_truncation_at_step_limit(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    for t in range(1, 101):
        _, _, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape, np.float32))
        assert not terminated
        assert truncated == (t == 100)


def test_termination_on_non_finite_state():
    env = make("KCPO/CartpoleSwingUp-v0", obs_dtype="float64")
    env.reset(seed=0, options={"state": [0.0, 0.0, math.cos(0.3), math.sin(0.3), 1e30]})
    for _ in range(100):
        obs, r, terminated, truncated, info = env.step(np.zeros(1, np.float32))
        if terminated:
            break
        assert "diverged" not in info and np.isfinite(obs["state"]).all()
    assert terminated and not truncated and info["diverged"] is True
    assert not np.isfinite(obs["state"]).all()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_constraint_modes(env_id):
    env_system = system(env_id)
    m = env_system.n_ctrl
    box = (-0.25, 0.5)
    over = np.full(m, 0.9, np.float32)
    inside = np.full(m, 0.1, np.float32)
    # clip: applied action is the clipped one, violation reported and counted
    clip, ref = make(env_id, constraint_mode="clip"), make(env_id)
    clip.reset(seed=1, options={"u_bounds": box})
    ref.reset(seed=1, options={"u_bounds": box})
    o1, r1, _, _, info = clip.step(over)
    o2, r2, _, _, info2 = ref.step(np.full(m, 0.5, np.float32))
    assert info["constraint_violation"] == pytest.approx(0.4, abs=1e-6)
    assert info["violating_steps"] == 1 and info2["violating_steps"] == 0
    assert info2["constraint_violation"] == 0.0
    np.testing.assert_array_equal(o1["state"], o2["state"])
    assert r1 == r2
    _, _, _, _, info = clip.step(inside)
    assert info["constraint_violation"] == 0.0 and info["violating_steps"] == 1
    clip.step(-over)
    _, _, _, _, info = clip.step(-over)
    assert info["violating_steps"] == 3
    assert info["constraint_violation"] == pytest.approx(0.65, abs=1e-6)
    # raise
    strict = make(env_id, constraint_mode="raise")
    strict.reset(seed=1, options={"u_bounds": box})
    strict.step(inside)
    with pytest.raises(ValueError, match="violates the episode's bounds"):
        strict.step(over)
    # allow: applied as given, violation still reported
    allow = make(env_id, constraint_mode="allow")
    allow.reset(seed=1, options={"u_bounds": box})
    x = allow.unwrapped.state
    o3, r3, _, _, info = allow.step(over)
    assert info["constraint_violation"] == pytest.approx(0.4, abs=1e-6)
    assert info["violating_steps"] == 1
    expected = env_system.dynamics(x[None], over[None].astype(float))[0]
    np.testing.assert_allclose(o3["state"], expected, rtol=1e-6)
    # the counter restarts each episode
    _, _ = allow.reset(seed=2)
    _, _, _, _, info = allow.step(inside)
    assert info["violating_steps"] == 0


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reset_options(env_id):
    env_system = system(env_id)
    env = make(env_id)
    x0 = env_system.sample_initial_states(1, 9)
    if env_system.goal_conditioned:
        x0, g = x0[0][0], x0[1][0]
        obs, _ = env.reset(seed=0, options={"state": x0, "goal": g,
                                            "u_bounds": env_system.bounds_ood})
        np.testing.assert_allclose(obs["goal"], g, rtol=1e-6)
    else:
        x0 = x0[0]
        obs, _ = env.reset(seed=0, options={"state": x0, "u_bounds": env_system.bounds_ood})
    np.testing.assert_allclose(obs["state"], x0, rtol=1e-6)
    np.testing.assert_allclose(obs["u_lower"], env_system.bounds_ood[0])
    np.testing.assert_allclose(obs["u_upper"], env_system.bounds_ood[1])
    # next episode without options: back to the whole action space
    obs, _ = env.reset()
    np.testing.assert_allclose(obs["u_upper"], env_system.bounds_in_dist[1])
    # a box read back from a float32 observation is accepted
    env.reset(options={"u_bounds": (obs["u_lower"], obs["u_upper"])})


def test_u_bounds_sampler_spec_and_callable():
    env = make("KCPO/Reacher-v0", u_bounds_sampler={"lower": [-1.0, -0.2], "upper": [0.2, 1.0]})
    seen = []
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        assert (obs["u_lower"] >= -1).all() and (obs["u_lower"] <= -0.2).all()
        assert (obs["u_upper"] >= 0.2).all() and (obs["u_upper"] <= 1).all()
        seen.append(obs["u_lower"][0])
        _, _, _, _, info = env.step(np.array([0.99, -0.99], np.float32))
        assert info["constraint_violation"] >= 0
    assert len(set(seen)) == 20
    # JSON-serialisable spec (Minari records it)
    json.loads(env.spec.to_json())
    env.reset(seed=0)
    a = env.unwrapped.episode_bounds
    env.reset(seed=0)
    np.testing.assert_array_equal(a, env.unwrapped.episode_bounds)
    cb = make("KCPO/Pendulum-v0", u_bounds_sampler=lambda rng: (-rng.uniform(0.5, 1), 1.0))
    obs, _ = cb.reset(seed=0)
    assert -1 <= obs["u_lower"][0] <= -0.5 and obs["u_upper"][0] == 1
    bad = make("KCPO/Pendulum-v0", u_bounds_sampler=lambda rng: (-5.0, 1.0))
    with pytest.raises(ValueError, match="u_bounds_sampler.*inside the action space"):
        bad.reset(seed=0)


@pytest.mark.parametrize("kwargs, match", [
    ({"u_bounds": (1.0, -1.0)}, r"KCPO/Pendulum-v0: u_bounds needs lo < hi"),
    ({"u_bounds": (1.0, 1.0)}, r"u_bounds needs lo < hi"),
    ({"u_bounds": (float("nan"), 1.0)}, r"u_bounds lo must be finite"),
    ({"u_bounds": (-1.0, float("inf"))}, r"u_bounds hi must be finite"),
    ({"u_bounds": ([-1.0, -1.0], 1.0)}, r"u_bounds lo must be a scalar or end in length 1"),
    ({"u_bounds": (-1.0, 0.0, 1.0)}, r"u_bounds must be a pair"),
    ({"u_bounds": 2.0}, r"u_bounds must be a pair"),
    ({"u_bounds": ("a", 1.0)}, r"u_bounds lo must be real numeric"),
    ({"constraint_mode": "ignore"}, r"constraint_mode must be one of"),
    ({"render_mode": "ansi"}, r"render_mode must be one of"),
    ({"obs_dtype": "int8"}, r"obs_dtype must be"),
    ({"u_bounds_sampler": {"lower": [0, 1]}}, r"u_bounds_sampler spec needs"),
    ({"u_bounds_sampler": {"lower": [0, 1], "upper": [0.5, 2]}}, r"keep lower < upper"),
    ({"u_bounds_sampler": {"lower": [1, 0], "upper": [2, 3]}}, r"finite range"),
    ({"u_bounds_sampler": 3}, r"u_bounds_sampler must be a callable"),
])
def test_bad_make_kwargs(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        gym.make("KCPO/Pendulum-v0", **kwargs)


@pytest.mark.parametrize("options, match", [
    ({"u_bounds": (-3.0, 1.0)}, r"options\['u_bounds'\].*inside the action space"),
    ({"u_bounds": (0.5, 0.1)}, r"options\['u_bounds'\] needs lo < hi"),
    ({"u_bounds": (float("nan"), 0.1)}, r"options\['u_bounds'\] lo must be finite"),
    ({"state": [1.0, 0.0]}, r"options\['state'\] must have shape \[3\]"),
    ({"state": [1.0, float("nan"), 0.0]}, r"options\['state'\] must be finite"),
    ({"goal": [0.0, 0.0, 0.0]}, r"options\['goal'\] is only for goal-conditioned"),
    ({"bounds": (-1, 1)}, r"unknown reset options"),
])
def test_bad_reset_options(options, match):
    env = gym.make("KCPO/Pendulum-v0")
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options=options)


def test_bad_reacher_goal():
    env = gym.make("KCPO/Reacher-v0")
    with pytest.raises(ValueError, match=r"options\['goal'\] must have shape \[4\]"):
        env.reset(options={"goal": [1.0, 1.0]})


@pytest.mark.parametrize("action, match", [
    (np.array([np.nan], np.float32), "action must be finite"),
    (np.array([np.inf], np.float32), "action must be finite"),
    (np.zeros(2, np.float32), r"action must have shape \(1,\)"),
    (np.zeros((1, 1, 1)), r"action must have shape \(1,\)"),
    (["fast"], r"action must be numeric"),
])
def test_bad_actions(action, match):
    env = make("KCPO/Pendulum-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)
    env.step([0.5])  # lists and scalars-in-a-list work


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_render_rgb_array(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    a = env.render()
    env.step(env.action_space.high)
    b = env.render()
    assert a.shape == (500, 500, 3) and a.dtype == np.uint8
    assert a.min() < 128 and a.max() == 255  # something is drawn on the white background
    assert not np.array_equal(a, b)
    assert env.metadata["render_fps"] > 0


def test_render_human_headless():
    env = gym.make("KCPO/Pendulum-v0", render_mode="human")
    env.reset(seed=0)
    assert env.render() is None
    env.step(np.zeros(1, np.float32))
    env.close()


@pytest.mark.parametrize("vector_cls", [gym.vector.SyncVectorEnv, gym.vector.AsyncVectorEnv])
def test_vector_envs(vector_cls):
    envs = vector_cls([lambda: gym.make("KCPO/Reacher-v0") for _ in range(3)])
    obs, _ = envs.reset(seed=0)
    assert obs["state"].shape == (3, 4) and obs["goal"].shape == (3, 4)
    for _ in range(5):
        obs, r, term, trunc, info = envs.step(envs.action_space.sample() * 3)
    assert r.shape == (3,) and "constraint_violation" in info
    envs.close()


def test_vector_env_per_env_bounds():
    """Each sub-env draws its own box (the sampler), observes it and enforces it."""
    spec = {"lower": [-1.9, -0.2], "upper": [0.2, 1.9]}
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("KCPO/Pendulum-v0", u_bounds_sampler=spec)
                                     for _ in range(4)])
    obs, _ = envs.reset(seed=0)
    assert len(set(obs["u_upper"][:, 0].tolist())) == 4  # four different boxes
    obs2, _, _, _, info = envs.step(np.full((4, 1), 1.95, np.float32))
    np.testing.assert_allclose(info["constraint_violation"], 1.95 - obs["u_upper"][:, 0],
                               rtol=1e-6)
    envs.close()


class _Overshoot:
    """The env's feedback law pushed beyond the box: not a BasePolicy (whose act() always lands
    in the box), so the envs' clipping and violation reports are exercised."""

    def __init__(self, env_id):
        self.system = system(env_id)

    def act(self, obs):
        state = np.atleast_2d(obs["state"]).astype(np.float64)
        lo, hi = np.atleast_2d(obs["u_lower"]), np.atleast_2d(obs["u_upper"])
        goal = np.atleast_2d(obs["goal"]) if "goal" in obs else None
        u = self.system.feedback_law(state, lo, hi, goal) * 1.5 + 0.6 * hi
        return u[0] if np.ndim(obs["state"]) == 1 else u


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_batched_rollout_matches_single_envs(env_id):
    env_system = system(env_id)
    B = 6
    drawn = env_system.sample_initial_states(B, 4)
    x0, goals = (drawn if env_system.goal_conditioned else (drawn, None))
    scale = np.linspace(0.3, 1.0, B)[:, None]
    lo, hi = env_system.bounds_in_dist[0] * scale, env_system.bounds_in_dist[1] * scale
    policy = _Overshoot(env_id)
    res = rollout(env_id, policy, x0, (lo, hi), steps=np.int64(30), goal=goals)
    assert res.x.shape == (B, 31, env_system.n_state) and res.u.shape == (B, 30, env_system.n_ctrl)
    assert res.cost.shape == (B, 30) and res.violation.shape == (B, 30)
    assert (res.u >= lo[:, None]).all() and (res.u <= hi[:, None]).all()
    assert (res.violation > 0).any() and not res.diverged.any()
    for b in range(B):
        env = make(env_id)  # float32 observations, as rollout's (the one closed-loop runner)
        options = {"state": x0[b], "u_bounds": (lo[b], hi[b])}
        if goals is not None:
            options["goal"] = goals[b]
        obs, _ = env.reset(seed=0, options=options)
        total = 0.0
        for t in range(30):
            obs, r, _, _, info = env.step(policy.act(obs))
            total += r
            assert info["constraint_violation"] == pytest.approx(res.violation[b, t], abs=1e-9)
            np.testing.assert_allclose(env.unwrapped.state, res.x[b, t + 1], rtol=1e-9,
                                       atol=1e-9)
        assert -total == pytest.approx(res.total_cost[b], rel=1e-9)


def test_rollout_bad_input():
    ctrl = FeedbackController("KCPO/Pendulum-v0")
    x0 = system("KCPO/Pendulum-v0").sample_initial_states(4, 0)
    with pytest.raises(ValueError, match="x0 must have shape"):
        rollout("pendulum", ctrl, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="x0 must be finite"):
        rollout("pendulum", ctrl, np.full((4, 3), math.nan))
    with pytest.raises(ValueError, match="bounds needs lo < hi"):
        rollout("pendulum", ctrl, x0, bounds=(1.0, -1.0))
    with pytest.raises(ValueError, match="bounds lo must be a scalar or end in length 1"):
        rollout("pendulum", ctrl, x0, bounds=([-1.0, -1.0], 1.0))
    with pytest.raises(ValueError, match="do not broadcast"):
        rollout("pendulum", ctrl, x0, bounds=(np.full((3, 1), -1.0), 1.0))
    with pytest.raises(TypeError, match="steps must be an int"):
        rollout("pendulum", ctrl, x0, steps=2.5)

    class NaNPolicy(BasePolicy):
        def _act(self, state, u_lower, u_upper, goal):
            return np.full((state.shape[0], 1), np.nan)

    class RawNaN:  # bypasses BasePolicy's checks: the env contract still refuses it
        def act(self, obs):
            return np.full((4, 1), np.nan)

    with pytest.raises(RuntimeError, match="NaN"):
        rollout("pendulum", NaNPolicy("pendulum"), x0, steps=2)
    with pytest.raises(ValueError, match="actions must be finite"):
        rollout("pendulum", RawNaN(), x0, steps=2)
    assert rollout("pendulum", ctrl, x0, steps=np.int32(3)).u.shape == (4, 3, 1)


def test_direct_env_class_enforces_reset_and_truncates():
    from kcpo_gym.envs.pendulum import PendulumEnv

    env = PendulumEnv()
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(1, np.float32))
    env.reset(seed=0)
    for t in range(1, 101):
        _, _, terminated, truncated, _ = env.step(np.zeros(1, np.float32))
        assert not terminated and truncated == (t == 100)
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(1, np.float32))
    env.reset(seed=1)
    env.step(np.zeros(1, np.float32))
    # under gym.make the TimeLimit wrapper owns the limit, so a longer one is honoured
    long = gym.make("KCPO/Pendulum-v0", max_episode_steps=150)
    long.reset(seed=0)
    for _ in range(149):
        assert not long.step(np.zeros(1, np.float32))[3]
    assert long.step(np.zeros(1, np.float32))[3]


def test_ppo_smoke():
    from stable_baselines3 import PPO

    env = gym.make("KCPO/Pendulum-v0")
    model = PPO("MultiInputPolicy", env, n_steps=512, batch_size=128, n_epochs=2, seed=0,
                device="cpu", verbose=0)
    model.learn(total_timesteps=2048)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)


def test_float32_bound_is_not_a_violation():
    env = make("KCPO/Reacher-v0", constraint_mode="raise", obs_dtype="float64")
    obs, _ = env.reset(seed=0, options={"u_bounds": (-0.1, 0.3)})
    u = np.array([-0.1, 0.3], dtype=np.float32)  # float32(-0.1) < -0.1 by 1.5e-9
    assert float(u[0]) < -0.1
    x = env.unwrapped.state
    obs, _, _, _, info = env.step(u)
    assert info["constraint_violation"] == 0.0 and info["violating_steps"] == 0
    expected = system("KCPO/Reacher-v0").dynamics(x[None], np.array([[-0.1, 0.3]]))[0]
    np.testing.assert_array_equal(obs["state"], expected)  # snapped onto the float64 bound
    with pytest.raises(ValueError, match="violates"):
        env.step(np.array([-0.1001, 0.0], dtype=np.float32))
