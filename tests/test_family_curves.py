"""The OOD curve of a data family, the run identity's curve and data budget, and per-episode
relative costs (SPEC §6: "The OOD curve of a data family", "Closed-loop metrics", "The data
budget").

The mpc protocol is shrunk for speed (a few episodes of 21 steps, pendulum H=20, T=10), as in
``test_mpc_datasets.py``; the curve's labels are checked against the source dataset's own
certified plans and the expert's own re-solve."""

import dataclasses
import json

import numpy as np
import pytest

import kcpo_gym.data as kd
from kcpo_gym import leaderboard, policies
from kcpo_gym.core.files import write_json
from kcpo_gym.experts import mpc
from kcpo_gym.experts.ood_curve import (
    closed_loop_curve_boxes,
    family_ood_curve_id,
    ood_curve_boxes,
)
from kcpo_gym.leaderboard.metrics import iqm, relative_cost_summary, relative_costs
from kcpo_gym.leaderboard.protocol import RunSpec, execute_run
from kcpo_gym.leaderboard.references import (
    REFERENCES_FORMAT,
    REFERENCES_VERSION,
    _file_name,
    compute_references,
)
from kcpo_gym.leaderboard.schema import IDENTITY_FIELDS, identity_mismatch, validate_run
from kcpo_gym.leaderboard.sweep import _ensure_datasets, _resolved

SMALL_ID = "pendulum/mpc-H20-T10-v0"
SMALL_CURVE = "pendulum/oodcurve-H20-T10-v0"
SMALL_EPISODES = {"train": 3, "val": 2, "test": 2, "val_ood": 2, "test_ood": 2}


@pytest.fixture
def small(generating_home, monkeypatch):
    """The real generators on a shrunk mpc protocol, an empty home and no manifest."""
    monkeypatch.setattr(mpc, "EPISODES", SMALL_EPISODES)
    monkeypatch.setattr(mpc, "STEPS", 21)
    return generating_home


def test_family_curve_ids():
    assert family_ood_curve_id("pendulum/boxddp-T10-v0") == "pendulum/oodcurve-T10-v0"
    assert family_ood_curve_id("reacher/boxddp-T20-v0") == "reacher/oodcurve-T20-v0"
    # the mpc family's curve is labelled by its H-step MPC, on its own version's test states
    assert family_ood_curve_id("pendulum/mpc-H40-T10-v0") == "pendulum/oodcurve-H40-T10-v0"
    assert family_ood_curve_id("pendulum/mpc-H40-T10-v1") == "pendulum/oodcurve-H40-T10-v1"
    assert family_ood_curve_id("reacher/mpc-H60-T10-seed2-v0") == \
        "reacher/oodcurve-H60-T10-seed2-v0"
    with pytest.raises(ValueError, match="itself an OOD-curve dataset"):
        family_ood_curve_id("pendulum/oodcurve-T10-v0")
    boxes = closed_loop_curve_boxes("KCPO/Pendulum-v0")
    assert [b["scale"] for b in boxes] == [1.0, 0.8, 0.6, 0.5, 0.4, 0.3]
    assert boxes == [b for b in ood_curve_boxes("KCPO/Pendulum-v0") if b["scale"]]


