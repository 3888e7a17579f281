"""Every committed board says what its run files say: for each ``leaderboards/<board>/`` and each
of its data-budget sub-boards ``budget/K<k>/``, the rows are the (env, policy, horizon) groups of
the run files present, each row's ``n_seeds``/``seeds``/``n_failed``/``failed_seeds`` count
those files, every aggregated scalar metric's ``mean``/``median``/``std``/``n``/``n_null`` (and
the OOD curve's per-point MSE means) recompute from the runs' metrics, and ``protocol.runs`` is
the number of run files. Computed here with numpy directly, not with the report's functions."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
BOARDS = sorted([*ROOT.glob("leaderboards/*/leaderboard.json"),
                 *ROOT.glob("leaderboards/*/budget/K*/leaderboard.json")])
RTOL = 1e-12  # the same float64 operations in another order at most


def _finite(values: list) -> np.ndarray:
    return np.array([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)


def _check_summary(summary: dict, values: list, where: str) -> None:
    x = _finite(values)
    assert summary["n"] == x.size and summary["n_null"] == len(values) - x.size, where
    if x.size == 0:
        assert summary["mean"] is None and summary["median"] is None, where
        return
    np.testing.assert_allclose(summary["mean"], np.mean(x), rtol=RTOL, atol=0, err_msg=where)
    np.testing.assert_allclose(summary["median"], np.median(x), rtol=RTOL, atol=0,
                               err_msg=where)
    std = np.std(x, ddof=1) if x.size > 1 else 0.0
    np.testing.assert_allclose(summary["std"], std, rtol=RTOL, atol=1e-300, err_msg=where)


def _expected_runs(protocol: dict) -> int:
    """The runs of a whole board: every (env, policy, seed), and the control's at its seeds."""
    control = protocol.get("control") or {}
    return len(protocol["envs"]) * (len(protocol["policies"]) * len(protocol["seeds"])
                                    + len(control.get("policies", []))
                                    * len(control.get("seeds", [])))


def test_every_published_board_is_whole():
    """A board published by name holds every run of its protocol (no ``partial``)."""
    from kcpo_gym.core.published import PUBLISHED_BOARDS

    for name in PUBLISHED_BOARDS:
        protocol = json.loads((ROOT / "leaderboards" / name / "leaderboard.json").read_text())[
            "protocol"]
        assert not protocol.get("partial"), name
        runs = list((ROOT / "leaderboards" / name / "runs").glob("*.json"))
        assert protocol["runs"] == len(runs) == _expected_runs(protocol), (name, len(runs))


def test_the_committed_boards_are_found():
    names = {p.parent.relative_to(ROOT / "leaderboards").as_posix() for p in BOARDS}
    assert {"paper-T10", "mpc-T10", "mpc-T10-v1", "mpc-boxes-T10-v0", "mpc-T10-v1/budget/K10",
            "mpc-T10-v1/budget/K30"} <= names


def _run_value(metrics: dict, name: str) -> float | None:
    """A run's value of the row metric ``name``: stored, or for the generalization gap
    ``gap_family_<f>``, success on ``train`` minus success on the family ``f``."""
    if name.startswith("gap_family_"):
        train, there = (metrics.get(f"success_family_{f}")
                        for f in ("train", name.removeprefix("gap_family_")))
        return None if train is None or there is None else train - there
    return metrics.get(name)


@pytest.mark.parametrize("path", BOARDS, ids=lambda p: p.parent.relative_to(
    ROOT / "leaderboards").as_posix())
def test_a_committed_board_recomputes_from_its_run_files(path):
    board = json.loads(path.read_text())
    files = sorted((path.parent / "runs").glob("*.json"))
    runs = [json.loads(p.read_text()) for p in files]
    protocol = board["protocol"]
    assert protocol["runs"] == len(files) > 0
    if not protocol.get("partial"):  # a complete board: every (env, policy, seed) has its file
        assert len(files) == _expected_runs(protocol)
    groups: dict[tuple, list[dict]] = {}
    for run in runs:
        groups.setdefault((run["env_id"], run["policy"], run["horizon"]), []).append(run)
    rows = {(r["env_id"], r["policy"], r["horizon"]): r for r in board["rows"]}
    assert len(rows) == len(board["rows"]) and set(rows) == set(groups)
    for key, row in rows.items():
        members = sorted(groups[key], key=lambda r: r["seed"])
        where = f"{path.parent.name} {key}"
        assert row["n_seeds"] == len(members), where
        assert row["seeds"] == [r["seed"] for r in members], where
        assert set(row["seeds"]) <= set(protocol["seeds"]), where
        failed = [r["seed"] for r in members if r.get("status", "ok") == "failed"]
        assert row["n_failed"] == len(failed) and row["failed_seeds"] == failed, where
        assert row["metrics"], where
        for name, summary in row["metrics"].items():
            values = [_run_value(r["metrics"], name) for r in members]
            assert all(v is None or isinstance(v, (int, float)) for v in values), (where, name)
            _check_summary(summary, values, f"{where} {name}")
        for i, point in enumerate(row.get("ood_curve", [])):
            mses = [r["metrics"]["ood_curve"][i]["mse"] for r in members]
            assert all(r["metrics"]["ood_curve"][i]["label"] == point["label"] for r in members)
            _check_summary(point["mse"], mses, f"{where} ood_curve[{i}]")
