"""The leaderboard on the receding-horizon (mpc) data family: `--preset smoke --data mpc`
through the CLI, the closed loop from the episodes' starts, the data's MPC as the expert
reference (``closed_loop_vs_expert_*`` against it), the per-step compute column and figure,
and bad input."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hub_server import DATASET_REPO, DATASETS_FIXTURE, LoopbackHub

from kcpo_gym.cli import main
from kcpo_gym.data import load
from kcpo_gym.data.registry import family_dataset_id
from kcpo_gym.leaderboard import FAMILY_ENVS
from kcpo_gym.leaderboard.metrics import episode_starts
from kcpo_gym.leaderboard.references import closed_loop_score, references
from kcpo_gym.leaderboard.schema import read_run
from kcpo_gym.policies import ExpertPolicy

CLI = [sys.executable, "-m", "kcpo_gym.cli"]


@pytest.fixture(scope="module")
def smoke_mpc(tmp_path_factory):
    """The smoke preset on the mpc data; the family's OOD curves (the MPC's labels, published
    but not shipped) come from the Hub on loopback at its commit, into an empty cache."""
    import os

    out = tmp_path_factory.mktemp("smoke-mpc")
    home = tmp_path_factory.mktemp("home")
    with LoopbackHub({("dataset", DATASET_REPO): DATASETS_FIXTURE}, lifetime=1200) as hub:
        env = {**os.environ, "KCPO_GYM_HOME": str(home), "HF_ENDPOINT": hub.url,
               "HF_HUB_DISABLE_TELEMETRY": "1", "HF_HUB_DISABLE_XET": "1",
               "KCPO_GYM_REMOTE": f"hf://{DATASET_REPO}@{hub.commit('dataset', DATASET_REPO)}"}
        env.pop("HF_HUB_OFFLINE", None)
        r = subprocess.run([*CLI, "leaderboard", "run", "--preset", "smoke", "--data", "mpc",
                            "--out", str(out), "--workers", "2", "--no-progress"],
                           capture_output=True, text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return out, r.stdout


def test_smoke_on_mpc_data_trains_on_the_mpc_datasets(smoke_mpc):
    out, stdout = smoke_mpc
    board = json.loads((out / "leaderboard.json").read_text())
    assert board["protocol"]["data"] == "mpc"
    assert {r["env_id"] for r in board["rows"]} == set(FAMILY_ENVS["mpc"])
    assert "KCPO/DifferentialDrive-v1" in FAMILY_ENVS["mpc"]
    runs = [read_run(p) for p in sorted((out / "runs").glob("*.json"))]
    assert len(runs) == len(board["rows"]) == 4 * len({r["policy"] for r in runs})
    for run in runs:
        assert run["status"] == "ok"
        assert run["dataset_id"] == family_dataset_id(run["env_id"], 10, "mpc")
        assert "/mpc-H" in run["dataset_id"]
        m = run["metrics"]
        assert m["step_ms"] > 0 and m["max_violation"] == 0.0
        # closed_loop_vs_expert is the run's cost over the cost of the MPC that made its data
        refs = references(run["dataset_id"])["boxes"]
        for tag, box in (("test", "test"), ("ood", "test_ood")):
            J = m[f"closed_loop_cost_{tag}"]
            assert m[f"closed_loop_vs_expert_{tag}"] == pytest.approx(J / refs[box]["J_expert"])
            assert m[f"closed_loop_score_{tag}"] == pytest.approx(
                closed_loop_score(J, refs[box])[0])


def test_the_data_s_mpc_is_the_expert_reference_and_is_shown(smoke_mpc):
    out, stdout = smoke_mpc
    board = json.loads((out / "leaderboard.json").read_text())
    experts = {e["env_id"]: e for e in board["experts"]}
    assert set(experts) == set(FAMILY_ENVS["mpc"])
    for env_id, e in experts.items():
        assert e["dataset_id"] == family_dataset_id(env_id, 10, "mpc")
        ds = load(e["dataset_id"])
        refs = references(e["dataset_id"])
        H = ds.plan_horizon
        assert refs["mpc_horizon"] == H and e["expert"] == f"MPC H={H}"
        # the data's MPC is the long-horizon reference: no second MPC is run beside it
        assert set(refs["boxes"]["test"]["J"]) == {"random", "zero", "expert", "controller"}
        assert ExpertPolicy.from_dataset_metadata(ds.metadata).horizon == H
        # timed by the board, beside the policies (the runs' median), not by the references
        assert "expert_step_ms" not in refs["boxes"]["test"]
        timed = [read_run(p)["metrics"]["expert_step_ms"] for p in (out / "runs").glob("*.json")
                 if read_run(p)["env_id"] == env_id]
        assert timed and e["step_ms"] == pytest.approx(float(np.median(timed))) and \
            e["step_ms"] > 0
        entry = refs["boxes"]["test"]
        assert e["closed_loop_score_test"] == pytest.approx(
            100.0 * (entry["J_0"] - entry["J_expert"]) / (entry["J_0"] - entry["J_ref"]))
    md = (out / "leaderboard.md").read_text()
    assert "step_ms" in md.splitlines()[0] and "MPC H=" in md and md.strip() in stdout
    assert (out / "figures" / "score_vs_step_ms.png").stat().st_size > 10_000
    r = subprocess.run([*CLI, "leaderboard", "show", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and "MPC H=" in r.stdout and r.stdout.strip() == md.strip()


def test_closed_loop_runs_from_the_episodes_starts():
    """An mpc split's closed-loop episodes start at its episodes' t == 0 states (the others are
    states its MPC visited on the way); a Box-DDP split's at every sample."""
    ds = load(family_dataset_id("KCPO/Pendulum-v0", 10, "mpc"))
    s = ds["test"]
    x0, lo, hi, goal = episode_starts(s)
    first = s["t"] == 0
    assert x0.shape[0] == len(np.unique(s["episode"])) == int(first.sum()) < s.n_samples
    np.testing.assert_array_equal(x0, s["x_init"][first])
    np.testing.assert_array_equal(lo, s["u_lower"][first])
    assert goal is None
    assert references(ds.dataset_id)["episodes"] == x0.shape[0]
    base = load("pendulum/boxddp-T10-v0")["test"]
    assert episode_starts(base)[0].shape[0] == base.n_samples


@pytest.mark.parametrize("argv", [
    ["leaderboard", "run", "--preset", "smoke", "--data", "nope"],
    ["train", "kcpo", "pendulum", "--data", "nope"],
    ["evaluate", "--data", "nope", "x.safetensors"],
])
def test_unknown_data_family_is_one_line_and_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exited:  # argparse rejects the choice
        main(argv)
    assert exited.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err and "nope" in err and "--data" in err


def test_the_papers_numbers_stand_only_beside_a_board_on_the_papers_data():
    """The paper's imitation MSEs are for T=10 Box-DDP data: beside the committed paper board,
    not beside the mpc boards (other data, other labels)."""
    from kcpo_gym.leaderboard import report
    from kcpo_gym.leaderboard.schema import read_board

    root = Path(__file__).resolve().parents[1] / "leaderboards"
    paper = read_board(root / "paper-T10")
    assert paper["reference"] == report.PAPER_REFERENCE
    assert "paper mse_test" in report.markdown_table(paper)
    for name in ("mpc-T10", "mpc-T10-v1"):
        board = read_board(root / name)
        assert board["reference"] == []
        assert "paper" not in report.markdown_table(board).splitlines()[0]
    assert report.paper_reference({"data": "boxddp", "horizon": 20}) == []
    assert report.paper_reference({"horizon": 10}) == report.PAPER_REFERENCE
