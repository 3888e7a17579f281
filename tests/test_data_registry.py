"""Resolution cache -> shipped -> remote -> generate; env vars at call time; generator hook."""

from __future__ import annotations

import shutil
import sys
import types
from pathlib import Path

import pytest

import kcpo_gym.data as kd
from kcpo_gym.data import registry as reg
from kcpo_gym.data.manifest import write_manifest
from kcpo_gym.data.testing import (
    ServerFaults,
    manifest_with,
    serve_directory,
    synthetic_metadata,
    synthetic_splits,
)

ID = "pendulum/boxddp-T10-v0"
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def env(isolated_data):
    """Isolated locations: shipped dir (manifest only), remote dir (the file), empty home."""
    return isolated_data


def _generator(calls, seed=7, dataset_id=None):
    def gen(dataset_id_arg, path):
        calls.append((dataset_id_arg, Path(path)))
        kd.write_dataset(
            path, synthetic_splits(seed=seed), synthetic_metadata(dataset_id or dataset_id_arg)
        )
        return path

    return gen


def test_public_api_names():
    for name in (
        "load",
        "download",
        "list_datasets",
        "open_dataset",
        "ChecksumError",
        "DatasetFormatError",
        "write_dataset",
        "Dataset",
    ):
        assert name in kd.__all__ and hasattr(kd, name)
    assert issubclass(kd.ChecksumError, ValueError) and issubclass(
        kd.DatasetFormatError, ValueError
    )


def test_default_locations(monkeypatch, tmp_path):
    monkeypatch.delenv("KCPO_GYM_HOME", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert reg.cache_dir() == tmp_path / ".cache" / "kcpo-gym" / "datasets"
    assert any(d.resolve() == (REPO / "datasets").resolve() for d in reg.shipped_dirs())
    assert reg.manifest_path().resolve() == (REPO / "datasets" / "manifest.json").resolve()
    assert kd.list_datasets() == sorted(kd.list_datasets())


def test_list_and_unknown_id(env):
    assert kd.list_datasets() == [ID]
    with pytest.raises(ValueError, match=f"unknown dataset id 'nope/x'.*known ids: {ID}"):
        kd.load("nope/x")


def test_shipped(env):
    shutil.copy(env.file, env.shipped / env.entry["file"])
    ds = kd.load(ID)
    assert ds.source == "shipped" and ds.path == env.shipped / env.entry["file"]
    assert ds["train"]["u"].shape == (20, 10, 1)


def test_cache_before_shipped(env):
    shutil.copy(env.file, env.shipped / env.entry["file"])
    env.cache.parent.mkdir(parents=True)
    shutil.copy(env.file, env.cache)
    ds = kd.load(ID)
    assert ds.source == "cache" and ds.path == env.cache


def test_corrupt_cache_skipped_for_shipped(env):
    shutil.copy(env.file, env.shipped / env.entry["file"])
    env.cache.parent.mkdir(parents=True)
    data = bytearray(env.file.read_bytes())
    data[len(data) // 2] ^= 0xFF
    env.cache.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match="sha256"):
        ds = kd.load(ID)
    assert ds.source == "shipped"


def test_remote_when_not_local_then_cache(env):
    with serve_directory(env.remote) as srv:
        ds = kd.load(ID, remote=srv.url, progress=False)
        assert ds.source == "remote" and ds.path == env.cache
        assert len(srv.faults.requests) == 1
        again = kd.load(ID, remote=srv.url)
        assert again.source == "cache" and len(srv.faults.requests) == 1


def test_remote_checksum_error_propagates(env):
    with serve_directory(env.remote, ServerFaults(flip_byte=100)) as srv:
        with pytest.raises(kd.ChecksumError):
            kd.load(ID, remote=srv.url, progress=False)
    assert not env.cache.exists()


def test_remote_failure_falls_back_to_generate(env):
    calls = []
    kd.set_generator(_generator(calls))
    with serve_directory(env.remote, ServerFaults(status=404)) as srv:
        with pytest.warns(UserWarning, match="generating"):
            ds = kd.load(ID, remote=srv.url, generate=True, progress=False)
    assert ds.source == "generated" and calls == [(ID, env.generated)]


def test_env_vars_read_at_call_time(env, tmp_path, monkeypatch):
    with serve_directory(env.remote) as srv:
        monkeypatch.setenv("KCPO_GYM_REMOTE", srv.url)
        ds = kd.load(ID, progress=False)
        assert ds.source == "remote" and ds.path == env.cache
        other = tmp_path / "other-home"
        monkeypatch.setenv("KCPO_GYM_HOME", str(other))
        ds2 = kd.load(ID, progress=False)
        assert ds2.source == "remote" and ds2.path == other / "datasets" / env.entry["file"]
        p = kd.download(ID, progress=False)
        assert p == other / "datasets" / env.entry["file"]
        assert len(srv.faults.requests) == 2
    # remote= overrides $KCPO_GYM_REMOTE (which now points at a dead server)
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "third"))
    ds3 = kd.load(ID, remote=env.remote.as_uri())
    assert ds3.source == "remote"


