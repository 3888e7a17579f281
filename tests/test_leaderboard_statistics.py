"""The closed-loop board's statistics: the stratified bootstrap, the bold/tie rule, the number
format, the closed-loop cells and OOD curve of the aggregate, and the data-budget table."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import kcpo_gym.leaderboard.references as references_module
from kcpo_gym.leaderboard import report
from kcpo_gym.leaderboard.metrics import iqm
from kcpo_gym.leaderboard.schema import (
    IDENTITY_FIELDS,
    METRICS_VERSION,
    RUN_FORMAT,
    RUN_VERSION,
    validate_board,
    validate_run,
)
from kcpo_gym.leaderboard.statistics import (
    RESAMPLES,
    interval_record,
    percentile,
    record_values,
    statistic,
    stratified_bootstrap,
    stratified_bootstraps_across,
)

ENV = "KCPO/Pendulum-v0"


def _percentile_by_hand(values: list[float], q: float) -> float:
    """Linear interpolation between order statistics, written out (finite values)."""
    x = sorted(values)
    pos = q / 100 * (len(x) - 1)
    i = int(pos)
    return x[i] if i + 1 == len(x) else x[i] + (pos - i) * (x[i + 1] - x[i])


# -- the stratified bootstrap --------------------------------------------------------------------
def test_the_bootstrap_redone_by_hand_on_two_seeds_of_two_episodes():
    groups = [[1.0, 4.0], [10.0, 30.0]]
    # the documented draws, in order, from the same generator
    rng = np.random.default_rng(0)
    seeds = rng.integers(0, 2, size=(RESAMPLES, 2))
    episodes = rng.integers(0, 2, size=(RESAMPLES, 2, 2))
    means, medians = [], []
    for r in range(RESAMPLES):
        pooled = [groups[seeds[r, j]][episodes[r, j, k]] for j in range(2) for k in range(2)]
        means.append(sum(pooled) / 4)
        s = sorted(pooled)
        medians.append((s[1] + s[2]) / 2)
    for name, samples, point in (("mean", means, 45 / 4), ("median", medians, 7.0)):
        iv = stratified_bootstrap(groups, name)
        assert iv.estimate == point
        assert iv.lo == pytest.approx(_percentile_by_hand(samples, 2.5), rel=1e-14)
        assert iv.hi == pytest.approx(_percentile_by_hand(samples, 97.5), rel=1e-14)
        assert (iv.seeds, iv.episodes, iv.resamples) == (2, 2, RESAMPLES)
    # an answer that needs no generator: seeds constant within, so the pooled mean is the share
    # of draws of the second seed: 0, 1/2, 1 with probabilities 1/4, 1/2, 1/4
    iv = stratified_bootstrap([[0.0, 0.0], [1.0, 1.0]], "mean")
    assert (iv.estimate, iv.lo, iv.hi) == (0.5, 0.0, 1.0)


def test_the_seed_level_matters():
    """One seed very different: resampling seeds widens the interval over pooling all
    episodes as if they were one seed's."""
    groups = [np.ones(20)] * 4 + [np.zeros(20)]
    stratified = stratified_bootstrap(groups, "mean")
    pooled = stratified_bootstrap([np.concatenate(groups)], "mean")
    assert stratified.estimate == pooled.estimate == 0.8
    assert stratified.hi - stratified.lo > 1.5 * (pooled.hi - pooled.lo)
    # a resample holds 0 to 5 copies of the bad seed: the mean moves in steps of 1/5
    assert stratified.lo <= 0.6 and stratified.hi == 1.0


def test_statistics_and_strata():
    x = np.random.default_rng(3).normal(size=37)
    assert statistic(x, "median") == np.median(x)
    assert statistic(x, "iqm") == pytest.approx(iqm(x), rel=1e-14)
    assert statistic(x, "mean") == pytest.approx(x.mean(), rel=1e-14)
    # one stratum is the plain bootstrap; two strata pool what each draws
    g = [np.arange(5.0), np.arange(5.0) + 2]
    assert stratified_bootstraps_across([g], ["iqm"])["iqm"] == stratified_bootstrap(g, "iqm")
    both = stratified_bootstraps_across([g, [np.full(3, 100.0)]], ["mean"])["mean"]
    assert both.estimate == pytest.approx((10 + 20 + 300) / 13) and both.episodes == 13
    assert both.lo == both.hi or both.lo < both.estimate < both.hi


