"""The one closed-loop runner (envs.rollout.run_closed_loop): rollout, the leaderboard's
closed_loop and the episode recorder share it; a diverged sub-env is masked, not an error."""

import gymnasium as gym
import numpy as np
import pytest

import kcpo_gym  # noqa: F401
from kcpo_gym.data import load
from kcpo_gym.envs import rollout, system
from kcpo_gym.envs.recording import run_episode
from kcpo_gym.envs.rollout import make_vector_env, run_closed_loop
from kcpo_gym.leaderboard import metrics
from kcpo_gym.policies import FeedbackController, RandomPolicy, ZeroPolicy, load_pretrained

CARTPOLE = "KCPO/CartpoleSwingUp-v0"
B = 8

# a diverging row drives the feedback law far outside the box: its float32 cast overflows
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")


def cartpole_test(k=B):
    s = load("cartpole-swingup/boxddp-T10-v0")["test"]
    return tuple(np.array(s[key][:k]) for key in ("x_init", "u_lower", "u_upper"))


class Spy:
    """Wraps a policy; fails on any non-finite observation and records the batch shapes."""

    def __init__(self, policy):
        self.policy, self.shapes, self.resets = policy, [], 0

    def reset(self):
        self.resets += 1

    def act(self, obs):
        for key, value in obs.items():
            assert np.isfinite(value).all(), f"non-finite obs[{key!r}] handed to the policy"
        self.shapes.append(obs["state"].shape)
        return self.policy.act(obs)


@pytest.mark.parametrize("make_policy", [lambda: FeedbackController(CARTPOLE),
                                         lambda: RandomPolicy(CARTPOLE, seed=0),
                                         lambda: load_pretrained("kcpo", CARTPOLE)],
                         ids=["controller", "random", "kcpo-zoo"])
def test_a_diverged_row_is_masked_not_raised(make_policy):
    x0, lo, hi = cartpole_test()
    bad = x0.copy()
    bad[1, 4] = 1e200  # float64-finite, inf as a float32 observation
    spy = Spy(make_policy())
    r = metrics.closed_loop(spy, "cartpole-swingup", bad, lo, hi)
    assert r.diverged.tolist() == [i == 1 for i in range(B)]
    assert r.cost[1] == np.inf and np.isnan(r.final_state[1]).all()
    assert np.isfinite(np.delete(r.cost, 1)).all()
    assert set(spy.shapes) == {(B, 5)} and len(spy.shapes) == 100 and spy.resets == 1


@pytest.mark.parametrize("make_policy", [lambda: FeedbackController(CARTPOLE),
                                         lambda: load_pretrained("kcpo", CARTPOLE)],
                         ids=["controller", "kcpo-zoo"])
@pytest.mark.parametrize("value", [1e200, 1e30], ids=["at-reset", "mid-episode"])
def test_batch_mates_of_a_diverged_row_are_bit_identical(make_policy, value):
    """Rows that do not diverge give the same bits as in the batch with a healthy row in its
    place (the runner keeps the batch shape) and, for the controller (no BLAS), as in the batch
    without that row."""
    x0, lo, hi = cartpole_test()
    bad = x0.copy()
    bad[2, 4] = value
    r = metrics.closed_loop(make_policy(), CARTPOLE, bad, lo, hi)
    assert r.diverged.tolist() == [i == 2 for i in range(B)] and r.cost[2] == np.inf
    healthy = metrics.closed_loop(make_policy(), CARTPOLE, x0, lo, hi)
    keep = np.arange(B) != 2
    assert not healthy.diverged.any()
    np.testing.assert_array_equal(r.cost[keep], healthy.cost[keep])
    np.testing.assert_array_equal(r.final_state[keep], healthy.final_state[keep])
    if isinstance(make_policy(), FeedbackController):
        without = metrics.closed_loop(make_policy(), CARTPOLE, x0[keep], lo[keep], hi[keep])
        np.testing.assert_array_equal(r.cost[keep], without.cost)
        np.testing.assert_array_equal(r.final_state[keep], without.final_state)


def test_a_terminated_row_never_reenters_after_the_autoreset():
    """With float64 observations the bad row's observation is finite; its state overflows on
    the first step (terminated), the vector env autoresets it on the next: it stays masked."""
    x0, lo, hi = cartpole_test()
    bad = x0.copy()
    bad[1, 4] = 1e200  # its square overflows: non-finite after the first step
    env = make_vector_env(CARTPOLE, B, u_bounds=(lo.min(axis=0), hi.max(axis=0)),
                          obs_dtype="float64", max_episode_steps=30)
    spy = Spy(ZeroPolicy(CARTPOLE))  # finite for any finite state (the controller cubes θ̇)
    r = run_closed_loop(env, spy, 30, options={"state": bad, "u_bounds": (lo, hi)})
    env.close()
    assert r.diverged.tolist() == [i == 1 for i in range(B)]
    assert r.steps.tolist() == [1 if i == 1 else 30 for i in range(B)]
    assert r.total_cost[1] == np.inf and np.isnan(r.final_state[1]).all()
    assert np.isnan(r.cost[1, 1:]).all() and np.isnan(r.x[1, 2:]).all()
    assert (r.violation[1, 1:] == 0).all() and not np.isfinite(r.x[1, 1]).all()
    keep = np.arange(B) != 1
    env = make_vector_env(CARTPOLE, B - 1, u_bounds=(lo.min(axis=0), hi.max(axis=0)),
                          obs_dtype="float64", max_episode_steps=30)
    ref = run_closed_loop(env, ZeroPolicy(CARTPOLE), 30,
                          options={"state": x0[keep], "u_bounds": (lo[keep], hi[keep])})
    env.close()
    np.testing.assert_array_equal(r.total_cost[keep], ref.total_cost)
    np.testing.assert_array_equal(r.x[keep], ref.x)