def test_nothing_available_lists_what_was_tried(env):
    with pytest.raises(kd.DatasetNotFoundError) as info:
        kd.load(ID)
    msg = str(info.value)
    for needle in ("cache", "shipped", "not present", "KCPO_GYM_REMOTE", "generate=True", ID):
        assert needle in msg
    assert isinstance(info.value, FileNotFoundError)


def test_generate_hook(env):
    calls = []
    kd.set_generator(_generator(calls))
    ds = kd.load(ID, generate=True)
    assert ds.source == "generated" and ds.path == env.generated
    assert calls == [(ID, env.generated)]
    # a generated copy is used afterwards, even without generate=True, and not regenerated
    assert kd.load(ID).source == "generated" and kd.load(ID, generate=True).path == env.generated
    assert len(calls) == 1
    # published copies win over generated ones
    shutil.copy(env.file, env.shipped / env.entry["file"])
    assert kd.load(ID, generate=True).source == "shipped"
    assert len(calls) == 1


def test_generate_not_called_when_local(env):
    shutil.copy(env.file, env.shipped / env.entry["file"])
    calls = []
    kd.set_generator(_generator(calls))
    assert kd.load(ID, generate=True).source == "shipped" and calls == []


def test_generator_writing_wrong_dataset(env):
    kd.set_generator(_generator([], dataset_id="other/thing-v0"))
    with pytest.raises(kd.DatasetFormatError, match="other/thing-v0"):
        kd.load(ID, generate=True)


def test_generator_unavailable(env, monkeypatch):
    monkeypatch.setattr(reg, "GENERATOR_MODULE", "_kcpo_no_such_pkg_.generation")
    with pytest.raises(kd.GeneratorUnavailableError, match="no dataset generator"):
        kd.load(ID, generate=True)
    with pytest.raises(kd.GeneratorUnavailableError):
        reg.get_generator()


def test_lazy_default_generator(env, monkeypatch):
    calls = []
    module = types.ModuleType("_kcpo_fake_generation")
    module.generate_dataset = _generator(calls)
    monkeypatch.setitem(sys.modules, "_kcpo_fake_generation", module)
    monkeypatch.setattr(reg, "GENERATOR_MODULE", "_kcpo_fake_generation")
    assert kd.load(ID, generate=True).source == "generated" and len(calls) == 1
    empty = types.ModuleType("_kcpo_fake_empty")
    monkeypatch.setitem(sys.modules, "_kcpo_fake_empty", empty)
    monkeypatch.setattr(reg, "GENERATOR_MODULE", "_kcpo_fake_empty")
    with pytest.raises(kd.GeneratorUnavailableError, match="generate_dataset"):
        reg.get_generator()


def test_broken_generator_module_not_masked(env, monkeypatch, tmp_path):
    (tmp_path / "_kcpo_broken_gen.py").write_text("import _kcpo_missing_dependency_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(reg, "GENERATOR_MODULE", "_kcpo_broken_gen")
    with pytest.raises(ModuleNotFoundError, match="_kcpo_missing_dependency_xyz"):
        reg.get_generator()


def test_set_generator_validates():
    with pytest.raises(TypeError):
        kd.set_generator(42)


def test_unpublished_dataset(env):
    unpublished = dict(env.entry, sha256=None, size=None)
    write_manifest(env.shipped / "manifest.json", manifest_with({ID: unpublished}))
    shutil.copy(env.file, env.shipped / env.entry["file"])
    assert kd.load(ID).source == "shipped"  # format-checked only


def test_wrong_dataset_in_place_skipped(env):
    unpublished = dict(env.entry, sha256=None, size=None)
    write_manifest(env.shipped / "manifest.json", manifest_with({ID: unpublished}))
    kd.write_dataset(
        env.shipped / env.entry["file"], synthetic_splits(), synthetic_metadata("other/thing-v0")
    )
    with pytest.warns(UserWarning, match="other/thing-v0"):
        with pytest.raises(kd.DatasetNotFoundError, match="holds dataset 'other/thing-v0'"):
            kd.load(ID)


def test_garbage_cache_file_replaced_by_download(env):
    env.cache.parent.mkdir(parents=True)
    env.cache.write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="size"):
        ds = kd.load(ID, remote=env.remote.as_uri())
    assert ds.source == "remote" and env.cache.read_bytes() == env.file.read_bytes()