def test_diverged_episodes_are_the_worst_and_unbounded():
    rel = [[0.1, math.inf, 0.3, math.inf], [math.inf, math.inf, 0.2, math.inf]]
    iv = stratified_bootstrap(rel, "median")
    assert iv.estimate == math.inf and iv.hi == math.inf
    record = interval_record(iv)
    assert record["estimate"] is None and record["ci95"][1] is None
    assert "estimate:+inf" in record["unbounded"] and "worst" in record["reason"]
    assert record_values(record)[0] == math.inf and record_values(record)[2] == math.inf
    json.dumps(record, allow_nan=False)
    assert percentile([1.0, math.inf], 50) == math.inf
    assert percentile([-math.inf, 1.0], 50) == -math.inf
    assert percentile([1.0, 3.0, math.inf], 25) == 2.0


@pytest.mark.parametrize("args, match", [
    (([], "mean"), "groups"), (([[1.0], [1.0, 2.0]], "mean"), "groups"),
    (([[1.0, math.nan]], "mean"), "groups"), (([[1.0]], "mode"), "name"),
    (([[1.0]], "mean", 100), "resamples"), (([[1.0]], "mean", RESAMPLES, 1.5), "confidence")])
def test_bad_input_names_the_argument(args, match):
    with pytest.raises(ValueError, match=match):
        stratified_bootstrap(*args)


# -- formatting and marks ------------------------------------------------------------------------
@pytest.mark.parametrize("x, spread, text", [
    (0.28, 0.3421, "0.28"), (0.3421, 0.3421, "0.34"), (0.4331, 0.06703, "0.433"),
    (0.06703, 0.06703, "0.067"), (-188.0, 422.0, "-190"), (422.0, 422.0, "420"),
    (51.5, 0.7071, "51.50"), (0.0996, 0.0996, "0.10"), (0.0, 0.25, "0.00"),
    (-0.001, 0.25, "0.00"), (1.234e-4, 3.4e-5, "1.23e-04"), (90.0, 0.0, "90"),
    (2e-4, None, "2.00e-04"), (None, None, "–"), (math.inf, None, "∞")])
def test_format_number(x, spread, text):
    assert report.format_number(x, spread) == text


def _cell(est, lo, hi, seeds=3):
    return {"mean": est, "std": 0.0, "median": est, "ci95": [lo, hi], "n": seeds, "n_null": 0,
            "interval": {"estimate": est, "ci95": [lo, hi], "unbounded": [], "seeds": seeds,
                         "resamples": RESAMPLES}}


def _rows(*cells, metric="success_test"):
    return [{"env_id": ENV, "policy": f"p{i}", "horizon": 10, "n_seeds": 3,
             "metrics": {metric: c}} for i, c in enumerate(cells)]


def test_bold_only_where_the_interval_is_disjoint_from_every_other_row():
    disjoint = _rows(_cell(0.9, 0.85, 0.95), _cell(0.5, 0.4, 0.6), _cell(0.1, 0.0, 0.2))
    assert report.column_marks(disjoint, "success_test") == ["best", None, None]
    overlapping = _rows(_cell(0.9, 0.7, 1.0), _cell(0.8, 0.6, 0.9), _cell(0.1, 0.0, 0.2))
    assert report.column_marks(overlapping, "success_test") == ["tie", "tie", None]
    assert report.column_marks(_rows(_cell(0.9, 0.7, 1.0)), "success_test") == [None]
    # lower is better for relative cost; the leader need not be the first row
    rel = _rows(_cell(0.5, 0.4, 0.6), _cell(0.1, 0.05, 0.2), metric="rel_cost_median_test")
    assert report.column_marks(rel, "rel_cost_median_test") == [None, "best"]
    board = {"rows": _rows(_cell(0.9, 0.7, 1.0), _cell(0.8, 0.6, 0.9, seeds=2)),
             "protocol": {}}
    md = report.markdown_table(board)
    assert "| 0.90 [0.70, 1.00] ≈ |" in md and "0.80 [0.60, 0.90] ≈ (n=2)" in md
    assert report.MARKS_LEGEND in md and "**" not in md.split("\n\n")[0]
    board["rows"] = _rows(_cell(0.9, 0.85, 0.95), _cell(0.5, 0.4, 0.6, seeds=2))[::-1]
    assert "| **0.900 [0.850, 0.950]** |" in report.markdown_table(board)


