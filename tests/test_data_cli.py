"""`kcpo-gym datasets {list,download,verify}`: exit codes, one-line errors, verify comparisons."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from data_support import (
    ServerFaults,
    manifest_with,
    serve_directory,
    synthetic_metadata,
    synthetic_splits,
)

import kcpo_gym.data as kd
from kcpo_gym.core.cli import run
from kcpo_gym.data import cli
from kcpo_gym.data import registry as reg
from kcpo_gym.data.manifest import write_manifest
from kcpo_gym.data.verify import PLAN_ATOL, compare_datasets, regenerate_and_compare

ID = "pendulum/boxddp-T10-v0"


@pytest.fixture
def env(isolated_data, monkeypatch):
    # no generator unless a test registers one (the real experts must not run here)
    monkeypatch.setattr(reg, "_entry_points", lambda group: ())
    return isolated_data


def _gen(seed=1, perturb=0.0):
    def gen(dataset_id, path, *, progress=None):
        splits = synthetic_splits(seed=seed)
        splits["train"]["x"][:, 1:] += perturb
        kd.write_dataset(path, splits, synthetic_metadata(dataset_id))
        return path

    return gen


def _one_line_error(err: str, command: str = "") -> None:
    """The core.cli convention: one line ``kcpo-gym: error: <message>``, no traceback."""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("kcpo-gym: error: "), err
    assert "Traceback" not in err


def test_list(env, capsys):
    assert cli.main(["datasets", "list"]) == 0
    out = capsys.readouterr().out
    assert ID in out and "KCPO/Pendulum-v0" in out and "remote" in out and "train=20" in out
    shutil.copy(env.file, env.shipped / env.entry["file"])
    assert cli.main(["datasets", "list"]) == 0
    assert "shipped" in capsys.readouterr().out
    assert cli.main(["datasets", "list", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[ID]["sha256"] == env.entry["sha256"]


def test_list_empty(env, capsys):
    write_manifest(env.shipped / "manifest.json", manifest_with({}))
    assert cli.run_list(argparse.Namespace(json=False, datasets_command="list")) == 0
    assert "no datasets" in capsys.readouterr().out


def test_download(env, capsys):
    with serve_directory(env.remote) as srv:
        assert cli.main(["datasets", "download", ID, "--remote", srv.url, "--no-progress"]) == 0
    assert capsys.readouterr().out.strip() == str(env.cache)
    assert env.cache.read_bytes() == env.file.read_bytes()


def test_download_errors(env, capsys):
    assert cli.main(["datasets", "download", "nope/x", "--remote", "file:///x"]) == 2
    err = capsys.readouterr().err
    _one_line_error(err, "download")
    assert "unknown dataset id 'nope/x'" in err and ID in err
    assert cli.main(["datasets", "download", ID]) == 2  # no remote configured
    _one_line_error(capsys.readouterr().err, "download")
    assert cli.main(["datasets", "download", ID, "--remote", "ftp://x"]) == 2
    _one_line_error(capsys.readouterr().err, "download")
    with serve_directory(env.remote, ServerFaults(flip_byte=3)) as srv:
        assert cli.main(["datasets", "download", ID, "--remote", srv.url, "--no-progress"]) == 1
    err = capsys.readouterr().err
    _one_line_error(err, "download")
    assert "sha256" in err
    with serve_directory(env.remote, ServerFaults(status=404)) as srv:
        assert cli.main(["datasets", "download", ID, "--remote", srv.url, "--no-progress"]) == 1
    _one_line_error(capsys.readouterr().err, "download")
    assert not env.cache.exists()


def test_verify_id_and_path(env, capsys):
    shutil.copy(env.file, env.shipped / env.entry["file"])
    assert cli.main(["datasets", "verify", ID]) == 0
    out = capsys.readouterr().out
    assert "sha256: OK" in out and "format: OK" in out and "verify: OK" in out
    assert "labels: not checked" in out and "regenerate" not in out  # no generator, no flag
    assert cli.main(["datasets", "verify", str(env.file), "--no-regenerate"]) == 0
    out = capsys.readouterr().out
    assert "sha256: OK" in out and "regenerate" not in out


def test_verify_failures(env, tmp_path, capsys):
    bad = tmp_path / "garbage.h5"
    bad.write_bytes(b"\0" * 100)
    assert cli.main(["datasets", "verify", str(bad)]) == 1
    out = capsys.readouterr().out
    assert "FAILED format" in out and str(bad) in out and "verify: FAILED" in out

    assert cli.main(["datasets", "verify", str(tmp_path / "missing.h5")]) == 2
    _one_line_error(capsys.readouterr().err, "verify")
    assert cli.main(["datasets", "verify", ID]) == 2  # no local copy yet
    err = capsys.readouterr().err
    _one_line_error(err, "verify")
    assert "download it first" in err
    assert cli.main(["datasets", "verify", "nope/x"]) == 2
    _one_line_error(capsys.readouterr().err, "verify")

    # a valid dataset whose bytes differ from the published file
    other = tmp_path / env.entry["file"]
    kd.write_dataset(other, synthetic_splits(seed=2), synthetic_metadata(ID))
    assert cli.main(["datasets", "verify", str(other), "--no-regenerate"]) == 1
    assert "FAILED sha256" in capsys.readouterr().out
    # a corrupt cached copy
    env.cache.parent.mkdir(parents=True)
    data = bytearray(env.file.read_bytes())
    data[-100] ^= 0xFF
    env.cache.write_bytes(bytes(data))
    assert cli.main(["datasets", "verify", ID]) == 1
    assert "FAILED" in capsys.readouterr().out


def test_verify_regenerate(env, capsys):
    shutil.copy(env.file, env.shipped / env.entry["file"])
    assert cli.main(["datasets", "verify", ID, "--regenerate"]) == 2  # no generator
    _one_line_error(capsys.readouterr().err, "verify")
    kd.set_generator(_gen(seed=1))
    assert cli.main(["datasets", "verify", ID, "--regenerate"]) == 0
    out = capsys.readouterr().out
    assert "regenerate: OK (bit for bit" in out and "verify: OK" in out
    kd.set_generator(_gen(seed=1, perturb=1e-3))
    assert cli.main(["datasets", "verify", ID, "--regenerate"]) == 1
    out = capsys.readouterr().out
    assert "FAILED regenerate: train/x" in out and "verify: FAILED" in out


def test_compare_tolerances(env, tmp_path):
    ref = kd.open_dataset(env.file)
    kd.set_generator(_gen(seed=1, perturb=PLAN_ATOL / 10))
    within = regenerate_and_compare(ref)
    assert within.ok and within.max_abs_diff["train/x"] > 0
    kd.set_generator(_gen(seed=1, perturb=PLAN_ATOL * 10))
    assert not regenerate_and_compare(env.file).ok
    other = kd.open_dataset(
        kd.write_dataset(
            tmp_path / "o.h5", synthetic_splits(seed=1), synthetic_metadata("other/thing-v0")
        )
    )
    cmp = compare_datasets(other, ref)
    assert any("dataset_id" in p for p in cmp.problems)
    splits = synthetic_splits(seed=1)
    splits["val"]["iterations"] = splits["val"]["iterations"] + 1
    it = kd.open_dataset(kd.write_dataset(tmp_path / "i.h5", splits, synthetic_metadata(ID)))
    cmp = compare_datasets(it, ref)
    assert cmp.ok and cmp.iterations_differ == 5
    splits = synthetic_splits(seed=1)
    splits["test"]["converged"] = ~splits["test"]["converged"]
    cv = kd.open_dataset(kd.write_dataset(tmp_path / "c.h5", splits, synthetic_metadata(ID)))
    assert any("test/converged" in p for p in compare_datasets(cv, ref).problems)
    assert np.isfinite(list(cmp.max_abs_diff.values())).all()


def test_usage_errors_and_help(env, capsys):
    assert cli.main(["datasets"]) == 2
    assert cli.main(["datasets", "download"]) == 2
    assert cli.main(["datasets", "--help"]) == 0
    assert "download" in capsys.readouterr().out


def test_add_subparsers_and_register_command(env, capsys, monkeypatch):
    monkeypatch.setattr(cli, "COMMANDS", dict(cli.COMMANDS))
    seen = []

    def configure(p):
        p.add_argument("dataset_id")

    def run_touch(args):
        seen.append(args.dataset_id)
        if args.dataset_id == "bad":
            raise ValueError("bad id")
        if args.dataset_id == "corrupt":
            raise kd.DatasetFormatError("some.h5: truncated")
        return 0

    cli.register_command("touch", "a test command", configure, run_touch)
    top = argparse.ArgumentParser(prog="kcpo-gym")
    sub = top.add_subparsers(dest="command")
    cli.add_subparsers(sub)
    args = top.parse_args(["datasets", "touch", ID])
    assert run(args.func, args) == 0 and seen == [ID]
    args = top.parse_args(["datasets", "touch", "bad"])
    assert run(args.func, args) == 2
    _one_line_error(capsys.readouterr().err)
    args = top.parse_args(["datasets", "touch", "corrupt"])
    assert run(args.func, args) == 1  # a data error that means a failed check
    _one_line_error(capsys.readouterr().err)
    args = top.parse_args(["datasets", "list"])
    assert run(args.func, args) == 0


def test_one_error_convention():
    """The data CLI has no exit codes or error handling of its own: core.cli's, with the data
    errors that mean a failed check registered there."""
    from kcpo_gym.core import cli as core_cli

    for name in ("EXIT_OK", "EXIT_FAILED", "EXIT_USAGE", "command"):
        assert not hasattr(cli, name) or getattr(cli, name) is getattr(core_cli, name, None)
    for exc in (kd.ChecksumError, kd.DatasetFormatError, kd.ManifestError, kd.DownloadError):
        assert exc in core_cli._CHECK_ERRORS


def test_generate_user_errors(env, capsys):
    assert cli.main(["datasets", "generate"]) == 2
    assert cli.main(["datasets", "generate", "pendulum/T10"]) == 2  # not an expert dataset id
    assert cli.main(["datasets", "generate", "nope/boxddp-T10-v0"]) == 2  # unknown env
    assert cli.main(["datasets", "generate", "pendulum/boxddp-T10-seed2-v0", "--seed", "3"]) == 2
    assert cli.main(["datasets", "generate", "pendulum/boxddp-T10-v0"]) == 2  # no generator
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 5 and all(line.startswith("kcpo-gym: error: ") for line in err), err
    assert "seed 2" in err[3] and "entry point" in err[4]


def test_generate_seed_writes_the_seed_id(env, tmp_path, capsys):
    calls = []

    def gen(dataset_id, path, *, progress=None):
        calls.append((dataset_id, Path(path).name))
        meta = synthetic_metadata(dataset_id, seed=kd.schema.parse_dataset_id(dataset_id).seed)
        kd.write_dataset(path, synthetic_splits(), meta)
        return path

    kd.set_generator(gen)
    out = tmp_path / "pub"
    assert cli.main(["datasets", "generate", ID, "--seed", "3", "--publish", str(out),
                     "--no-progress"]) == 0
    assert calls == [("pendulum/boxddp-T10-seed3-v0", "pendulum_boxddp-T10-seed3-v0.h5")]
    entry = kd.manifest.load_manifest(out / "manifest.json").get("pendulum/boxddp-T10-seed3-v0")
    assert entry.seed == 3 and entry.file == "pendulum_boxddp-T10-seed3-v0.h5"
    assert cli.main(["datasets", "generate", ID, "--seed", "0", "--no-progress"]) == 0
    assert calls[-1] == (ID, "pendulum_boxddp-T10-v0.h5")
    assert "pendulum/boxddp-T10-seed3-v0" in capsys.readouterr().out
