"""``policies.fit``: history, determinism, no test split read, learning; the metric
definitions it shares with ``evaluate`` and the leaderboard."""

from __future__ import annotations

from collections.abc import Mapping

import gymnasium as gym
import numpy as np
import pytest
import torch

import kcpo_gym  # noqa: F401 - registers the envs
from kcpo_gym import policies
from kcpo_gym.data import load as load_dataset
from kcpo_gym.leaderboard import metrics

SMALL = {"kcpo": {"hidden_dim": 16, "aux_hidden_dim": 16},
         "riccatinet": {"hidden_dim": 16, "aux_hidden_dim": 16},
         "reflexnet": {"hidden_dim": 16}, "rnn": {"hidden_dim": 16}}


class Subset(Mapping):
    """The first rows of each split of a published dataset; records which splits are read."""

    def __init__(self, dataset_id: str, rows: dict[str, int]):
        full = load_dataset(dataset_id)
        self.metadata = dict(full.metadata)
        self._splits = {s: {k: np.array(v)[:rows.get(s, 20)] for k, v in full[s].items()}
                        for s in full}
        self.read: list[str] = []

    def __getitem__(self, split):
        self.read.append(split)
        return self._splits[split]

    def __iter__(self):
        return iter(self._splits)

    def __len__(self):
        return len(self._splits)


def small_data(env="pendulum", train=200):
    return Subset(f"{env}/boxddp-T10-v0", {"train": train, "val": 50, "val_ood": 50})


def test_history_and_dataset_id():
    p = policies.make("reflexnet", "pendulum", **SMALL["reflexnet"])
    data = small_data()
    history = policies.fit(p, data, epochs=3, batch_size=64, progress=False)
    assert [h["epoch"] for h in history] == [1, 2, 3]
    for h in history:
        assert set(h) == {"epoch", "train_loss", "val_mse", "val_ood_mse", "seconds"}
        assert all(np.isfinite(h[k]) and h[k] >= 0 for k in h)
    assert p.dataset_id == "pendulum/boxddp-T10-v0"


@pytest.mark.parametrize("name", ["kcpo", "reflexnet", "riccatinet", "rnn"])
def test_fit_never_reads_the_test_splits(name):
    data = small_data("reacher", train=50)
    policies.fit(policies.make(name, "reacher", **SMALL[name]), data, epochs=1, progress=False)
    assert set(data.read) == {"train", "val", "val_ood"}


@pytest.mark.parametrize("name", ["kcpo", "reflexnet", "riccatinet", "rnn"])
def test_same_seed_same_weights(name):
    """make(seed=k) + fit(seed=k) twice on the CPU: identical weights; another seed differs."""
    def run(seed):
        p = policies.make(name, "pendulum", seed=seed, **SMALL[name])
        policies.fit(p, small_data(train=120), epochs=2, batch_size=40, seed=seed,
                     progress=False)
        return p.state_dict()

    a, b, c = run(0), run(0), run(1)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


@pytest.mark.parametrize("name", ["kcpo", "reflexnet", "riccatinet", "rnn"])
def test_a_short_run_lowers_the_validation_mse(name):
    p = policies.make(name, "pendulum", **{**SMALL[name], **({"hidden_dim": 32}
                                                                if name == "rnn" else {})})
    data = small_data(train=300)
    before = metrics.imitation_mse(metrics.plan_split(p, data["val"]), data["val"]["u"])
    history = policies.fit(p, data, epochs=8, batch_size=50, lr=3e-3, progress=False)
    assert history[-1]["val_mse"] < 0.7 * before


def test_fit_checks_its_inputs():
    p = policies.make("reflexnet", "pendulum", **SMALL["reflexnet"])
    with pytest.raises(ValueError, match="KCPO/Reacher-v0"):
        policies.fit(p, small_data("reacher"), epochs=1, progress=False)
    with pytest.raises(ValueError, match="epochs"):
        policies.fit(p, small_data(), epochs=-1, progress=False)
    with pytest.raises(TypeError, match="dataset"):
        policies.fit(p, 3, epochs=1, progress=False)
    q = policies.make("reflexnet", "pendulum", horizon=5, **SMALL["reflexnet"])
    with pytest.raises(ValueError, match="horizon"):
        policies.fit(q, small_data(), epochs=1, progress=False)


def test_fit_takes_a_dataset_id():
    p = policies.make("reflexnet", "pendulum", hidden_dim=4)
    history = policies.fit(p, "pendulum/boxddp-T10-v0", epochs=1, batch_size=500,
                           progress=False)
    assert len(history) == 1 and p.dataset_id == "pendulum/boxddp-T10-v0"


# -- metric definitions ---------------------------------------------------------------------------
def test_imitation_mse_and_max_violation():
    u = np.array([[[0.5], [2.5]], [[-1.5], [0.0]]])  # [N=2, T=2, m=1]
    lo, hi = np.array([[-1.0], [-1.0]]), np.array([[2.0], [1.0]])
    assert metrics.max_violation(u, lo, hi) == 0.5
    assert metrics.max_violation(np.zeros((2, 2, 1)), lo, hi) == 0.0
    assert metrics.imitation_mse(u, np.zeros_like(u)) == pytest.approx((0.25 + 6.25 + 2.25) / 4)
    with pytest.raises(ValueError, match="shape"):
        metrics.imitation_mse(u, u[:, :1])