def test_mpc_curve_is_labelled_by_the_datas_own_mpc(small):
    source = kd.load(SMALL_ID, generate=True, progress=False)
    curve = kd.load(SMALL_CURVE, generate=True, progress=False)
    assert curve.plan_horizon == 20 and curve.metadata["expert"]["name"] == "mpc"
    params = curve.metadata["expert"]["parameters"]
    tol, max_iter = mpc.mpc_settings("KCPO/Pendulum-v0")
    assert (params["horizon"], params["tol"], params["max_iter"]) == (20, tol, max_iter)
    src, s = source["test"], curve["test"]
    N, boxes = src["x_init"].shape[0], ood_curve_boxes("KCPO/Pendulum-v0")
    assert s["x_init"].shape[0] == N * len(boxes) and s["converged"].all()
    for i, box in enumerate(boxes):
        rows = slice(i * N, (i + 1) * N)
        np.testing.assert_array_equal(s["x_init"][rows], src["x_init"])  # the visited states
        np.testing.assert_array_equal(s["t"][rows], src["t"])
        assert (s["u_lower"][rows] == box["lower"]).all()
        assert (s["u_upper"][rows] == box["upper"]).all()
        assert (s["u_plan"][rows] >= s["u_lower"][rows][:, None]).all()
        assert (s["u_plan"][rows] <= s["u_upper"][rows][:, None]).all()
    # at scale 1 the labels are the data's own certified plans: the curve there is mse_test
    np.testing.assert_allclose(s["u_plan"][:N], src["u_plan"], atol=1e-9)
    # elsewhere the MPC's own certified re-solve under that box, from the clipped plan
    i = next(k for k, b in enumerate(boxes) if b["scale"] == 0.5)
    rows = slice(i * N, (i + 1) * N)
    sol, _ = mpc.certified_plans("KCPO/Pendulum-v0", 20, np.array(s["x_init"][rows]),
                                 np.array(s["u_lower"][rows]), np.array(s["u_upper"][rows]),
                                 warm=np.clip(src["u_plan"], -1.0, 1.0))
    np.testing.assert_array_equal(sol["u"].clip(-1.0, 1.0), s["u_plan"][rows])


def test_a_sweep_makes_its_datasets_available_before_any_run(small):
    """The runs to do read datasets the sweep generates first, in the driver, once (a fresh
    machine has no cache: workers must neither race to generate nor each fail on it)."""
    spec = RunSpec(env_id="KCPO/Pendulum-v0", policy="reflexnet", seed=0, epochs=1, horizon=10,
                   dataset_id=SMALL_ID, tracks=("ood_curve",), ood_curve_dataset_id=SMALL_CURVE)
    for dataset_id in (SMALL_ID, SMALL_CURVE):
        with pytest.raises(kd.DatasetNotFoundError):
            kd.load(dataset_id)
    _ensure_datasets([spec, dataclasses.replace(spec, seed=1)])
    for dataset_id in (SMALL_ID, SMALL_CURVE):
        assert kd.load(dataset_id).source == "generated"


def test_relative_costs_by_hand():
    costs = [12.0, None, 9.0, 30.0, 10.0]
    expert = [10.0, 10.0, 10.0, 10.0, 10.0]
    rel = relative_costs(costs, expert)
    np.testing.assert_allclose(rel, [0.2, np.inf, -0.1, 2.0, 0.0], rtol=1e-15, atol=1e-15)
    # the middle half of the sorted [-0.1, 0, 0.2, 2, inf]: trim_mean cuts int(0.25·5) = 1 a side
    assert iqm(rel) == pytest.approx((0.0 + 0.2 + 2.0) / 3)
    out = relative_cost_summary(costs, expert, "rel_cost", "test")
    assert out["rel_cost_median_test"] == pytest.approx(0.2)
    assert out["rel_cost_iqm_test"] == pytest.approx(0.7333333333333334)
    most_diverged = relative_cost_summary([None, None, None, 1.0], [1.0] * 4, "rel_cost", "ood")
    assert most_diverged["rel_cost_median_ood"] is None
    assert "3 of 4 episodes diverged" in most_diverged["rel_cost_median_ood_reason"]
    missing = relative_cost_summary(costs, None, "rel_cost", "test")
    assert missing["rel_cost_iqm_test"] is None and "per-episode" in \
        missing["rel_cost_iqm_test_reason"]
    with pytest.raises(ValueError, match="expert_costs"):
        relative_costs(costs, expert[:3])


