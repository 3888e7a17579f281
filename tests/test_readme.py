"""The README's usage example runs as written and says what it claims."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_usage_example_runs_and_matches_its_comments():
    ns: dict = {}
    exec(compile(python_blocks()[0], "README.md", "exec"), ns)
    assert ns["info"]["constraint_violation"] == 1.0
    assert ns["info"]["violating_steps"] == 1
    assert ns["x"].shape == (1000, 5) and ns["cost"].shape == (1000,)
    assert ns["env"].action_space.low[0] == -5


def test_solvers_example_runs():
    ns: dict = {}
    exec(compile(python_blocks()[1], "README.md", "exec"), ns)
    sol = ns["sol"]
    assert sol.u.shape == (100, 20, 2) and sol.x.shape == (100, 21, 8)
    assert bool(sol.converged.all()) and sol.u.abs().max() <= 1.0
    assert ns["x0"].grad is not None and ns["x0"].grad.shape == (100, 8)


def test_datasets_example_runs_offline(monkeypatch, tmp_path):
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    block = python_blocks()[2].replace('kd.open_dataset("any/file.h5")', "ds.close()")
    ns: dict = {}
    exec(compile(block, "README.md", "exec"), ns)
    ds = ns["ds"]
    assert ds.source == "shipped"
    assert ns["kd"].load("cartpole-swingup/boxddp-T10-v0")["train"]["u"].shape == (1000, 10, 1)
    assert ns["kd"].load("cartpole-swingup/boxddp-T10-v0")["test_ood"]["x"].shape == (100, 11, 5)