def test_a_wide_interval_below_the_runner_up_still_ties_the_leader():
    """The runner-up by value is apart from the leader, but a third row with a wide interval
    reaches into the leader's: no bold (the rule of the runner-up alone gave one), a tie
    naming the leader and that row, not the runner-up."""
    for metric, cells in (
            ("success_test", (_cell(0.9, 0.85, 0.95), _cell(0.7, 0.65, 0.75),
                              _cell(0.5, 0.05, 0.88))),
            ("rel_cost_median_test", (_cell(0.1, 0.05, 0.15), _cell(0.3, 0.25, 0.35),
                                      _cell(0.5, 0.12, 0.9)))):
        rows = _rows(*cells, metric=metric)
        assert report.column_marks(rows, metric) == ["tie", None, "tie"], metric
        table = report.markdown_table({"rows": rows, "protocol": {}}).split("\n\n")[0]
        assert "**" not in table and table.count("≈") == 2, metric
    # widened so it no longer reaches the leader: bold again
    rows = _rows(_cell(0.9, 0.85, 0.95), _cell(0.7, 0.65, 0.75), _cell(0.5, 0.05, 0.84))
    assert report.column_marks(rows, "success_test") == ["best", None, None]
    # touching intervals share a point: a tie
    rows = _rows(_cell(0.9, 0.85, 0.95), _cell(0.7, 0.65, 0.85))
    assert report.column_marks(rows, "success_test") == ["tie", "tie"]


def test_the_words_of_a_column_name_the_tie_the_marks_give():
    """report.column_words says what column_marks marks: the wide third row is in the tie, the
    runner-up by value is not; a bold leader is called bold."""
    rows = _rows(_cell(0.9, 0.85, 0.95), _cell(0.7, 0.65, 0.75), _cell(0.5, 0.05, 0.88))
    for r, name in zip(rows, ("kcpo", "rnn", "reflexnet")):
        r["policy"] = name
    assert report.column_words(rows, "success_test") == (
        "a tie of KCPO 90.0% [85.0, 95.0] and ReflexNet 50% [5, 88]; then the RNN 70.0% "
        "[65.0, 75.0]")
    rows[2]["metrics"]["success_test"] = _cell(0.5, 0.05, 0.84)
    assert report.column_words(rows, "success_test").startswith("KCPO 90.0% [85.0, 95.0], bold;")


def test_a_marked_column_shows_the_interval_it_was_decided_on():
    """A cell without a stratified interval (timings, imitation MSE, an old board's closed-loop
    cells) is printed as its mean and ci95 over seeds, the interval column_marks compares; its
    std is not an interval and is not printed."""
    def seeds_cell(mean, lo, hi, std):
        return {"mean": mean, "std": std, "median": mean, "ci95": [lo, hi], "n": 10,
                "n_null": 0}

    rows = _rows(seeds_cell(0.92, 0.74, 1.18, 0.38), seeds_cell(2.49, 2.00, 3.36, 1.3),
                 seeds_cell(4.4, 3.6, 5.5, 1.7), metric="step_ms")
    for r in rows:
        r["n_seeds"] = 10
    assert report.column_marks(rows, "step_ms") == ["best", None, None]
    table = report.markdown_table({"rows": rows, "protocol": {}})
    assert "| **0.92 [0.74, 1.18]** |" in table and "±" not in table.split("\n\n")[0]
    for r in rows:
        lo, hi = r["metrics"]["step_ms"]["ci95"]
        text = report.cell_text(r["metrics"]["step_ms"], 10)
        assert text.endswith(f"{report.format_number(lo, (hi - lo) / 2)}, "
                             f"{report.format_number(hi, (hi - lo) / 2)}]"), text


# -- the aggregate on per-episode records --------------------------------------------------------
B = 4
EXPERT = [10.0, 20.0, 10.0, 40.0]
SCALES = (1.0, 0.5, 0.3)
EXPERT_CURVE_SUCCESS = {1.0: 1.0, 0.5: 0.75, 0.3: 0.25}


def _references(dataset_id, env_id=None):
    box = {"J_0": 100.0, "J_ref": 10.0, "zero_mark": "zero",
           "episode_cost": {"expert": EXPERT}}
    return {"boxes": {"test": box, "test_ood": box},
            "curve": [{"label": f"{s:g}x", "scale": s, "episode_cost": {"expert": EXPERT},
                       "success": {"expert": EXPERT_CURVE_SUCCESS[s]}} for s in SCALES]}


@pytest.fixture
def fake_references(monkeypatch):
    monkeypatch.setattr(references_module, "references", _references)


