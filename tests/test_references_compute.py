"""The closed-loop references computed, not read from the published file: the ``expert``
reference of a receding-horizon (mpc) dataset is the data's own H-step MPC.

A tiny mpc dataset (the generator's protocol on one episode per split, start states only) is
generated and its references computed through :func:`compute_references`; the expert's cost and
success must be those of ``ExpertPolicy.from_dataset_metadata`` re-run here, with the data's H
(the myopic T-step expert gives other numbers)."""

import numpy as np

import kcpo_gym.data as kd
from kcpo_gym.data.schema import SPLITS
from kcpo_gym.experts import mpc, ood_curve
from kcpo_gym.leaderboard.metrics import closed_loop, episode_starts
from kcpo_gym.leaderboard.references import compute_references, expert_policy, success
from kcpo_gym.policies import ExpertPolicy


def test_the_expert_reference_of_an_mpc_dataset_is_its_own_mpc(tmp_path, monkeypatch):
    monkeypatch.setattr(mpc, "EPISODES", {s: 1 for s in SPLITS})
    monkeypatch.setattr(mpc, "STEPS", 1)  # the start states only
    boxes = ood_curve.closed_loop_curve_boxes  # the expert's curve on its first box only
    monkeypatch.setattr(ood_curve, "closed_loop_curve_boxes", lambda env_id: boxes(env_id)[:1])
    path = mpc.generate_mpc_dataset("pendulum/mpc-H20-T10-v0", tmp_path / "p.h5",
                                    progress=False)
    with kd.open_dataset(path) as ds:
        assert ds.plan_horizon == 20 and ds.horizon == 10
        policy = expert_policy(ds)
        assert isinstance(policy, ExpertPolicy) and policy.horizon == 20
        refs = compute_references(ds)
        assert refs["mpc_horizon"] == 20
        for box in ("test", "test_ood"):
            x0, lo, hi, goal = episode_starts(ds[box])
            again = closed_loop(ExpertPolicy.from_dataset_metadata(ds.metadata), ds.env_id,
                                x0, lo, hi, goal)
            entry = refs["boxes"][box]
            assert entry["J"]["expert"] == float(np.mean(again.cost)) == entry["J_expert"]
            ok = success(ds.env_id, again.final_state, again.goal)
            assert entry["success"]["expert"] == float(np.mean(ok))
            assert entry["episode_success"]["expert"] == [bool(v) for v in ok]
            myopic = closed_loop(ExpertPolicy(ds.env_id, horizon=10), ds.env_id, x0, lo, hi, goal)
            assert float(np.mean(myopic.cost)) != entry["J_expert"]  # the test can tell them apart