def test_run_identity_curve_budget_and_relative_costs(small, monkeypatch):
    """A sweep on the small mpc set: the run records the family's curve (id and sha256) and
    the data budget in its identity, trains on the first K episodes only, and its relative
    costs recompute from its stored per-episode costs and the references' expert costs."""
    assert {"train_episodes", "ood_curve_dataset_id", "ood_curve_sha256"} <= set(IDENTITY_FIELDS)
    ds = kd.load(SMALL_ID, generate=True, progress=False)
    policy = policies.make("reflexnet", "pendulum", seed=0)
    full = policies.fit(policy, ds, epochs=1, progress=False)
    with pytest.raises(ValueError, match="train_episodes: 4 asked, the train split has 3"):
        policies.fit(policy, ds, epochs=1, progress=False, train_episodes=4)
    with pytest.raises(ValueError, match="train_episodes"):
        policies.fit(policy, kd.load("pendulum/boxddp-T10-v0", generate=True, progress=False),
                     epochs=1, progress=False, train_episodes=1)
    one = policies.fit(policies.make("reflexnet", "pendulum", seed=0), ds, epochs=1,
                       progress=False, train_episodes=1)
    assert one[0]["train_loss"] != full[0]["train_loss"]
    # the expert's closed-loop curve: its first box only (each box is 100 MPC steps)
    import kcpo_gym.experts.ood_curve as ood_curve

    first_box = ood_curve.closed_loop_curve_boxes("KCPO/Pendulum-v0")[:1]
    monkeypatch.setattr(ood_curve, "closed_loop_curve_boxes", lambda env_id: first_box)
    refs = compute_references(ds, policies=("random", "zero", "expert", "controller"))
    assert [p["scale"] for p in refs["curve"]] == [1.0]
    assert refs["curve"][0]["episode_cost"]["expert"] == \
        refs["boxes"]["test"]["episode_cost"]["expert"]  # scale 1 is the in-dist box
    cache = small / "home" / "references"
    cache.mkdir(parents=True)

    write_json(cache / _file_name(SMALL_ID), {"format": REFERENCES_FORMAT,
                                              "format_version": REFERENCES_VERSION,
                                              "references": {SMALL_ID: refs}})
    spec = RunSpec(env_id="KCPO/Pendulum-v0", policy="reflexnet", seed=0, epochs=1, horizon=10,
                   dataset_id=SMALL_ID, tracks=("ood_curve", "closed_loop"),
                   train_episodes=2)
    spec = _resolved(spec)  # the curve is not here yet: its bytes are not known
    assert spec.ood_curve_dataset_id == SMALL_CURVE and spec.ood_curve_sha256 is None
    spec = _resolved(spec, _ensure_datasets([spec]))  # had, as the sweep has them
    assert len(spec.ood_curve_sha256) == 64
    run, _ = execute_run(spec)
    validate_run(run, expect=spec.identity())
    assert run["status"] == "ok" and run["train_episodes"] == 2
    assert run["ood_curve_dataset_id"] == SMALL_CURVE
    m = run["metrics"]
    for tag, box in (("test", "test"), ("ood", "test_ood")):
        stored = m[f"closed_loop_episodes_{tag}"]
        expert = refs["boxes"][box]["episode_cost"]["expert"]
        rel = [(np.inf if c is None else c) / e - 1 for c, e in zip(stored["cost"], expert)]
        assert m[f"rel_cost_median_{tag}"] == pytest.approx(float(np.median(rel)), rel=1e-12)
        assert np.mean(stored["success"]) == m[f"success_{tag}"]
        assert np.mean(stored["cost"]) == pytest.approx(m[f"closed_loop_cost_{tag}"])
    other = dataclasses.replace(spec, train_episodes=None)
    assert "train_episodes" in str(identity_mismatch(run, other.identity()))