def _run(policy, seed, costs, success, episodes=None):
    record = {"cost": list(costs), "success": list(success)}
    metrics = {"success_test": float(np.mean(success)), "success_ood": float(np.mean(success)),
               "closed_loop_episodes_test": record, "closed_loop_episodes_ood": record,
               "closed_loop_curve": [{"label": f"{s:g}x", "scale": s,
                                      "box": {"lower": [-s], "upper": [s]}, **record}
                                     for s in SCALES]}
    identity = {k: None for k in IDENTITY_FIELDS}
    identity.update(env_id=ENV, policy=policy, config={}, horizon=10, epochs=1, seed=seed,
                    dataset_id="pendulum/mpc-H40-T10-v1", dataset_sha256="ab" * 32,
                    train_episodes=episodes, tracks=["closed_loop", "closed_loop_curve"],
                    metrics_version=METRICS_VERSION, source="trained")
    return {"format": RUN_FORMAT, "format_version": RUN_VERSION, "status": "ok", **identity,
            "versions": {}, "platform": {}, "metrics": metrics,
            "curves": {"epoch": [1], "train_loss": [1.0], "val_mse": [1.0],
                       "val_ood_mse": [1.0]},
            "checkpoint": f"checkpoints/{policy}{seed}.safetensors"}


def _costs(policy, seed):
    if policy == "good":
        return [11.0, 22.0, 10.0 + seed, 44.0], [True, True, seed != 1, True]
    return [30.0, None, 40.0, 50.0 + seed], [False, False, True, seed == 2]


PROTOCOL = {"envs": [ENV], "policies": ["good", "bad"], "seeds": [0, 1, 2], "epochs": 1,
            "horizon": 10, "tracks": ["closed_loop_curve"], "metrics_version": METRICS_VERSION,
            "dataset_ids": ["pendulum/mpc-H40-T10-v1"], "runs": 6}


def test_closed_loop_cells_get_stratified_intervals(fake_references):
    runs = [_run(p, k, *_costs(p, k)) for p in ("good", "bad") for k in range(3)]
    for r in runs:
        validate_run(r)
    board = report.aggregate(runs, PROTOCOL)
    validate_board(json.loads(json.dumps(board, allow_nan=False)))
    bad, good = board["rows"]  # rows in (env, policy) order
    # recomputed independently from the stored costs
    pooled = [c for k in range(3) for c in _costs("good", k)[0]]
    rel = [c / e - 1 for k in range(3) for c, e in zip(_costs("good", k)[0], EXPERT)]
    score = [100 * (100 - c) / 90 for c in pooled]
    cells = good["metrics"]
    assert cells["success_test"]["interval"]["estimate"] == pytest.approx(11 / 12)
    assert cells["rel_cost_median_test"]["interval"]["estimate"] == pytest.approx(
        float(np.median(rel)))
    assert cells["rel_cost_iqm_ood"]["interval"]["estimate"] == pytest.approx(iqm(rel))
    assert cells["closed_loop_score_test"]["interval"]["estimate"] == pytest.approx(
        float(np.mean(score)))
    for name in ("success_test", "rel_cost_median_test", "closed_loop_score_ood"):
        iv = cells[name]["interval"]
        assert iv["ci95"][0] <= iv["estimate"] <= iv["ci95"][1] and iv["seeds"] == 3
    # a diverged episode: relative cost inf in the worst place, the mean score unbounded below
    assert bad["metrics"]["closed_loop_score_test"]["interval"]["estimate"] is None
    assert "estimate:-inf" in bad["metrics"]["closed_loop_score_test"]["interval"]["unbounded"]
    md = report.closed_loop_table(board)
    line = next(x for x in md.splitlines() if "| good |" in x)
    # disjoint from bad on relative cost and score (bold), overlapping on success (tied)
    assert line.count("**") == 8 and line.count("≈") == 2
    assert "| **86.7 [77.6, 94.7]** |" in line and "| 2.5 [1.1, ∞] |" in md


