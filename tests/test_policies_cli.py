"""``kcpo-gym train``, ``evaluate`` and ``zoo``: outputs, exit codes, one-line errors."""

from __future__ import annotations

import json

import pytest
import torch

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
    one_line_error(capsys, "--epochs must be >= 1")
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


def test_a_corrupt_or_edited_checkpoint_exits_2_with_one_line(home, capsys):
    """A checkpoint is a file the user hands in: corrupt, edited or foreign is bad input."""
    from safetensors.torch import save_file

    from kcpo_gym import policies

    bad = home / "bad.safetensors"
    bad.write_bytes(b"\x00" * 64)
    assert main(["evaluate", str(bad)]) == 2
    one_line_error(capsys, "bad.safetensors: not a kcpo-gym policy checkpoint")
    good = policies.make("reflexnet", "pendulum", hidden_dim=4).save(home / "good.safetensors")
    data = good.read_bytes()
    edited = home / "edited.safetensors"  # the metadata's horizon changed in place, 10 -> 90
    assert data.count(b'horizon\\": 10,') == 1  # JSON inside the header's JSON string
    edited.write_bytes(data.replace(b'horizon\\": 10,', b'horizon\\": 90,'))
    assert main(["evaluate", str(edited)]) == 2
    one_line_error(capsys, "edited.safetensors: edited or corrupt checkpoint")
    foreign = home / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, str(foreign))
    assert main(["evaluate", str(foreign), "--no-closed-loop"]) == 2
    one_line_error(capsys, "foreign.safetensors: not a kcpo-gym policy checkpoint")


@pytest.fixture
def no_training(monkeypatch):
    """Training, zoo building and policy resolution fail the test if reached."""
    import kcpo_gym.policies
    from kcpo_gym.policies import training

    def reached(*args, **kwargs):
        raise AssertionError("reached work that the argument checks should have prevented")

    monkeypatch.setattr(training, "fit", reached)
    monkeypatch.setattr(zoo, "build", reached)
    monkeypatch.setattr(kcpo_gym.policies, "resolve", reached)


def test_train_with_zero_epochs_exits_2(home, capsys, no_training):
    out = home / "untrained.safetensors"
    assert main(["train", "reflexnet", "pendulum", "--epochs", "0", "--out", str(out)]) == 2
    one_line_error(capsys, "--epochs must be >= 1, got 0")
    assert not out.exists()
    assert main(["zoo", "build", "reflexnet/pendulum-T10-v0", "--epochs", "0"]) == 2
    one_line_error(capsys, "--epochs must be >= 1, got 0")


def test_unwritable_outputs_fail_at_once_naming_the_flag(home, capsys, no_training):
    """/proc passes os.access for root yet refuses new files: the probe creates one."""
    assert main(["train", "reflexnet", "pendulum", "--out", "/proc/x.safetensors",
                 "--quiet"]) == 2
    one_line_error(capsys, "--out /proc/x.safetensors: cannot")
    assert main(["zoo", "build", "reflexnet/pendulum-T10-v0", "--publish", "/proc/zoo"]) == 2
    one_line_error(capsys, "--publish /proc/zoo: cannot")
    assert main(["rollout", "pendulum", "--out", "/proc/x.gif", "--policy", "reflexnet"]) == 2
    one_line_error(capsys, "--out /proc/x.gif: cannot")
    folder = home / "a-folder.safetensors"
    folder.mkdir()
    assert main(["train", "reflexnet", "pendulum", "--out", str(folder)]) == 2
    one_line_error(capsys, "is a directory")
    blocker = home / "a-file"
    blocker.write_text("")
    assert main(["zoo", "build", "reflexnet/pendulum-T10-v0", "--publish", str(blocker)]) == 2
    one_line_error(capsys, "--publish")
    assert sorted(f.name for f in home.iterdir()) == ["a-file", "a-folder.safetensors",
                                                       "shipped"]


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