@pytest.mark.parametrize("env_id", ["KCPO/Pendulum-v0", CARTPOLE, "KCPO/Reacher-v0",
                                    "KCPO/DifferentialDrive-v0"])
def test_rollout_and_closed_loop_are_one_runner(env_id):
    env_system = system(env_id)
    drawn = env_system.sample_initial_states(6, 3)
    x0, goal = drawn if env_system.goal_conditioned else (drawn, None)
    x0 = np.array(x0)
    x0[4, -1] = 1e300  # one diverged row too
    lo, hi = env_system.bounds_ood
    lo, hi = np.tile(lo, (6, 1)), np.tile(hi, (6, 1))
    policy = FeedbackController(env_id)
    r = rollout(env_id, policy, x0, (lo, hi), goal=goal)
    c = metrics.closed_loop(policy, env_id, x0, lo, hi, goal)
    assert c.diverged.tolist() == r.diverged.tolist() == [i == 4 for i in range(6)]
    np.testing.assert_array_equal(r.total_cost, c.cost)
    np.testing.assert_array_equal(r.final_state, c.final_state)
    assert c.violation == r.violation.max()
    # the per-step costs add up (in step order) to the episode cost
    ok = ~r.diverged
    np.testing.assert_allclose(np.nansum(r.cost[ok], axis=1), r.total_cost[ok], rtol=1e-12)


@pytest.mark.parametrize("env_id", ["KCPO/Pendulum-v0", CARTPOLE])
def test_closed_loop_equals_single_env_episodes(env_id):
    """The batched closed loop gives each single env's episode cost, float32 observations."""
    env_system = system(env_id)
    x0 = env_system.sample_initial_states(4, 5)
    lo, hi = env_system.bounds_in_dist
    lo, hi = lo * np.linspace(0.3, 1.0, 4)[:, None], hi * np.linspace(1.0, 0.3, 4)[:, None]
    policy = FeedbackController(env_id)
    r = metrics.closed_loop(policy, env_id, x0, lo, hi, steps=50)
    for i in range(4):
        env = gym.make(env_id, max_episode_steps=50, u_bounds=(lo.min(axis=0), hi.max(axis=0)))
        obs, _ = env.reset(options={"state": x0[i], "u_bounds": (lo[i], hi[i])})
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy.act(obs))
            total -= reward
            done = terminated or truncated
        assert r.cost[i] == pytest.approx(total, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(r.final_state[i], obs["state"], rtol=1e-6)


@pytest.mark.filterwarnings("ignore:.*The reward is an inf value")
def test_a_sync_vector_env_runs_like_the_native_one():
    """An env without a native vector env runs in Gymnasium's SyncVectorEnv."""
    env_id = "KCPOTest/PendulumNoVector-v0"
    gym.register(id=env_id, entry_point="kcpo_gym.envs.pendulum:PendulumEnv",
                 max_episode_steps=100)
    try:
        x0 = system("KCPO/Pendulum-v0").sample_initial_states(5, 2)
        x0[3, 2] = 1e200
        sync = make_vector_env(env_id, 5)
        assert isinstance(sync, gym.vector.SyncVectorEnv)
        native = make_vector_env("KCPO/Pendulum-v0", 5)
        policy = FeedbackController("KCPO/Pendulum-v0")
        a, b = (run_closed_loop(env, policy, 100, options={"state": x0})
                for env in (sync, native))
        assert a.diverged.tolist() == b.diverged.tolist() == [False, False, False, True, False]
        np.testing.assert_allclose(a.total_cost, b.total_cost, rtol=1e-12)
        np.testing.assert_array_equal(a.final_state[:3], b.final_state[:3])
    finally:
        del gym.registry[env_id]
    assert not hasattr(metrics, "_LockstepEnvs")


def test_closed_loop_metrics_count_divergence_and_the_mean_is_inf():
    x0, lo, hi = cartpole_test()
    bad = x0.copy()
    bad[0, 4] = 1e200
    data = {"test": {"x_init": bad, "u_lower": lo, "u_upper": hi},
            "test_ood": {"x_init": x0, "u_lower": lo * 0.5, "u_upper": hi * 0.5}}
    out = metrics.closed_loop_metrics(FeedbackController(CARTPOLE), data)
    assert out["closed_loop_cost_test"] == np.inf and out["closed_loop_diverged"] == 1
    assert np.isfinite(out["closed_loop_cost_ood"]) and out["closed_loop_max_violation"] == 0.0


def test_run_episode_records_a_diverged_episode():
    env = gym.make("KCPO/Pendulum-v0", render_mode="rgb_array", max_episode_steps=10)
    spy = Spy(FeedbackController("KCPO/Pendulum-v0"))
    ep = run_episode(env, spy, 0, {"state": [1.0, 0.0, 1e200]}, record=True)
    assert ep.diverged and ep.episode_return == -np.inf and ep.steps == 0 and not spy.shapes
    ep = run_episode(env, spy, 0, record=True)
    assert not ep.diverged and ep.steps == 10 and len(ep.frames) == 11
    assert spy.shapes == [(1, 3)] * 10
    env.close()