class _FixedPlans:
    """A fake policy: plan returns stored controls (chosen per split by its upper bound), some
    outside the box, whatever the box."""

    def __init__(self, plans):
        self.plans = plans

    def plan(self, x_init, u_lower, u_upper, goal=None):
        return torch.from_numpy(self.plans[float(u_upper[0, 0])])


def test_imitation_metrics_of_a_policy():
    # a learned policy (KCPO on the reacher: m = 2, goal-conditioned): the expected numbers from
    # policy.plan on the split tensors and arithmetic written out here
    p = policies.make("kcpo", "reacher", **SMALL["kcpo"])
    data = small_data("reacher")
    m = metrics.imitation_metrics(p, data)
    assert set(m) == {"mse_test", "mse_test_ood", "max_violation"}
    worst = 0.0
    for split in ("test", "test_ood"):
        s = {k: torch.from_numpy(np.array(v, dtype=np.float64)) for k, v in data[split].items()}
        with torch.no_grad():
            u = p.plan(s["x_init"], s["u_lower"], s["u_upper"], s["goal"]).double().numpy()
        expert = s["u"].numpy()
        N, T, n_ctrl = expert.shape
        assert u.shape == (N, T, n_ctrl) and n_ctrl == 2
        diff = u - expert
        assert m[f"mse_{split}"] == pytest.approx((diff * diff).sum() / (N * T * n_ctrl),
                                                  rel=1e-12, abs=0), split
        lo, hi = s["u_lower"].numpy()[:, None, :], s["u_upper"].numpy()[:, None, :]
        worst = max(worst, (lo - u).max(), (u - hi).max(), 0.0)
    assert worst == 0.0 and m["max_violation"] == 0.0  # plans stay in their boxes exactly
    # a fake policy with controls outside the box: N = 2, T = 3, m = 2, answers by hand
    def split(bound, u):
        return {"x_init": np.zeros((2, 4)), "u_lower": np.full((2, 2), -bound),
                "u_upper": np.full((2, 2), bound), "u": u}

    zeros = np.zeros((2, 3, 2))
    in_dist = zeros.copy()
    in_dist[..., 0] = 2.0  # 6 of 12 elements 2.0 off the expert, 1.0 above the box (hi = 1)
    ood = zeros.copy()
    ood[1, 2, 1] = -3.5  # one element 3.5 off the expert, 1.5 below the box (lo = -2)
    ood[0, 0, 0] = 1.0  # inside the box, 1.0 off the expert
    fake = _FixedPlans({1.0: in_dist, 2.0: ood})
    boxes = {"test": split(1.0, zeros), "test_ood": split(2.0, zeros + 0.5)}
    got = metrics.imitation_metrics(fake, boxes)
    assert got["mse_test"] == 6 * 2.0 ** 2 / 12 == 2.0
    # OOD: the expert is 0.5 everywhere, so 10 elements are 0.5 off, one 4.0, one 0.5
    assert got["mse_test_ood"] == pytest.approx((10 * 0.25 + 16.0 + 0.25) / 12, rel=1e-15)
    assert got["max_violation"] == 1.5  # the worst over both splits
    only_test = metrics.imitation_metrics(fake, boxes, splits=("test",))
    assert only_test == {"mse_test": 2.0, "max_violation": 1.0}


def test_closed_loop_cost_equals_single_env_episodes():
    """The native vector env's closed loop gives each single env's episode cost."""
    controller = policies.FeedbackController("KCPO/Reacher-v0")
    data = small_data("reacher")
    s = data["test_ood"]
    x0, lo, hi, goal = (np.array(s[k][:3]) for k in ("x_init", "u_lower", "u_upper", "goal"))
    r = metrics.closed_loop(controller, "reacher", x0, lo, hi, goal, steps=40)
    expected = []
    for i in range(3):
        env = gym.make("KCPO/Reacher-v0", max_episode_steps=40,
                       u_bounds=(lo.min(axis=0), hi.max(axis=0)))
        obs, _ = env.reset(options={"state": x0[i], "u_bounds": (lo[i], hi[i]),
                                    "goal": goal[i]})
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(controller.act(obs))
            total -= reward
            done = terminated or truncated
        expected.append(total)
    assert np.allclose(r.cost, expected, rtol=1e-12, atol=1e-12)
    assert r.violation == 0.0 and not r.diverged.any()


def test_closed_loop_metrics_keys():
    p = policies.make("reflexnet", "pendulum", hidden_dim=8)
    out = metrics.closed_loop_metrics(p, small_data(), steps=5)
    assert set(out) == {"closed_loop_cost_test", "closed_loop_cost_ood", "closed_loop_diverged",
                        "closed_loop_max_violation"}
    assert out["closed_loop_max_violation"] == 0.0 and out["closed_loop_diverged"] == 0
