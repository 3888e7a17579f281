"""The leaderboard: the smoke preset end to end through the CLI, metrics recomputed from the
checkpoints, batched closed loops equal to env.step, resume after SIGKILL, executor agreement,
a plug-in scored unchanged, and bad input."""

import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from plugin_support import install_affine_plugin
from stored_numbers import CROSS_CPU_RTOL

import kcpo_gym  # noqa: F401
from kcpo_gym import leaderboard, policies
from kcpo_gym.cli import main
from kcpo_gym.data import load
from kcpo_gym.leaderboard.metrics import closed_loop
from kcpo_gym.leaderboard.references import references
from kcpo_gym.leaderboard.references import success as reference_success
from kcpo_gym.leaderboard.report import aggregate, bootstrap_ci95, summarise
from kcpo_gym.leaderboard.schema import SCALAR_METRICS, read_run

CLI = [sys.executable, "-m", "kcpo_gym.cli"]
TIMINGS = ("train_s", "inference_ms")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """`kcpo-gym leaderboard run --preset smoke` (all envs and policies, 1 seed, 2 epochs)."""
    out = tmp_path_factory.mktemp("smoke")
    r = subprocess.run([*CLI, "leaderboard", "run", "--preset", "smoke", "--out", str(out),
                        "--workers", "2", "--no-progress"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return out, r.stdout


def test_smoke_preset_writes_every_output(smoke):
    out, stdout = smoke
    board = json.loads((out / "leaderboard.json").read_text())
    assert board["format"] == "kcpo-gym-leaderboard" and board["format_version"] == 1
    envs = {r["env_id"] for r in board["rows"]}
    assert envs == {"KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
                    "KCPO/DifferentialDrive-v0"}
    assert {r["policy"] for r in board["rows"]} >= {"kcpo", "rnn", "reflexnet", "riccatinet"}
    for row in board["rows"]:
        assert row["n_seeds"] == 1
        m = row["metrics"]
        assert m["max_violation"]["mean"] == 0.0  # every plan inside its box, every box
        for key in ("mse_test", "mse_test_ood", "closed_loop_cost_test", "inference_ms",
                    "train_s"):
            assert set(m[key]) == {"mean", "std", "median", "ci95", "n", "n_null"}
        # a closed-loop cell also carries its stratified interval over seeds and episodes
        assert set(m["success_ood"]) == {"mean", "std", "median", "ci95", "n", "n_null",
                                         "interval"}
        assert len(row["ood_curve"]) == 8
    cartpole = [r for r in board["rows"] if r["env_id"] == "KCPO/CartpoleSwingUp-v0"]
    assert all("mismatch_closed_loop_cost_test" in r["metrics"] for r in cartpole)
    assert len(list((out / "runs").glob("*.json"))) == len(board["rows"])
    assert len(list((out / "checkpoints").glob("*.safetensors"))) == len(board["rows"])
    csv_lines = (out / "leaderboard.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + len(board["rows"]) and "mse_test_mean" in csv_lines[0]
    md = (out / "leaderboard.md").read_text()
    assert md.strip() in stdout and "paper mse_test" in md and "**" in md
    figures = {p.name for p in (out / "figures").glob("*.png")}
    for short in ("pendulum", "cartpole-swingup", "reacher", "differential-drive"):
        assert {f"{short}_mse.png", f"{short}_learning.png", f"{short}_ood_curve.png"} <= figures
    assert "closed_loop_scores.png" in figures
    assert not list(out.rglob(".*.tmp*"))
    # show prints the same table
    r = subprocess.run([*CLI, "leaderboard", "show", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == md.strip()


@pytest.mark.parametrize("name", ["pendulum__reflexnet__T10__seed0",
                                  "reacher__riccatinet__T10__seed0"])
def test_metrics_recomputed_from_the_checkpoint(smoke, name):
    """Anyone can recompute a run's numbers from its checkpoint: the imitation MSE by hand, the
    closed-loop cost by stepping single Gymnasium envs, the score from the references."""
    out, _ = smoke
    run = read_run(out / "runs" / f"{name}.json")
    assert run is not None
    policy = policies.load(out / run["checkpoint"])
    ds = load(run["dataset_id"])
    for split, key in (("test", "mse_test"), ("test_ood", "mse_test_ood")):
        s = ds[split]
        goal = torch.from_numpy(np.array(s["goal"])) if "goal" in s else None
        with torch.no_grad():
            u = policy.plan(torch.from_numpy(np.array(s["x_init"])), s["u_lower"], s["u_upper"],
                            goal).double().numpy()
        assert run["metrics"][key] == pytest.approx(np.mean((u - s["u"]) ** 2), rel=1e-12)
    s = ds["test_ood"]
    costs = []
    for i in range(s["x_init"].shape[0]):
        env = gym.make(run["env_id"])
        options = {"state": s["x_init"][i], "u_bounds": (s["u_lower"][i], s["u_upper"][i])}
        if "goal" in s:
            options["goal"] = s["goal"][i]
        obs, _ = env.reset(options=options)
        total, done = 0.0, False
        while not done:
            obs, r, terminated, truncated, info = env.step(policy.act(obs))
            assert info["constraint_violation"] == 0.0
            total -= r
            done = terminated or truncated
        costs.append(total)
    # single envs and the batched closed loop agree to float32 round-off of the networks
    # (a batch of 1 and of 100 round a matmul differently)
    J = run["metrics"]["closed_loop_cost_ood"]
    assert J == pytest.approx(float(np.mean(costs)), rel=1e-8)
    ref = references(run["dataset_id"])["boxes"]["test_ood"]
    J0 = min(ref["J"]["random"], ref["J"]["zero"])  # the score's zero: random or doing nothing
    score = 100 * (J0 - J) / (J0 - ref["J_ref"])
    assert run["metrics"]["closed_loop_score_ood"] == pytest.approx(score, rel=1e-12)
    assert run["metrics"]["closed_loop_vs_expert_ood"] == pytest.approx(J / ref["J_expert"],
                                                                        rel=1e-12)


class _ZeroAction(policies.BasePolicy):
    """Written here, not taken from the package: the zero action clipped into each row's box."""

    name = "zero"

    def _act(self, state, u_lower, u_upper, goal):
        return np.clip(np.zeros_like(u_lower), u_lower, u_upper)


def test_references_are_published_and_ordered():
    """The 0 and 100 marks ship with the datasets and are what the closed-loop runner gives: the
    cheap references (random, seed 0; the feedback controller; the zero action) recomputed from
    the test initial states under the test and test_ood boxes equal the published costs and
    successes; J_0 and J_ref are the min of their references as published."""
    targets = [(f"{short}/boxddp-T10-v0", None) for short in
               ("pendulum", "cartpole-swingup", "reacher", "differential-drive")]
    targets.append(("cartpole-swingup/boxddp-T10-v0", "KCPO/CartpoleSwingUpPymunk-v0"))
    for dataset_id, twin in targets:  # the twin: the mismatch track's physics engine
        refs = references(dataset_id, twin)
        ds = load(dataset_id)
        env_id = twin or ds.env_id
        assert refs["dataset_id"] == dataset_id and refs["env_id"] == env_id
        assert refs["episodes"] == ds.counts["test"]
        for box in ("test", "test_ood"):
            entry = refs["boxes"][box]
            J, share = entry["J"], entry["success"]
            s = ds[box]
            cheap = {"random": policies.RandomPolicy(env_id, seed=0),
                     "controller": policies.FeedbackController(env_id),
                     "zero": _ZeroAction(env_id)}
            for name, policy in cheap.items():
                r = closed_loop(policy, env_id, s["x_init"], s["u_lower"], s["u_upper"],
                                s["goal"] if "goal" in s else None)
                assert r.cost.shape == (ds.counts["test"],)
                where = f"{dataset_id} in {env_id} [{box}] {name}"
                # published on another CPU: to the cross-CPU tolerance (tests/stored_numbers.py)
                assert float(np.mean(r.cost)) == pytest.approx(J[name], rel=CROSS_CPU_RTOL,
                                                               abs=0), where
                assert float(np.mean(reference_success(env_id, r.final_state, r.goal))) == \
                    share[name], where
            # the marks, as published
            assert {"expert", "controller"} <= set(J) and ("mpc" in J) == bool(refs["mpc_horizon"])
            assert entry["J_random"] == J["random"] and entry["J_expert"] == J["expert"]
            assert entry["J_ref"] == min(J[k] for k in ("expert", "mpc", "controller") if k in J)
            assert J[entry["ref"]] == entry["J_ref"]
            assert entry["J_zero"] == J["zero"]
            assert entry["J_0"] == min(J["random"], J["zero"]) == J[entry["zero_mark"]]
            assert entry["J_0"] > entry["J_ref"]
            assert 0.0 <= share["random"] <= share[entry["ref"]] <= 1.0


def _hand_bootstrap_ci95(values, resamples=10_000):
    """The percentile bootstrap written out: the same generator (seed 0) draws the same
    resample indices; means and the linear-interpolation percentiles are done by hand."""
    n = len(values)
    idx = np.random.default_rng(0).integers(0, n, size=(resamples, n))
    means = sorted(sum(values[int(i)] for i in row) / n for row in idx)

    def percentile(q):
        pos = (len(means) - 1) * q / 100
        k = int(pos)
        frac = pos - k
        return means[k] if frac == 0 else means[k] + (means[k + 1] - means[k]) * frac

    return [percentile(2.5), percentile(97.5)]


def test_aggregation_statistics():
    values = [1.0, 2.0, 3.0, 4.0]
    s = summarise(values)
    assert s["mean"] == 2.5 and s["median"] == 2.5 and s["n"] == 4
    assert s["std"] == pytest.approx(statistics.stdev(values), rel=1e-15)
    assert s["std"] == pytest.approx(math.sqrt(5 / 3), rel=1e-15)  # sample std, ddof = 1
    odd = [7.0, -1.0, 3.5, 10.0, 2.0]
    s_odd = summarise(odd)
    assert s_odd["median"] == 3.5 and s_odd["mean"] == pytest.approx(4.3, rel=1e-15)
    assert s_odd["std"] == pytest.approx(statistics.stdev(odd), rel=1e-14)
    # the percentile bootstrap of the mean: 10 000 resamples, generator seed 0 (ten irrational
    # values: resample means nearly continuous, so the interval depends on the draws)
    for x in (values, odd, [0.25, 0.5], [math.sqrt(k) for k in range(2, 12)]):
        ci = bootstrap_ci95(x)
        assert ci == pytest.approx(_hand_bootstrap_ci95(x), rel=1e-14, abs=1e-15), x
    assert s["ci95"] == bootstrap_ci95(values)
    # an answer that needs no generator: the means of resamples of (0, 1) are 0, 1/2, 1 with
    # probabilities 1/4, 1/2, 1/4, so the 2.5 % and 97.5 % points are 0 and 1
    assert bootstrap_ci95([0.0, 1.0]) == [0.0, 1.0]
    assert summarise([5.0])["ci95"] == [5.0, 5.0] and summarise([5.0])["std"] == 0.0
    # aggregation over seeds: a null metric in one seed is left out and counted as null
    def run(seed, mse):
        return {"env_id": "KCPO/Pendulum-v0", "policy": "kcpo", "horizon": 10, "seed": seed,
                "metrics": {"mse_test": mse, "max_violation": 0.0}}

    board = aggregate([run(2, 3.0), run(0, 1.0), run(1, None)], {})
    (row,) = board["rows"]
    assert row["n_seeds"] == 3 and row["seeds"] == [0, 1, 2]
    mse = row["metrics"]["mse_test"]
    assert mse["n"] == 2 and mse.get("n_null") == 1, mse
    assert mse["mean"] == 2.0 and mse["median"] == 2.0, mse
    assert mse["std"] == pytest.approx(statistics.stdev([1.0, 3.0]), rel=1e-15)
    assert mse["ci95"] == pytest.approx(_hand_bootstrap_ci95([1.0, 3.0]), rel=1e-14)
    violation = row["metrics"]["max_violation"]
    assert violation["n"] == 3 and violation.get("n_null") == 0 and violation["mean"] == 0.0


SWEEP = ["--envs", "pendulum", "reacher", "--policies", "reflexnet", "rnn", "--seeds", "0", "1",
         "--epochs", "3", "--no-figures", "--no-progress"]


def test_a_killed_sweep_resumes_without_redoing_runs(tmp_path):
    out = tmp_path / "sweep"
    proc = subprocess.Popen([*CLI, "leaderboard", "run", *SWEEP, "--executor", "process",
                             "--workers", "2", "--out", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    try:
        while len(list((out / "runs").glob("*.json"))) < 2:
            assert proc.poll() is None, "the sweep ended before it could be killed"
            assert time.time() < deadline, "no run finished in time"
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the whole process group: driver and workers
        proc.wait()
    done = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in (out / "runs").glob("*")}
    assert 2 <= len(done) < 8
    for name in done:  # nothing half-written under a final name
        assert read_run(out / "runs" / name) is not None
        assert (out / "checkpoints" / name.replace(".json", ".safetensors")).is_file()
    assert main(["leaderboard", "run", *SWEEP, "--executor", "local", "--out", str(out)]) == 0
    runs = {p.name: p for p in (out / "runs").glob("*")}
    assert len(runs) == 8
    for name, (data, mtime) in done.items():  # finished runs were not redone
        assert runs[name].read_bytes() == data and runs[name].stat().st_mtime_ns == mtime
    assert not list(out.rglob(".*.tmp*"))
    board = json.loads((out / "leaderboard.json").read_text())
    assert all(r["n_seeds"] == 2 for r in board["rows"])


def test_a_board_committed_without_its_checkpoints_resumes_without_redoing_runs(tmp_path):
    """Boards commit their run files, not their checkpoints (.gitignore): a fresh clone
    resumes the sweep with every stored run reused (one warning), and runs only what it lacks."""
    import shutil

    sweep = dict(envs=["pendulum"], policies=["reflexnet"], seeds=[0, 1, 2], epochs=1,
                 tracks=("imitation",), executor="local", progress=False, figures=False,
                 html=False)
    out = tmp_path / "board"
    leaderboard.run(out_dir=out, **sweep)
    shutil.rmtree(out / "checkpoints")
    (out / "runs" / "pendulum__reflexnet__T10__seed2.json").unlink()
    kept = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in (out / "runs").glob("*")}
    with pytest.warns(UserWarning, match="2 of the 2 stored runs have no checkpoint here"):
        board = leaderboard.run(out_dir=out, **sweep)
    assert board.board["protocol"]["runs_reused"] == 2
    for name, (data, mtime) in kept.items():
        path = out / "runs" / name
        assert path.read_bytes() == data and path.stat().st_mtime_ns == mtime
    assert read_run(out / "runs" / "pendulum__reflexnet__T10__seed2.json")["status"] == "ok"
    assert [p.name for p in (out / "checkpoints").glob("*")] == \
        ["pendulum__reflexnet__T10__seed2.safetensors"]


def test_no_run_writes_the_board_of_the_stored_runs_marked_partial(tmp_path, capsys):
    """``--no-run`` runs nothing and writes the board of what is stored, saying how partial it
    is; the same sweep without it then runs only the missing seed."""
    out = tmp_path / "board"
    args = ["leaderboard", "run", "--envs", "pendulum", "--policies", "reflexnet", "--epochs",
            "1", "--executor", "local", "--no-figures", "--no-html", "--no-progress",
            "--out", str(out)]
    assert main([*args, "--seeds", "0", "1"]) == 0
    stored = {p.name: p.read_bytes() for p in (out / "runs").glob("*")}
    assert main([*args, "--seeds", "0", "1", "2", "--no-run"]) == 0
    assert {p.name: p.read_bytes() for p in (out / "runs").glob("*")} == stored
    board = json.loads((out / "leaderboard.json").read_text())
    proto = board["protocol"]
    assert proto["partial"] == "2 of 3 runs of the sweep so far (the sweep resumes)"
    assert (proto["runs"], proto["runs_reused"], proto["wall_s"]) == (2, 2, None)
    assert [r["n_seeds"] for r in board["rows"]] == [2]
    assert "Partial: 2 of 3 runs" in (out / "leaderboard.md").read_text()
    capsys.readouterr()
    assert main([*args, "--seeds", "0", "1", "2"]) == 0
    proto = json.loads((out / "leaderboard.json").read_text())["protocol"]
    assert "partial" not in proto and (proto["runs"], proto["runs_reused"]) == (3, 2)


def _comparable(board):
    return {(r["env_id"], r["policy"]): {k: v for k, v in r["metrics"].items()
                                         if k not in TIMINGS} for r in board.rows}


def test_local_process_and_ray_give_the_same_metrics(tmp_path):
    kw = dict(envs=["pendulum"], policies=["reflexnet", "riccatinet"], seeds=[0], epochs=2,
              tracks=("imitation", "ood_curve", "closed_loop"), figures=False, progress=False)
    a = leaderboard.run(executor="local", out_dir=tmp_path / "local", **kw)
    b = leaderboard.run(executor="process", workers=2, out_dir=tmp_path / "process", **kw)
    c = leaderboard.run(executor="ray", workers=2, out_dir=tmp_path / "ray", **kw)
    assert _comparable(a) == _comparable(b) == _comparable(c)
    for x, y in zip(a.runs, c.runs):
        assert x["curves"] == {k: v for k, v in y["curves"].items()}


def test_a_plugin_policy_is_scored_with_no_change(tmp_path, monkeypatch):
    site = install_affine_plugin(tmp_path / "site")
    monkeypatch.syspath_prepend(str(site))
    assert "affine" in policies.list_policies()
    board = leaderboard.run(envs=["reacher"], policies=["affine"], seeds=[0], epochs=2,
                            executor="local", out_dir=tmp_path / "lb", figures=False,
                            progress=False, tracks=("imitation", "closed_loop"))
    (row,) = board.rows
    assert row["policy"] == "affine" and row["metrics"]["max_violation"]["mean"] == 0.0
    assert set(row["metrics"]) >= {"mse_test", "closed_loop_score_test", "success_test"}
    # the scalar metrics, and the relative costs the board derives per episode
    assert set(row["metrics"]) - set(SCALAR_METRICS) <= {
        f"rel_cost_{stat}_{tag}" for stat in ("median", "iqm") for tag in ("test", "ood")}


@pytest.mark.parametrize("args, match", [
    (["--envs", "nope"], "unknown env_id 'nope'"),
    (["--policies", "nope"], "unknown policy 'nope'"),
    (["--seeds", "-1"], "--seeds must be non-negative"),
    (["--epochs", "0"], "--epochs must be >= 1"),
    (["--workers", "0"], "--workers must be >= 1"),
    (["--address", "ray://x:1"], "--address is only for --executor ray"),
    (["--out", "/proc/kcpo-gym-nope"], "/proc/kcpo-gym-nope: cannot create the folder"),
])
def test_bad_input_is_one_line_and_exit_2(args, match, capsys):
    assert main(["leaderboard", "run", "--preset", "smoke", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err and match in err


def test_show_of_a_missing_directory_is_a_user_error(tmp_path, capsys):
    assert main(["leaderboard", "show", str(tmp_path)]) == 2
    assert "no leaderboard here" in capsys.readouterr().err


def test_unwritable_out_is_refused(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):  # root ignores permissions: use a path under a file instead
            ro = Path(tmp_path / "file")
            ro.write_text("x")
            target = ro / "sub"
        else:
            target = ro
        with pytest.raises(OSError, match=f"{target}: cannot"):  # probed before any work
            leaderboard.run(envs=["pendulum"], policies=["reflexnet"], seeds=[0], epochs=1,
                            out_dir=target, executor="local", progress=False)
    finally:
        (tmp_path / "ro").chmod(0o700)
