"""The mpc family's certificate implies the label contract (SPEC §4b): no bounded descent lowers a
certified label's H-step cost by more than 1e-4·max(1, |J|).

The check is the one of ``tests/mpc_support.py`` (L-BFGS-B inside the box on the true H-step
cost, from the label); here on every label of small generated sets, on 200 labels per split of
the published pendulum set, and on the published label that the residual alone certified wrongly
(pendulum test_ood sample 19, t = 0). The cold-retry path of the generator is exercised with a
warm start that cannot certify."""

import warnings

import numpy as np
import pytest
import torch
from mpc_support import CONTRACT, descent_gain, horizon_cost_and_grad, split_gains

import kcpo_gym.data as kd
from kcpo_gym.data.schema import SPLITS
from kcpo_gym.envs import system
from kcpo_gym.experts import BoxDDPExpert, mpc

PUBLISHED = "pendulum/mpc-H40-T10-v0"
#: The published v0 labels above the contract (benchmarks/results/mpc_label_check.md); the
#: v0 files stay as published.
KNOWN_V0_EXCEPTIONS = {("test_ood", 19)}


def test_the_gradient_of_the_check_is_autograd_of_the_rollout():
    env_system = system("pendulum")
    rng = np.random.default_rng(0)
    x0 = env_system.sample_initial_states(1, rng)[0]
    u = rng.uniform(-2, 2, (15, 1))
    J, grad = horizon_cost_and_grad(env_system, x0, u)
    x, ut, Jt = torch.tensor(x0[None]), torch.tensor(u, requires_grad=True), 0.0
    for t in range(15):
        Jt = Jt + env_system.stage_cost(x, ut[t:t + 1])[0]
        x = env_system.dynamics(x, ut[t:t + 1])
    Jt = Jt + env_system.final_cost(x)[0]
    Jt.backward()
    assert abs(J - Jt.item()) <= 1e-12 * abs(J)
    np.testing.assert_allclose(grad, ut.grad.numpy(), rtol=1e-10, atol=1e-12)


def test_the_certificate_rejects_the_published_label_the_residual_passed():
    ds = kd.load(PUBLISHED)
    s = ds["test_ood"]
    i = 19
    x0, lo, hi, label = s["x_init"][i], s["u_lower"][i], s["u_upper"][i], s["u_plan"][i]
    assert s["t"][i] == 0 and abs(s["cost"][i] - 0.0326) < 1e-4 and s["converged"][i]
    before = descent_gain(ds.env_id, x0, lo, hi, label)
    assert before.gain > 5 * CONTRACT  # the label breaks the contract
    tol, max_iter = mpc.mpc_settings(ds.env_id)
    old = BoxDDPExpert(ds.env_id, horizon=40, tol=tol, max_iter=max_iter)  # the v0 certificate
    kept = old.plan(x0[None], lo[None], hi[None], u_init=label[None])
    assert bool(kept.converged[0]) and int(kept.iterations[0]) == 0  # certified as it is
    expert, _ = mpc.mpc_experts(ds.env_id, 40)
    assert expert.decrease_tol == mpc.DECREASE_TOL
    new = expert.plan(x0[None], lo[None], hi[None], u_init=label[None])
    assert int(new.iterations[0]) >= 1  # the label is not certified: the solver goes on
    assert bool(new.converged[0])
    assert float(new.cost[0]) < s["cost"][i] - 5 * CONTRACT * max(1.0, s["cost"][i])
    after = descent_gain(ds.env_id, x0, lo, hi, new.u[0].numpy())
    assert after.gain <= CONTRACT


def test_every_label_of_a_small_generated_set_passes_the_descent():
    # the generator's protocol on one episode per split, kept steps t = 0, 10, 20
    splits, counts = mpc.run_mpc_episodes("KCPO/Pendulum-v0", 20, 10,
                                          episodes={s: 1 for s in SPLITS}, steps=21,
                                          progress=False)
    assert counts["unconverged_plans"] == 0
    for split, arrays in splits.items():
        assert arrays["converged"].all() and arrays["t"].tolist() == [0, 10, 20]
        gains = split_gains("KCPO/Pendulum-v0", arrays)
        assert gains.max() <= CONTRACT, (split, gains.argmax(), gains.max())


@pytest.mark.parametrize("split", SPLITS)
def test_published_pendulum_labels_meet_the_contract_but_the_known_one(split):
    ds = kd.load(PUBLISHED)
    s = ds[split]
    rows = np.unique(np.concatenate([
        np.random.default_rng([7, SPLITS.index(split)]).choice(s.n_samples, 200, replace=False),
        np.array([i for sp, i in KNOWN_V0_EXCEPTIONS if sp == split], dtype=np.int64)]))
    assert rows.size >= 200
    gains = split_gains(ds.env_id, s, rows)
    above = {(split, int(i)) for i, g in zip(rows, gains) if g > CONTRACT}
    assert above == {e for e in KNOWN_V0_EXCEPTIONS if e[0] == split}


def test_the_cold_retry_certifies_what_the_warm_start_cannot(monkeypatch):
    # a warm solve of 2 iterations certifies no swing-up plan: every one goes to the retry
    # (the re-solve rule inside label())
    monkeypatch.setattr(mpc, "mpc_settings", lambda env_id: (1e-5, 2))
    recipe = mpc.current_recipe("KCPO/Pendulum-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        splits, counts = mpc.run_mpc_episodes("KCPO/Pendulum-v0", 20, 10,
                                              episodes={"train": 2, "test_ood": 2}, steps=11,
                                              keep=10, progress=False, recipe=recipe)
    assert counts["retried_plans"] >= 4  # the warm start certified none
    assert counts["unconverged_plans"] == 0
    for arrays in splits.values():
        assert arrays["converged"].all()
        assert (arrays["iterations"][arrays["t"] == 0] > 2).all()  # the retry's iterations
        assert split_gains("KCPO/Pendulum-v0", arrays).max() <= CONTRACT
