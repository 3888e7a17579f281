"""The README's code runs as written and says what it claims (blocks found by their tag)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def block(tag: str) -> str:
    for code in re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S):
        if code.startswith(f"# readme: {tag}\n"):
            return code
    raise AssertionError(f"README has no python block tagged {tag!r}")


def run(tag: str) -> dict:
    ns: dict = {}
    exec(compile(block(tag), f"README.md[{tag}]", "exec"), ns)
    return ns


def test_every_python_block_is_tagged_and_tested():
    tags = re.findall(r"```python\n# readme: (\w+)\n", README.read_text())
    assert len(tags) == len(re.findall(r"```python\n", README.read_text()))
    assert set(tags) == {"usage", "solvers", "datasets", "policies", "leaderboard"}


def test_usage_example_runs_and_matches_its_comments():
    ns = run("usage")
    assert ns["info"]["constraint_violation"].shape == (4096,)
    assert ns["x"].shape == (1000, 5) and ns["cost"].shape == (1000,)
    assert ns["env"].action_space.low[0] == -5
    assert ns["obs"]["u_lower"].shape == (4096, 1) and (ns["obs"]["u_lower"] == -1).all()


def test_usage_example_constraint_report():
    ns: dict = {}
    code = block("usage").split("cartpole = ")[0]  # up to the env part
    exec(compile(code, "README.md[usage]", "exec"), ns)
    assert ns["info"]["constraint_violation"] == 1.0 and ns["info"]["violating_steps"] == 1


def test_solvers_example_runs():
    ns = run("solvers")
    sol = ns["sol"]
    assert sol.u.shape == (100, 20, 2) and sol.x.shape == (100, 21, 8)
    assert bool(sol.converged.all()) and sol.u.abs().max() <= 1.0
    assert float(sol.kkt_residual.max()) <= 1e-9
    assert ns["x0"].grad is not None and ns["x0"].grad.shape == (100, 8)


def test_datasets_example_runs_offline(monkeypatch, tmp_path):
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    ns = run("datasets")
    ds = ns["ds"]
    assert ds.source == "shipped"
    assert ds["train"]["u"].shape == (1000, 10, 1) and ds["test_ood"]["x"].shape == (100, 11, 5)
    assert ds.summary()["test_ood"]["converged_fraction"] == 1.0
    assert not ds["train"]["u"].flags.writeable


def test_policies_example_runs(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    ns = run("policies")
    u, lo, hi = ns["u"], ns["lo"], ns["hi"]
    assert tuple(u.shape) == (2, 10, 1)
    assert bool(((u >= lo[:, None]) & (u <= hi[:, None])).all())
    assert ns["info"]["constraint_violation"] == 0.0
    assert sorted(ns["history"][-1]) == ["epoch", "seconds", "train_loss", "val_mse",
                                         "val_ood_mse"]
    assert (tmp_path / "kcpo_pendulum.safetensors").is_file()
    torch = ns["torch"]
    assert torch.equal(ns["q"].plan(ns["x"], lo, hi), ns["p"].plan(ns["x"], lo, hi))
    assert ns["pretrained"].name == "kcpo" and ns["pretrained"].horizon == 10
    assert {"kcpo", "reflexnet", "riccatinet", "rnn"} <= set(ns["policies"].list_policies())


def test_leaderboard_example_shows_the_committed_results(monkeypatch):
    monkeypatch.chdir(ROOT)
    ns = run("leaderboard")
    table = ns["table"]
    for env in ("KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
                "KCPO/DifferentialDrive-v0"):
        assert env in table
    assert (ROOT / "leaderboards" / "paper-T10" / "leaderboard.md").read_text().strip() \
        == table.strip()


def test_paper_table_is_the_committed_leaderboard():
    """The README's paper-preset table is generated from leaderboards/paper-T10, not typed."""
    import json

    from kcpo_gym.leaderboard.report import comparison_table

    board = json.loads((ROOT / "leaderboards" / "paper-T10" / "leaderboard.json").read_text())
    assert board["protocol"]["epochs"] == 250 and len(board["protocol"]["seeds"]) == 10
    assert comparison_table(board) in README.read_text()


@pytest.mark.parametrize("marker", ["zoo-table", "paper-table", "bench-table", "dense-table"])
def test_generated_tables_are_filled(marker):
    """The README's result tables are filled in (no placeholder left)."""
    assert f"<!-- {marker} -->" not in README.read_text()


def test_readme_cites_nothing_outside_the_repository():
    text = README.read_text() + (ROOT / "ARCHITECTURE.md").read_text()
    assert "SPEC" not in text and "../shared" not in text


def test_mpc_dataset_table_is_the_recorded_benchmark():
    """The README's receding-horizon dataset table comes from benchmarks/results/datasets_mpc.json
    (the measured MPC success, steps to goal, binding shares and generation times), and its ids
    are the published ones."""
    import json

    from kcpo_gym.experts.mpc import mpc_dataset_ids

    rows = json.loads((ROOT / "benchmarks" / "results" / "datasets_mpc.json").read_text())["rows"]
    assert [r["dataset"] for r in rows] == mpc_dataset_ids()
    text = README.read_text()
    for r in rows:
        a, b = r["mpc"]["in_dist"], r["mpc"]["ood"]
        assert a["success"] >= 0.95, r["dataset"]
        line = (f"| `{r['dataset']}` | {r['H']} | {a['success']:.0%} / {b['success']:.0%} | "
                f"{a['median_steps_to_goal']:g} / {b['median_steps_to_goal']:g} | "
                f"{a['at_bound_first20']:.0%} / {b['at_bound_first20']:.0%} | "
                f"{r['seconds']:.0f} s |")
        assert line in text, line


def test_mpc_table_is_the_committed_leaderboard():
    """The README's mpc-preset table is generated from leaderboards/mpc-T10 (closed-loop columns
    and the data's expert), not typed, and that board is the mpc family's full protocol."""
    import json

    from kcpo_gym.leaderboard import FAMILY_ENVS, PRESETS
    from kcpo_gym.leaderboard.report import closed_loop_table

    board = json.loads((ROOT / "leaderboards" / "mpc-T10" / "leaderboard.json").read_text())
    protocol = board["protocol"]
    assert protocol["data"] == "mpc" and protocol["epochs"] == PRESETS["mpc"]["epochs"]
    assert list(protocol["seeds"]) == list(PRESETS["mpc"]["seeds"])
    assert sorted({r["env_id"] for r in board["rows"]}) == sorted(FAMILY_ENVS["mpc"])
    assert len(board["experts"]) == len(FAMILY_ENVS["mpc"])
    assert closed_loop_table(board) in README.read_text()


def test_dense_table_is_the_committed_leaderboard():
    """The README's dense-board table is generated from leaderboards/mpc-T10-v1 (whatever runs
    it holds: the board runs across sessions), not typed, on the mpc-dense protocol."""
    import json

    from kcpo_gym.leaderboard import PRESETS
    from kcpo_gym.leaderboard.report import closed_loop_table

    board = json.loads((ROOT / "leaderboards" / "mpc-T10-v1" / "leaderboard.json").read_text())
    protocol, preset = board["protocol"], PRESETS["mpc-dense"]
    assert protocol["data"] == "mpc-dense" and protocol["epochs"] == preset["epochs"]
    assert protocol["batch_size"] == preset["batch_size"]
    assert list(protocol["seeds"]) == list(preset["seeds"])
    assert closed_loop_table(board) in README.read_text()
