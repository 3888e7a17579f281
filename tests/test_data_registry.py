"""Resolution cache -> shipped -> remote -> generate; env vars at call time; generator hook."""

from __future__ import annotations

import ast
import importlib.metadata
import shutil
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import pytest
from data_support import (
    ServerFaults,
    manifest_with,
    serve_directory,
    synthetic_metadata,
    synthetic_splits,
)

import kcpo_gym.data as kd
from kcpo_gym.data import registry as reg
from kcpo_gym.data.manifest import write_manifest

ID = "pendulum/boxddp-T10-v0"
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def env(isolated_data):
    """Isolated locations: shipped dir (manifest only), remote dir (the file), empty home."""
    return isolated_data


def _generator(calls, seed=7, dataset_id=None, horizon=10, delay=0.0):
    def gen(dataset_id_arg, path, *, progress=None):
        calls.append((dataset_id_arg, Path(path)))
        time.sleep(delay)
        meta = synthetic_metadata(dataset_id or dataset_id_arg)
        if dataset_id is None and "-seed" in dataset_id_arg:
            meta["seed"] = kd.schema.parse_dataset_id(dataset_id_arg).seed
        kd.write_dataset(path, synthetic_splits(seed=seed, horizon=horizon), meta)
        return path

    return gen


def _fake_entry_points(monkeypatch, **targets):
    """Replace the installed entry points of the generator group by ``name=module:attr``."""
    eps = tuple(importlib.metadata.EntryPoint(name, value, reg.GENERATOR_GROUP)
                for name, value in targets.items())
    monkeypatch.setattr(reg, "_entry_points", lambda group: eps if group == reg.GENERATOR_GROUP
                        else ())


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
    _fake_entry_points(monkeypatch)
    with pytest.raises(kd.GeneratorUnavailableError, match="no dataset generator.*'boxddp'"):
        kd.load(ID, generate=True)
    with pytest.raises(kd.GeneratorUnavailableError, match="entry point"):
        reg.get_generator()
    with pytest.raises(kd.GeneratorUnavailableError, match="nope/x"):
        reg.get_generator("nope/x")  # not an id any generator writes


def test_generator_from_entry_point(env, monkeypatch):
    calls = []
    module = types.ModuleType("_kcpo_fake_generation")
    module.generate_dataset = _generator(calls)
    module.not_callable = 3
    monkeypatch.setitem(sys.modules, "_kcpo_fake_generation", module)
    _fake_entry_points(monkeypatch, boxddp="_kcpo_fake_generation:generate_dataset",
                       other="_kcpo_fake_generation:not_callable")
    assert kd.load(ID, generate=True).source == "generated" and len(calls) == 1
    assert reg.get_generator("pendulum/boxddp-T3-v0") is module.generate_dataset
    with pytest.raises(kd.GeneratorUnavailableError, match="not callable"):
        reg.get_generator("pendulum/other-T10-v0")  # the id's expert picks the entry point
    with pytest.raises(kd.GeneratorUnavailableError, match="'third'"):
        reg.get_generator("pendulum/third-T10-v0")
    kd.set_generator(_generator([]))  # set_generator overrides the entry points
    assert reg.get_generator("pendulum/other-T10-v0") is not module.not_callable


def test_installed_entry_point_is_the_box_ddp_generator():
    from kcpo_gym.experts.generation import generate_dataset

    names = {ep.name: ep.value for ep in reg._entry_points(reg.GENERATOR_GROUP)}
    assert names.get("boxddp") == "kcpo_gym.experts.generation:generate_dataset"
    assert reg.get_generator("pendulum/boxddp-T10-v0") is generate_dataset


