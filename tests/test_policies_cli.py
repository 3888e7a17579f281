"""``kcpo-gym train``, ``evaluate`` and ``zoo``: outputs, exit codes, one-line errors."""

from __future__ import annotations

import json

import pytest

from kcpo_gym.cli import main
from kcpo_gym.policies import zoo


@pytest.fixture
def home(tmp_path, monkeypatch):
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    monkeypatch.setattr(zoo, "shipped_dir", lambda: shipped)
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    return tmp_path


def one_line_error(capsys, text):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and text in err, err


def test_train_then_evaluate(home, capsys):
    out = home / "ck" / "r.safetensors"
    assert main(["train", "reflexnet", "pendulum", "--epochs", "1", "--seed", "2",
                 "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert out.is_file() and "val MSE" in printed and str(out) in printed
    assert main(["evaluate", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    m = result["metrics"]
    assert result["policy"] == "reflexnet" and result["dataset_id"] == "pendulum/boxddp-T10-v0"
    assert m["max_violation"] == 0.0 and m["closed_loop_max_violation"] == 0.0
    assert m["mse_test"] > 0 and m["closed_loop_cost_test"] > 0 and m["closed_loop_cost_ood"] > 0
    assert main(["evaluate", str(out), "--no-closed-loop"]) == 0
    assert "imitation MSE" in capsys.readouterr().out
    # another env with other dimensions: bad input
    assert main(["evaluate", str(out), "--env", "reacher"]) == 2
    one_line_error(capsys, "dimensions")


def test_user_errors_exit_2_with_one_line(home, capsys):
    assert main(["train", "nope", "pendulum"]) == 2
    one_line_error(capsys, "unknown policy 'nope'")
    assert main(["train", "rnn", "pendulumm"]) == 2
    one_line_error(capsys, "unknown env_id")
    assert main(["train", "rnn", "pendulum", "--epochs", "-1"]) == 2
    one_line_error(capsys, "--epochs must be >= 0")
    blocker = home / "file"
    blocker.write_text("")
    assert main(["train", "rnn", "pendulum", "--out", str(blocker / "x.safetensors")]) == 2
    one_line_error(capsys, "--out")
    assert main(["evaluate", str(home / "missing.safetensors")]) == 2
    one_line_error(capsys, "no such checkpoint")
    assert main(["zoo", "build"]) == 2
    one_line_error(capsys, "--all")
    assert main(["zoo", "build", "kcpo-pendulum"]) == 2
    one_line_error(capsys, "bad zoo id")


def test_a_corrupt_checkpoint_exits_1(home, capsys):
    bad = home / "bad.safetensors"
    bad.write_bytes(b"\x00" * 64)
    assert main(["evaluate", str(bad)]) == 1
    one_line_error(capsys, "bad.safetensors")


def test_zoo_build_and_list(home, capsys, monkeypatch):
    publish = home / "published"
    assert main(["zoo", "build", "reflexnet/pendulum-T10-v0", "--epochs", "1", "--publish",
                 str(publish), "--quiet"]) == 0
    assert "reflexnet/pendulum-T10-v0" in capsys.readouterr().out
    assert (publish / "manifest.json").is_file()
    assert (publish / "reflexnet_pendulum-T10-v0.safetensors").is_file()
    assert main(["zoo", "list"]) == 0
    assert "lists no policies" in capsys.readouterr().out
    monkeypatch.setattr(zoo, "shipped_dir", lambda: publish)
    assert main(["zoo", "list"]) == 0
    listed = capsys.readouterr().out
    assert "reflexnet/pendulum-T10-v0" in listed and "shipped" in listed


def test_evaluate_in_the_physics_engine_twin(home, capsys):
    """A policy trained on the analytic cart-pole scored closed loop in the pymunk twin (the
    test extras of `make test` install pymunk)."""
    out = home / "cp.safetensors"
    assert main(["train", "reflexnet", "cartpole-swingup", "--epochs", "1", "--out", str(out),
                 "--quiet"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(out), "--env", "KCPO/CartpoleSwingUpPymunk-v0", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["env_id"] == "KCPO/CartpoleSwingUpPymunk-v0"
    assert result["trained_env_id"] == "KCPO/CartpoleSwingUp-v0"
    assert result["metrics"]["closed_loop_max_violation"] == 0.0
    assert result["metrics"]["closed_loop_cost_test"] > 0
