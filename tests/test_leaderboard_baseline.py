"""``--baseline``: a new policy scored against a published board without retraining it: the
baseline's protocol, its runs reused (checked by run identity, never recomputed), only the new
runs trained, and bad baselines refused with one line."""

import json
import shutil

import pytest
from plugin_support import install_affine_plugin

import kcpo_gym  # noqa: F401
from kcpo_gym import leaderboard, policies
from kcpo_gym.cli import main

TRACKS = ("imitation", "closed_loop")


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    """A small published board: reflexnet on pendulum, seeds 0 and 1, 1 epoch."""
    out = tmp_path_factory.mktemp("baseline")
    leaderboard.run(envs=["pendulum"], policies=["reflexnet"], seeds=[0, 1], epochs=1,
                    executor="local", out_dir=out, progress=False, figures=False, html=False,
                    tracks=TRACKS)
    shutil.rmtree(out / "checkpoints")  # published boards ship without checkpoints
    return out


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    site = install_affine_plugin(tmp_path / "site")
    monkeypatch.syspath_prepend(str(site))
    assert "affine" in policies.list_policies()


def test_a_plugin_is_ranked_among_the_reused_runs(baseline, plugin, tmp_path):
    board = leaderboard.run(policies=["affine"], baseline=baseline, executor="local",
                            out_dir=tmp_path / "mine", progress=False, figures=False)
    proto = board.board["protocol"]
    assert (proto["seeds"], proto["epochs"], proto["tracks"]) == ([0, 1], 1, list(TRACKS))
    assert proto["runs"] == 4 and proto["runs_reused"] == 2
    assert proto["baseline"] == str(baseline)
    rows = {r["policy"]: r for r in board.rows}
    assert set(rows) == {"reflexnet", "affine"}
    assert rows["reflexnet"]["reused"] and not rows["affine"]["reused"]
    assert rows["affine"]["n_seeds"] == 2 and "closed_loop_score_test" in rows["affine"]["metrics"]
    for seed in (0, 1):  # reused numbers are the baseline's, byte for byte, marked reused
        name = f"pendulum__reflexnet__T10__seed{seed}.json"
        theirs = json.loads((baseline / "runs" / name).read_text())
        ours = json.loads((tmp_path / "mine" / "runs" / name).read_text())
        assert ours.pop("reused_from") == str(baseline) and ours.pop("checkpoint") is None
        theirs.pop("checkpoint")
        assert ours == theirs
        affine = json.loads((tmp_path / "mine" / "runs" /
                             f"pendulum__affine__T10__seed{seed}.json").read_text())
        assert affine["epochs"] == 1 and affine["source"] == "trained"
    assert (tmp_path / "mine" / "leaderboard.html").is_file()
    # again: nothing new to run, the same board
    again = leaderboard.run(policies=["affine"], baseline=baseline, executor="local",
                            out_dir=tmp_path / "mine", progress=False, figures=False, html=False)
    assert again.board["protocol"]["runs_reused"] == 4
    assert again.board["rows"] == board.board["rows"]


def test_the_cli_takes_the_baseline_protocol(baseline, plugin, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["leaderboard", "run", "--policies", "affine", "--baseline", str(baseline),
                 "--executor", "local", "--no-figures", "--no-html", "--no-progress",
                 "--out", str(out)]) == 0
    assert "affine" in capsys.readouterr().out
    assert len(list((out / "runs").glob("*.json"))) == 4


@pytest.mark.parametrize("extra, match", [
    (["--epochs", "3"], "--epochs 3 contradicts the baseline board"),
    (["--seeds", "0"], "--seeds 0 contradicts"),
    (["--horizon", "20"], "--horizon 20 contradicts"),
    (["--envs", "reacher"], "--envs KCPO/Reacher-v0 contradicts"),
    (["--preset", "smoke"], "drop --preset"),
])
def test_an_option_that_contradicts_the_baseline_is_one_line_and_exit_2(baseline, tmp_path,
                                                                        capsys, extra, match):
    assert main(["leaderboard", "run", "--policies", "rnn", "--baseline", str(baseline),
                 "--executor", "local", "--no-progress", "--out", str(tmp_path / "x"),
                 *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err


def test_an_identity_mismatch_names_the_field(baseline, tmp_path, capsys):
    edited = tmp_path / "edited"
    shutil.copytree(baseline, edited)
    path = edited / "runs" / "pendulum__reflexnet__T10__seed1.json"
    run = json.loads(path.read_text())
    run["dataset_sha256"] = "f" * 64
    path.write_text(json.dumps(run))
    assert main(["leaderboard", "run", "--policies", "rnn", "--baseline", str(edited),
                 "--executor", "local", "--no-progress", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "dataset_sha256" in err and "seed1" in err
    assert not (tmp_path / "x" / "runs" / "pendulum__rnn__T10__seed0.json").exists()


@pytest.mark.parametrize("make, match", [
    (lambda p: p / "missing", "no such directory"),
    (lambda p: p, "no leaderboard here"),
    (lambda p: (p / "leaderboard.json").write_text('{"format": "other"}') and p,
     "not a kcpo-gym leaderboard"),
])
def test_a_baseline_that_is_not_a_board_is_one_line_and_exit_2(tmp_path, capsys, make, match):
    target = make(tmp_path)
    assert main(["leaderboard", "run", "--policies", "rnn", "--baseline", str(target),
                 "--no-progress", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err


def test_a_baseline_of_another_platform_is_one_warning_line(baseline, plugin, tmp_path, capsys):
    old = tmp_path / "old"  # a run file written before the platform named the CPU's kernels
    shutil.copytree(baseline, old)
    path = old / "runs" / "pendulum__reflexnet__T10__seed1.json"
    run = json.loads(path.read_text())
    run["platform"] = {k: run["platform"][k] for k in ("cpu_model", "cpu_count",
                                                       "torch_threads", "system", "versions")}
    path.write_text(json.dumps(run))
    assert main(["leaderboard", "run", "--policies", "affine", "--baseline", str(old),
                 "--executor", "local", "--no-figures", "--no-html", "--no-progress",
                 "--out", str(tmp_path / "x")]) == 0
    warned = [line for line in capsys.readouterr().err.splitlines() if "platform" in line]
    assert len(warned) == 1 and warned[0].startswith("kcpo-gym: warning: baseline")
    assert "1 of 2 stored run(s)" in warned[0] and "seed1: cpu_vendor: not recorded" in warned[0]