def test_format_2_runs_upgrade_with_the_curve_they_were_scored_on():
    """A committed run of the first mpc board (format 2) scored its OOD curve against the
    T-step Box-DDP curve: the upgrade records exactly that, so a sweep of the mpc family, whose
    curve is now its own MPC's, refuses to reuse it (naming the field)."""
    import json
    from pathlib import Path

    from kcpo_gym.leaderboard.rescore import rescore_run

    root = Path(__file__).resolve().parents[1]
    stored = json.loads((root / "leaderboards" / "mpc-T10" / "runs" /
                         "pendulum__reflexnet__T10__seed0.json").read_text())
    # the committed board is upgraded: the same file as format 2 wrote it upgrades to it again
    as_written = {k: v for k, v in stored.items()
                  if k not in ("train_episodes", "ood_curve_dataset_id", "ood_curve_sha256")}
    run = rescore_run({**as_written, "format_version": 2})
    for key in ("format_version", "train_episodes", "ood_curve_dataset_id", "ood_curve_sha256"):
        assert run[key] == stored[key], key
    assert run["format_version"] == 3 and run["train_episodes"] is None
    assert run["ood_curve_dataset_id"] == "pendulum/oodcurve-T10-v0"
    assert run["ood_curve_sha256"] == kd.get_entry("pendulum/oodcurve-T10-v0").sha256
    spec = RunSpec(env_id=run["env_id"], policy=run["policy"], seed=0, epochs=run["epochs"],
                   horizon=10, dataset_id=run["dataset_id"], tracks=tuple(run["tracks"]),
                   dataset_sha256=run["dataset_sha256"], resolved_config=run["config"],
                   ood_curve_dataset_id=family_ood_curve_id(run["dataset_id"]),
                   ood_curve_sha256="0" * 64)
    mismatch = identity_mismatch(run, spec.identity())
    assert mismatch is not None and mismatch.startswith("ood_curve_dataset_id")
    assert "pendulum/oodcurve-H40-T10-v0" in mismatch


def test_the_dense_version_keeps_every_step_of_the_same_episodes():
    """v1 (keep 1) runs the very episodes of v0 (keep 10): every step kept, and at v0's kept
    steps its samples (states, plans, costs) equal v0's bit for bit — the extra samples cost no
    extra MPC solve."""
    episodes = {"train": 2, "val": 1, "test": 1, "val_ood": 1, "test_ood": 1}
    sparse, _ = mpc.run_mpc_episodes("KCPO/Pendulum-v0", 20, 10, 0, episodes=episodes,
                                     steps=21, keep=10, progress=False)
    dense, _ = mpc.run_mpc_episodes("KCPO/Pendulum-v0", 20, 10, 0, episodes=episodes,
                                    steps=21, keep=1, progress=False)
    for split, count in episodes.items():
        d, s = dense[split], sparse[split]
        np.testing.assert_array_equal(d["t"], np.repeat(np.arange(21), count))
        kept = d["t"] % 10 == 0
        for field in s:
            np.testing.assert_array_equal(d[field][kept], s[field], err_msg=f"{split} {field}")
    assert mpc.version_keep(mpc.DENSE_VERSION) == 1


def test_budget_sweeps_train_on_the_first_k_episodes_with_as_many_updates(tmp_path):
    """``budget=`` runs the same sweep on the first K train episodes (3 seeds) as a board of
    its own under ``budget/K<k>/``, with the full run's number of gradient updates; the main
    board's protocol records it."""
    assert leaderboard.budget_epochs(40, 100, 10) == 400
    assert leaderboard.budget_epochs(40, 100, 30) == 134  # ceil(4000 / 30)
    assert leaderboard.budget_epochs(40, 100, 100) == 40
    with pytest.raises(ValueError, match="budget: 101 episodes"):
        leaderboard.budget_epochs(40, 100, 101)
    out = tmp_path / "board"
    board = leaderboard.run(envs=["pendulum"], policies=["reflexnet"], seeds=[0], epochs=1,
                            data="mpc", tracks=("imitation",), budget=(50,), executor="local",
                            out_dir=out, progress=False, figures=False, html=False)
    assert board.board["protocol"]["budget"] == {"episodes": [50], "seeds": [0, 1, 2],
                                                 "dirs": ["budget/K50"]}
    assert board.runs[0]["train_episodes"] is None and board.runs[0]["epochs"] == 1
    sub = leaderboard.show(out / "budget" / "K50")
    assert "reflexnet" in sub
    for seed in (0, 1, 2):
        run = json.loads((out / "budget" / "K50" / "runs" /
                          f"pendulum__reflexnet__T10__seed{seed}.json").read_text())
        assert (run["train_episodes"], run["epochs"]) == (50, 2)
    with pytest.raises(ValueError, match="episodes: the boxddp data has no episodes"):
        leaderboard.run(envs=["pendulum"], policies=["reflexnet"], seeds=[0], epochs=1,
                        episodes=3, out_dir=tmp_path / "x", executor="local", progress=False)

