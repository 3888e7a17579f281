"""The box board's leaderboard side (SPEC §6 "Box families", "The generalization gap", "The
closed-loop OOD curve"): the protocol's families and curve scales, their run identity, the
``closed_loop_families`` track, the data's MPC under each family's recorded boxes, and the
board's family tables, gap and figures.

The mpc protocol is shrunk for speed as in ``test_family_curves.py`` (a few pendulum episodes
of 21 steps, H = 20); families are scored on 3 episodes (the 2 test starts, cycled)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import kcpo_gym.data as kd
from kcpo_gym import leaderboard
from kcpo_gym.envs.box_families import FAMILIES as ALL_FAMILIES
from kcpo_gym.envs.box_families import draw_boxes
from kcpo_gym.experts import mpc
from kcpo_gym.leaderboard import metrics as lb_metrics
from kcpo_gym.leaderboard import references as refs_module
from kcpo_gym.leaderboard.protocol import Protocol, RunSpec, execute_run
from kcpo_gym.leaderboard.references import (
    box_references,
    cycled_starts,
    episode_record,
    expert_policy,
)
from kcpo_gym.leaderboard.schema import IDENTITY_FIELDS, identity_mismatch, validate_run
from kcpo_gym.leaderboard.sweep import _ensure_datasets, _resolved

SMALL_ID = "pendulum/mpc-H20-T10-v0"
SMALL_EPISODES = {"train": 3, "val": 2, "test": 2, "val_ood": 2, "test_ood": 2}
FAMILIES = ("train", "skewed")
STEPS = 5


@pytest.fixture
def small(generating_home, monkeypatch):
    """The real generators on a shrunk mpc protocol, an empty home and no manifest; the
    curve's fewest episodes per scale shrunk to 3, every closed-loop episode to STEPS steps
    (the policies', the references' and the recomputation's alike)."""
    monkeypatch.setattr(mpc, "EPISODES", SMALL_EPISODES)
    monkeypatch.setattr(mpc, "STEPS", 21)
    monkeypatch.setattr(refs_module, "CURVE_EPISODES", 3)
    full = lb_metrics.closed_loop

    def short(policy, env_id, x0, u_lower, u_upper, goal=None, steps=None):
        return full(policy, env_id, x0, u_lower, u_upper, goal, STEPS if steps is None else steps)

    monkeypatch.setattr(lb_metrics, "closed_loop", short)  # every closed loop: STEPS steps
    return generating_home


def test_the_protocol_records_families_only_when_set():
    base = Protocol(envs=("pendulum",), seeds=(0,), epochs=1, data="mpc")
    assert base.record() == {"envs": ["KCPO/Pendulum-v0"], "seeds": [0], "epochs": 1,
                             "horizon": 10, "tracks": [], "data": "mpc", "episodes": None,
                             "batch_size": 100}
    assert RunSpec(env_id="KCPO/Pendulum-v0", policy="kcpo", seed=0, epochs=1, horizon=10,
                   dataset_id=SMALL_ID, tracks=()).box_identity() == {}
    boxes = dataclasses.replace(base, families=("train", "grown", "train"), family_episodes=5,
                                curve_scales=(1.6, 0.25), control=("rnn",),
                                control_seeds=(0, 1))
    assert boxes.families == ("train", "grown") and "closed_loop_families" in boxes.tracks
    record = boxes.record()
    assert record["families"] == {"names": ["train", "grown"], "episodes": 5, "seed": 0}
    assert record["curve_scales"] == [1.6, 0.25]
    assert record["control"] == {"policies": ["rnn"], "seeds": [0, 1]}
    assert Protocol.from_record(record) == boxes
    specs = boxes.specs(["kcpo", "rnn+box"])
    assert [(s.policy, s.seed) for s in specs] == [("kcpo", 0), ("rnn+box", 0), ("rnn", 0),
                                                   ("rnn", 1)]
    assert specs[0].identity()["families"] == ["train", "grown"]
    assert specs[0].identity()["curve_scales"] == [1.6, 0.25]
    with pytest.raises(ValueError, match="families: unknown box family 'wide'"):
        dataclasses.replace(base, families=("wide",))
    with pytest.raises(ValueError, match="closed_loop_families needs the box families"):
        dataclasses.replace(base, tracks=("closed_loop_families",))
    with pytest.raises(ValueError, match="curve_scales"):
        dataclasses.replace(base, curve_scales=(1.0, -0.5))
    assert boxes.contradiction({"families": ("train",)}).startswith("--families train")
    box_preset = leaderboard.presets.PRESETS["mpc-boxes"]
    assert box_preset["epochs"] * 200 * 100 // box_preset["batch_size"] == 1600
    assert leaderboard.presets.preset_policies("mpc-boxes") == [
        "kcpo", "reflexnet+box", "riccatinet+box", "rnn+box"]


def test_the_identity_refuses_a_run_scored_under_other_families():
    assert {"families", "family_episodes", "family_seed", "curve_scales"} <= set(IDENTITY_FIELDS)
    spec = RunSpec(env_id="KCPO/Pendulum-v0", policy="kcpo", seed=0, epochs=1, horizon=10,
                   dataset_id=SMALL_ID, tracks=("closed_loop_families",), families=FAMILIES,
                   family_episodes=3)
    run = dict(spec.identity())
    assert identity_mismatch(run, spec.identity()) is None
    other = dataclasses.replace(spec, families=("train", "grown"))
    assert identity_mismatch(run, other.identity()).startswith("families: the run has "
                                                               "['train', 'skewed']")
    more = dataclasses.replace(spec, family_episodes=40)
    assert identity_mismatch(run, more.identity()).startswith("family_episodes")
    # a stored run from before the families (no field) is a run with none
    old = {k: v for k, v in run.items() if k not in ("families", "family_episodes",
                                                     "family_seed")}
    old["tracks"] = []
    blind = dataclasses.replace(spec, families=(), tracks=())
    assert identity_mismatch(old, blind.identity()) is None
    assert identity_mismatch(old, dataclasses.replace(spec, tracks=()).identity()) \
        .startswith("families: the run has None")


def test_families_track_and_references_recompute_from_the_recorded_boxes(small, monkeypatch):
    """A run under two families records each family's boxes (the seeded draw), its costs and
    successes; the data's MPC under those boxes is in the references, recomputes from the
    boxes recorded there, and the run's relative costs are against it episode by episode."""
    ds = kd.load(SMALL_ID, generate=True, progress=False)
    refs = box_references(SMALL_ID, tuple(ALL_FAMILIES), 3, 0)["families"]
    x0, goal = cycled_starts(ds["test"], 3)
    np.testing.assert_array_equal(x0[2], x0[0])  # 2 starts, cycled to 3 episodes
    for family in ALL_FAMILIES:  # every family: the MPC again on the boxes recorded
        entry = refs[family]
        lower, upper = draw_boxes("KCPO/Pendulum-v0", family, 3, seed=0)
        assert entry["lower"] == lower.tolist() and entry["upper"] == upper.tolist()
        again = lb_metrics.closed_loop(expert_policy(ds), "KCPO/Pendulum-v0", x0,
                            np.array(entry["lower"]), np.array(entry["upper"]), goal)
        assert episode_record(again, "KCPO/Pendulum-v0")["cost"] == \
            entry["episode_cost"]["expert"]
        assert entry["expert_fails"] == (entry["success"]["expert"] < 0.5)
    cached = list((small / "home" / "references").glob("*__boxes.json"))
    assert len(cached) == 1
    assert box_references(SMALL_ID, FAMILIES[:1], 3, 0)["families"]["train"] == refs["train"]
    assert box_references(SMALL_ID, FAMILIES[:1], 3, 1)["families"]["train"]["lower"] != \
        refs["train"]["lower"]  # another draw seed: other boxes, its own entry
    published = refs_module.publish_box_references([SMALL_ID], small / "shipped", FAMILIES, 3)
    for path in cached:
        path.unlink()  # only the published file is left: read, not recomputed
    with monkeypatch.context() as mp:
        mp.setattr(kd.registry, "shipped_dirs", lambda: [published.parent])
        mp.setattr(refs_module, "compute_box_references",
                   lambda *a, **k: pytest.fail("recomputed a published entry"))
        assert box_references(SMALL_ID, FAMILIES, 3, 0)["families"] == \
            {f: refs[f] for f in FAMILIES}

    # 5-step episodes: the MPC may "fail" everywhere; score relative costs whatever it does
    monkeypatch.setattr(refs_module, "EXPERT_FAILS_BELOW", 0.0)
    spec = RunSpec(env_id="KCPO/Pendulum-v0", policy="reflexnet+box", seed=0, epochs=1,
                   horizon=10, dataset_id=SMALL_ID, tracks=("closed_loop_families",),
                   families=FAMILIES, family_episodes=3)
    spec = _resolved(spec, _ensure_datasets([spec]))
    run, _ = execute_run(spec)
    assert run["status"] == "ok", run.get("error")
    validate_run(run, expect=spec.identity())
    m = run["metrics"]
    assert [r["family"] for r in m["closed_loop_families"]] == list(FAMILIES)
    for record in m["closed_loop_families"]:
        family, tag = record["family"], "family_" + record["family"].replace("-", "_")
        assert record["lower"] == refs[family]["lower"]
        assert m[f"success_{tag}"] == np.mean(record["success"])
        expert = refs[family]["episode_cost"]["expert"]
        rel = [(np.inf if c is None else c) / e - 1 for c, e in zip(record["cost"], expert)]
        assert m[f"rel_cost_median_{tag}"] == pytest.approx(float(np.median(rel)), rel=1e-12)
    broken = json.loads(json.dumps(run))
    broken["metrics"]["closed_loop_families"][0]["lower"].pop()
    with pytest.raises(ValueError, match=r"closed_loop_families\[0\].lower"):
        validate_run(broken)


def test_a_box_board_scores_families_gap_curve_and_control(small, monkeypatch):
    """A sweep with families, its own curve scales and a control row: the row's family cells
    with stratified intervals and marks, the gap with its interval (recomputed here by hand
    from the run files), the MPC's marks on the curve, the aggregate across envs, the
    figures; the board is rewritten from its stored runs byte for byte (--no-run), and a
    resumed sweep under other families is refused."""
    monkeypatch.setattr(Protocol, "dataset_id", lambda self, env_id: SMALL_ID)
    monkeypatch.setattr(refs_module, "EXPERT_FAILS_BELOW", 0.0)  # 5-step episodes: all scored
    protocol = Protocol(envs=("pendulum",), seeds=(0, 1), epochs=1, data="mpc",
                        tracks=("closed_loop_curve",), families=FAMILIES, family_episodes=3,
                        curve_scales=(1.0, 0.3), control=("reflexnet",), control_seeds=(0,))
    out = small / "board"
    board = leaderboard.run(protocol, ["reflexnet+box"], out, executor="local", progress=False,
                            html=True)
    assert not board.failed
    b = board.board
    assert b["protocol"]["families"] == {"names": list(FAMILIES), "episodes": 3, "seed": 0}
    assert b["protocol"]["control"] == {"policies": ["reflexnet"], "seeds": [0]}
    rows = {r["policy"]: r for r in b["rows"]}
    assert rows["reflexnet+box"]["n_seeds"] == 2 and rows["reflexnet"]["n_seeds"] == 1
    row = rows["reflexnet+box"]
    assert [f["family"] for f in row["families"]] == list(FAMILIES)
    runs = sorted((r for r in board.runs if r["policy"] == "reflexnet+box"),
                  key=lambda r: r["seed"])
    for family in FAMILIES:
        tag = "family_" + family
        iv = row["metrics"][f"success_{tag}"]["interval"]
        pooled = [s for r in runs for p in r["metrics"]["closed_loop_families"]
                  if p["family"] == family for s in p["success"]]
        assert iv["estimate"] == pytest.approx(np.mean(pooled))
        assert iv["seeds"] == 2 and iv["resamples"] >= 2000
    gap = row["metrics"]["gap_family_skewed"]["interval"]
    by = {(r["seed"], p["family"]): np.array(p["success"], float) for r in runs
          for p in r["metrics"]["closed_loop_families"]}
    from kcpo_gym.leaderboard.statistics import stratified_gap

    again = stratified_gap([by[(s, "train")] for s in (0, 1)],
                           [by[(s, "skewed")] for s in (0, 1)])
    assert gap["estimate"] == pytest.approx(again.estimate)
    assert gap["ci95"] == [pytest.approx(again.lo), pytest.approx(again.hi)]
    assert again.lo <= again.estimate <= again.hi
    curve = row["closed_loop_curve"]
    assert [p["scale"] for p in curve] == [1.0, 0.3]
    curve_refs = box_references(SMALL_ID, curve_scales=(1.0, 0.3))["curve"]
    for p, ref in zip(curve, curve_refs):
        assert p["expert_success"] == ref["success"]["expert"]
        assert p["rel_cost_median"]["estimate"] is not None  # scored: the MPC does not fail
    agg = {(e["policy"], e["family"]): e for e in b["families_aggregate"]}
    assert set(agg) == {(p, f) for p in ("reflexnet", "reflexnet+box") for f in FAMILIES}
    pooled = np.concatenate([
        lb_metrics.relative_costs(p["cost"], refs_module.box_references(
            SMALL_ID, FAMILIES, 3, 0)["families"]["train"]["episode_cost"]["expert"])
        for r in runs for p in r["metrics"]["closed_loop_families"] if p["family"] == "train"])
    assert agg[("reflexnet+box", "train")]["rel_cost_iqm"]["estimate"] == \
        pytest.approx(lb_metrics.iqm(pooled))
    md = (out / "leaderboard.md").read_text()
    assert "Box families" in md and "gap (train − family)" in md
    assert md.count("| KCPO/Pendulum-v0 | skewed |") == 2
    names = {p.name for p in (out / "figures").glob("*.png")}
    assert {"families.png", "families_aggregate.png", "pendulum_closed_loop_curve.png"} <= names
    assert "<h2>Box families</h2>" in (out / "leaderboard.html").read_text()

    from kcpo_gym.leaderboard.schema import validate_board

    validate_board(json.loads((out / "leaderboard.json").read_text()))
    for key, broken in (("families", [{"family": "train"}]), ("families_aggregate", [{}])):
        bad = json.loads((out / "leaderboard.json").read_text())
        if key == "families":
            bad["rows"][0]["families"] = broken
        else:
            bad[key] = broken
        with pytest.raises(ValueError, match=key):
            validate_board(bad)
    before = (out / "leaderboard.json").read_text()
    monkeypatch.setattr(kd, "load", lambda *a, **k: pytest.fail("a dataset was read"))
    again_board = leaderboard.run(protocol, ["reflexnet+box"], out, executor="local",
                                  progress=False, figures=False, html=False, run_missing=False)
    assert json.loads(before)["rows"] == again_board.board["rows"]
    from kcpo_gym.leaderboard.rescore import rescore

    stored = {p.name: json.loads(p.read_text()) for p in (out / "runs").glob("*.json")}
    rescored = rescore(out, figures=False, html=False)  # the family metrics from stored costs
    assert {r["policy"]: r for r in rescored.board["rows"]} == \
        {r["policy"]: r for r in again_board.board["rows"]}
    for p in (out / "runs").glob("*.json"):
        new = json.loads(p.read_text())["metrics"]
        assert {k: v for k, v in new.items() if "family" in k} == \
            {k: v for k, v in stored[p.name]["metrics"].items() if "family" in k}
    # --baseline carries the whole protocol, the families and the control rows with it
    joined = leaderboard.run(policies=["reflexnet+box"], out_dir=small / "joined",
                             baseline=str(out), executor="local", progress=False,
                             figures=False, html=False)
    assert joined.board["protocol"]["families"] == b["protocol"]["families"]
    assert sorted(r["policy"] for r in joined.board["rows"]) == ["reflexnet", "reflexnet+box"]
    assert all(r.get("reused_from") for r in joined.runs)
    # where the MPC fails (here: every family, the threshold raised) relative cost is not
    # scored, and the tables and the curve say so
    monkeypatch.setattr(refs_module, "EXPERT_FAILS_BELOW", 1.01)
    failing = leaderboard.run(protocol, ["reflexnet+box"], out, executor="local",
                              progress=False, figures=False, html=False, run_missing=False)
    row = {r["policy"]: r for r in failing.board["rows"]}["reflexnet+box"]
    assert all(f["expert_fails"] for f in row["families"])
    assert row["metrics"]["rel_cost_median_family_train"]["interval"]["estimate"] is None
    assert "not scored" in row["metrics"]["rel_cost_median_family_train"]["interval"]["reason"]
    assert all(p["expert_fails"] and p["rel_cost_median"]["estimate"] is None
               for p in row["closed_loop_curve"])
    assert "not scored (MPC fails)" in failing.markdown
    other = dataclasses.replace(protocol, families=("train", "grown"))
    with pytest.raises(ValueError, match="families: the run has"):
        leaderboard.run(other, ["reflexnet+box"], out, executor="local", progress=False,
                        figures=False, html=False, run_missing=False)


def test_boards_without_families_have_no_family_keys():
    from kcpo_gym.leaderboard.report import aggregate, families_table

    board = aggregate([], {"envs": ["KCPO/Pendulum-v0"], "tracks": []})
    assert "families_aggregate" not in board and families_table(board) == ""