def test_broken_generator_module_not_masked(env, monkeypatch, tmp_path):
    (tmp_path / "_kcpo_broken_gen.py").write_text("import _kcpo_missing_dependency_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    _fake_entry_points(monkeypatch, boxddp="_kcpo_broken_gen:generate_dataset")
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


def test_any_horizon_and_seed_loads_by_id_without_a_manifest_entry(env):
    calls = []
    for dataset_id, horizon in (("pendulum/boxddp-T7-v0", 7),
                                ("pendulum/boxddp-T10-seed3-v0", 10)):
        kd.set_generator(_generator(calls, horizon=horizon))
        assert dataset_id not in kd.list_datasets()
        with pytest.raises(kd.DatasetNotFoundError, match="not in the manifest"):
            kd.load(dataset_id, remote=env.remote.as_uri())  # not downloadable: no checksum
        ds = kd.load(dataset_id, generate=True)
        file = kd.schema.dataset_file_name(dataset_id)
        assert ds.source == "generated" and ds.path == env.home / "datasets" / "generated" / file
        assert ds.dataset_id == dataset_id and ds.horizon == horizon
        assert kd.load(dataset_id).path == ds.path  # found again without generating
    assert [c[0] for c in calls] == ["pendulum/boxddp-T7-v0", "pendulum/boxddp-T10-seed3-v0"]
    assert kd.load("pendulum/boxddp-T10-seed3-v0").metadata["seed"] == 3
    # a copy of the id in the cache is used first (format and id checked, no checksum known)
    seeded = env.home / "datasets" / "pendulum_boxddp-T7-v0.h5"
    shutil.copy(env.home / "datasets" / "generated" / seeded.name, seeded)
    assert kd.load("pendulum/boxddp-T7-v0").source == "cache"
    with pytest.raises(ValueError, match="unknown dataset id 'pendulum/T7'"):
        kd.load("pendulum/T7", generate=True)


def test_concurrent_loads_generate_once(env):
    calls = []
    kd.set_generator(_generator(calls, delay=0.5))
    barrier = threading.Barrier(2)
    results, errors = [], []

    def worker():
        barrier.wait()
        try:
            results.append(kd.load(ID, generate=True).path)
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert errors == [] and results == [env.generated, env.generated]
    assert len(calls) == 1  # the second waited on the lock and took the first one's file


def test_shipped_dirs_ignore_a_datasets_package_beside_kcpo_gym(tmp_path, monkeypatch):
    site = tmp_path / "site-packages"
    hf = site / "datasets"  # Hugging Face's `datasets` package, installed beside kcpo_gym
    hf.mkdir(parents=True)
    (hf / "__init__.py").write_text("")
    (hf / "manifest.json").write_text("{}")
    package = site / "kcpo_gym"
    package.mkdir()
    monkeypatch.setattr(reg, "_PACKAGE_DIR", package)
    assert reg.shipped_dirs() == [] and reg.manifest_path() is None
    assert kd.list_datasets() == []
    (package / "_datasets").mkdir()
    write_manifest(package / "_datasets" / "manifest.json", manifest_with({}))
    assert reg.shipped_dirs() == [package / "_datasets"]
    assert reg.manifest_path() == package / "_datasets" / "manifest.json"


def test_data_layer_does_not_import_experts_or_policies(tmp_path):
    """The registry, the CLI parser and loading a shipped dataset import nothing above data."""
    code = (
        "import sys, kcpo_gym.data as kd, kcpo_gym.data.cli as cli\n"
        "cli.build_parser()\n"
        "ids = kd.list_datasets()\n"
        "ds = kd.load(ids[0]).load_all()\n"
        "kd.registry.local_copies('pendulum/boxddp-T7-seed2-v0')\n"
        "bad = sorted(m for m in sys.modules if m.startswith(('kcpo_gym.experts', "
        "'kcpo_gym.policies')))\n"
        "print(len(ids), bad)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={"KCPO_GYM_HOME": str(tmp_path), "PATH": "/usr/bin:/bin"},
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split(None, 1)[1].strip() == "[]", out.stdout


    for path in (REPO / "kcpo_gym" / "data").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            for name in names:
                assert not name.startswith(("kcpo_gym.experts", "kcpo_gym.policies")), \
                    f"{path.name} imports {name}"