def test_the_ood_curve_marks_where_the_expert_fails(fake_references):
    runs = [_run(p, k, *_costs(p, k)) for p in ("good", "bad") for k in range(3)]
    curve = report.aggregate(runs, PROTOCOL)["rows"][1]["closed_loop_curve"]
    by_scale = {p["scale"]: p for p in curve}
    assert [p["scale"] for p in curve] == list(SCALES)
    assert by_scale[0.5]["expert_fails"] is False and by_scale[0.5]["expert_success"] == 0.75
    assert by_scale[0.5]["rel_cost_median"]["estimate"] is not None
    fail = by_scale[0.3]
    assert fail["expert_fails"] is True and fail["expert_success"] == 0.25
    assert fail["rel_cost_median"]["estimate"] is None
    assert "not scored" in fail["rel_cost_median"]["reason"]
    assert fail["success"]["estimate"] == pytest.approx(11 / 12)  # success is still scored


def test_runs_without_episode_records_keep_their_seed_statistics():
    runs = [{"env_id": ENV, "policy": "a", "horizon": 10, "seed": k, "metrics":
             {"success_test": 0.5 + 0.1 * k}} for k in range(3)]
    cell = report.aggregate(runs, {"tracks": []})["rows"][0]["metrics"]["success_test"]
    assert cell["interval"]["estimate"] is None and "per-episode" in cell["interval"]["reason"]
    assert cell["ci95"] == pytest.approx([0.5, 0.7])
    assert report.cell_text(cell, 3) == "0.60 [0.50, 0.70]"  # the mean and its ci95 over seeds
    assert "rel_cost_median_test" not in report.aggregate(runs, {"tracks": []})["rows"][0][
        "metrics"]


# -- the data budget -----------------------------------------------------------------------------
def _write_board(directory, runs):
    (directory / "runs").mkdir(parents=True)
    for r in runs:
        (directory / "runs" / f"pendulum__{r['policy']}__T10__seed{r['seed']}.json").write_text(
            json.dumps(r))
    board = report.aggregate(runs, {**PROTOCOL, "budget": {"episodes": [10], "seeds": [0, 1]}})
    (directory / "leaderboard.json").write_text(json.dumps(board, allow_nan=False))


def test_budget_table_from_sub_boards(tmp_path, fake_references):
    main = [_run(p, k, *_costs(p, k)) for p in ("good", "bad") for k in range(3)]
    _write_board(tmp_path, main)
    worse = [_run(p, k, *_costs("bad", k), episodes=10) for p in ("good", "bad") for k in (0, 1)]
    _write_board(tmp_path / "budget" / "K10", worse)
    summary = report.budget_summary(tmp_path)
    assert {(e["policy"], e["budget"]) for e in summary} == {
        (p, b) for p in ("good", "bad") for b in ("K10", "all")}
    assert all(e["seeds"] == [0, 1] for e in summary)  # the main board on the budget's seeds
    good_all = next(e for e in summary if (e["policy"], e["budget"]) == ("good", "all"))
    assert good_all["success"]["estimate"] == pytest.approx(7 / 8)
    table = report.budget_table(tmp_path)
    assert "| policy | K=10 | all |" in table
    assert ("| good | 0.25 [0.00, 0.62] / 2.5 [0.3, ∞] | 0.88 [0.50, 1.00] / 0.100 "
            "[0.050, 0.100] |") in table
    # a sub-board trained on another budget is refused
    wrong = tmp_path / "budget" / "K30"
    _write_board(wrong, [_run("good", 0, *_costs("good", 0), episodes=10)])
    with pytest.raises(ValueError, match="board_dir: K30"):
        report.budget_summary(tmp_path)
    with pytest.raises(ValueError, match="board_dir"):
        report.budget_table(tmp_path / "budget" / "K10")


def test_the_closed_loop_figures_are_written(tmp_path, fake_references):
    from PIL import Image

    from kcpo_gym.leaderboard.figures import write_figures

    runs = [_run(p, k, *_costs(p, k)) for p in ("good", "bad") for k in range(3)]
    _write_board(tmp_path, runs)
    _write_board(tmp_path / "budget" / "K10",
                 [_run(p, k, *_costs("bad", k), episodes=10) for p in ("good", "bad")
                  for k in (0, 1)])
    board = json.loads((tmp_path / "leaderboard.json").read_text())
    written = {p.name for p in write_figures(board, runs, tmp_path / "out", board_dir=tmp_path)}
    assert {"pendulum_closed_loop_curve.png", "closed_loop_aggregate.png",
            "budget.png"} <= written
    for name in ("pendulum_closed_loop_curve.png", "closed_loop_aggregate.png", "budget.png"):
        with Image.open(tmp_path / "out" / "figures" / name) as im:
            assert im.size[0] > 300 and len(np.unique(np.asarray(im.convert("L")))) > 10
