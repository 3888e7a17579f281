"""Checkpoint trust: the hash covers metadata and tensors, hostile metadata is refused before any
real allocation, corrupt, edited, foreign and old-format files are refused naming the file."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import textwrap

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

import kcpo_gym  # noqa: F401 - registers the envs
from kcpo_gym import policies
from kcpo_gym.core.platform import versions
from kcpo_gym.policies.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    canonical_metadata,
    checkpoint_sha256,
)


def small(tmp_path, name="reflexnet", **config):
    return policies.make(name, "pendulum", seed=1, **config).save(tmp_path / f"{name}.safetensors")


def parts(path):
    with safe_open(str(path), framework="pt") as f:
        return json.loads(f.metadata()["kcpo_gym"]), {k: f.get_tensor(k) for k in f.keys()}


def rewrite(path, meta, tensors, rehash):
    """Write ``tensors`` with ``meta``; ``rehash``: with a freshly computed (valid) hash, as a
    crafted file would carry."""
    if rehash:
        meta = {**meta, "sha256": checkpoint_sha256(meta, tensors)}
    save_file(tensors, str(path), metadata={"kcpo_gym": json.dumps(meta)})
    return path


def test_a_round_trip_records_format_2_and_the_versions(tmp_path):
    path = small(tmp_path)
    meta = policies.read_metadata(path)
    assert meta["format_version"] == FORMAT_VERSION == 2 and "weights_sha256" not in meta
    assert meta["versions"] == versions()
    assert meta["sha256"] == checkpoint_sha256(*parts(path))
    assert policies.load(path).name == "reflexnet"


def test_the_canonical_metadata_ignores_layout_and_the_hash_field():
    a = {"b": 1, "a": {"y": [1, 2.5], "x": None}, "sha256": "anything"}
    b = {"a": {"x": None, "y": [1, 2.5]}, "b": 1}
    assert canonical_metadata(a) == canonical_metadata(b) == b'{"a":{"x":null,"y":[1,2.5]},"b":1}'
    with pytest.raises(ValueError):
        canonical_metadata({"a": float("nan")})


def test_a_header_written_with_other_key_order_and_spacing_still_loads(tmp_path):
    """The hash is over the canonical serialisation, not the header's bytes."""
    meta, tensors = parts(small(tmp_path))
    shuffled = dict(reversed(list(meta.items())))
    path = tmp_path / "respaced.safetensors"
    save_file(tensors, str(path), metadata={"kcpo_gym": json.dumps(shuffled, indent=3)})
    assert policies.load(path).name == "reflexnet"


@pytest.mark.parametrize("edit", [
    lambda m: m.__setitem__("horizon", 20),
    lambda m: m.__setitem__("env_id", "KCPO/Reacher-v0"),
    lambda m: m.__setitem__("dataset_id", "pendulum/boxddp-T20-v0"),
    lambda m: m["config"].__setitem__("hidden_dim", 8),
    lambda m: m.__setitem__("seed", 7),
    lambda m: m["versions"].__setitem__("torch", "0.0"),
    lambda m: m.__setitem__("extra", 1),
    lambda m: m.__setitem__("sha256", "0" * 64),
])
def test_edited_metadata_is_refused_by_the_hash(tmp_path, edit):
    meta, tensors = parts(small(tmp_path))
    edit(meta)
    path = rewrite(tmp_path / "edited.safetensors", meta, tensors, rehash=False)
    with pytest.raises(CheckpointError, match=r"edited\.safetensors: edited or corrupt .*sha256"):
        policies.load(path)
    with pytest.raises(CheckpointError, match="sha256"):
        policies.read_metadata(path)


def test_a_flipped_tensor_byte_is_refused(tmp_path):
    good = small(tmp_path, "kcpo")
    data = bytearray(good.read_bytes())
    header = struct.unpack("<Q", data[:8])[0]
    data[8 + header + 123] ^= 0x01
    flipped = tmp_path / "flipped.safetensors"
    flipped.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"flipped\.safetensors: edited or corrupt"):
        policies.load(flipped)


def test_swapped_tensors_are_refused(tmp_path):
    meta, tensors = parts(small(tmp_path))
    tensors["net.0.bias"], tensors["net.2.bias"] = tensors["net.2.bias"], tensors["net.0.bias"]
    path = rewrite(tmp_path / "swapped.safetensors", meta, tensors, rehash=False)
    with pytest.raises(CheckpointError, match=r"swapped\.safetensors: edited or corrupt"):
        policies.load(path)


def test_foreign_corrupt_and_old_files_are_refused_naming_the_file(tmp_path):
    meta, tensors = parts(small(tmp_path))
    cases = {}
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 64)
    cases[junk] = "not a kcpo-gym policy checkpoint"
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, str(foreign), metadata={"framework": "other"})
    cases[foreign] = "without kcpo-gym metadata"
    other = rewrite(tmp_path / "other.safetensors", {**meta, "format": "x"}, tensors, True)
    cases[other] = "not a kcpo-gym policy checkpoint"
    notjson = tmp_path / "notjson.safetensors"
    save_file(tensors, str(notjson), metadata={"kcpo_gym": "{nope"})
    cases[notjson] = "corrupt checkpoint metadata"
    old = {k: v for k, v in meta.items() if k != "sha256"}
    v1 = rewrite(tmp_path / "v1.safetensors", {**old, "format_version": 1,
                                               "weights_sha256": "0" * 64}, tensors, False)
    cases[v1] = "format_version 1 is no longer read"
    future = rewrite(tmp_path / "future.safetensors", {**meta, "format_version": 3}, tensors,
                     True)
    cases[future] = "format_version 3 is newer"
    nohash = rewrite(tmp_path / "nohash.safetensors", old, tensors, False)
    cases[nohash] = "'sha256' missing"
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes((tmp_path / "reflexnet.safetensors").read_bytes()[:-100])
    cases[truncated] = "not a kcpo-gym policy checkpoint"
    for path, reason in cases.items():
        with pytest.raises(CheckpointError, match=f"{path.name}: .*{reason}"):
            policies.load(path)
    with pytest.raises(CheckpointError, match="is a directory"):
        policies.load(tmp_path)


def test_crafted_files_with_a_valid_hash_must_fit_the_class(tmp_path):
    """A hash is no signature: a crafted file with a recomputed hash is still checked."""
    meta, tensors = parts(small(tmp_path))
    extra = rewrite(tmp_path / "extra.safetensors", meta, {**tensors, "x": torch.zeros(2)}, True)
    with pytest.raises(CheckpointError, match=r"extra\.safetensors: .*unexpected \['x'\]"):
        policies.load(extra)
    fewer = {k: v for k, v in tensors.items() if k != "net.0.bias"}
    missing = rewrite(tmp_path / "missing.safetensors", meta, fewer, True)
    with pytest.raises(CheckpointError, match=r"missing \['net.0.bias'\]"):
        policies.load(missing)
    stray = rewrite(tmp_path / "stray.safetensors", meta,
                    {**tensors, "net.0.bias::scale": torch.ones(1)}, True)
    with pytest.raises(CheckpointError, match="without the values it belongs to"):
        policies.load(stray)
    wrong = dict(tensors)
    wrong["net.0.weight::int16"] = wrong.pop("net.0.weight").double()
    wrong["net.0.weight::scale"] = torch.ones(wrong["net.0.weight::int16"].shape[0])
    dtype = rewrite(tmp_path / "dtype.safetensors", meta, wrong, True)
    with pytest.raises(CheckpointError, match="torch.float64, expected torch.int16"):
        policies.load(dtype)
    bad_config = {**meta, "config": {**meta["config"], "nonsense": 1}}
    config = rewrite(tmp_path / "config.safetensors", bad_config, tensors, True)
    with pytest.raises(CheckpointError, match=r"config\.safetensors: cannot rebuild"):
        policies.load(config)
    bad_policy = rewrite(tmp_path / "policy.safetensors", {**meta, "policy": "nope"}, tensors,
                         True)
    with pytest.raises(CheckpointError, match=r"policy\.safetensors: .*'nope'"):
        policies.load(bad_policy)


_MEASURE = textwrap.dedent("""
    import json, os, resource, sys
    import kcpo_gym
    from kcpo_gym import policies
    policies.load(sys.argv[1])  # warm: imports and kernels count before the baseline
    # a loader that regresses must fail this test, not exhaust the machine: 1 GiB more address
    # space at most (Linux)
    if os.path.exists("/proc/self/statm"):
        with open("/proc/self/statm") as fh:
            size = int(fh.read().split()[0]) * resource.getpagesize()
        resource.setrlimit(resource.RLIMIT_AS, (size + 2**30, resource.getrlimit(
            resource.RLIMIT_AS)[1]))
    out = {}
    for path in sys.argv[2:]:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        try:
            policies.load(path)
            outcome = "loaded"
        except Exception as exc:
            outcome = type(exc).__name__ + ": " + " ".join(str(exc).split())
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        scale = 1 if sys.platform == "darwin" else 1024  # ru_maxrss: bytes on macOS, else KiB
        out[path] = [(after - before) * scale, outcome]
    print(json.dumps(out))
""")


def test_hostile_metadata_is_refused_with_bounded_memory(tmp_path):
    """A small file whose metadata claims hidden_dim 3000 (a ~400 MB ReflexNet; 30000: ~40 GB)
    is refused with the peak RSS growing by less than 20 MiB: the network is built on the meta
    device and its shapes compared with the file's before anything real is allocated. (Peak
    RSS in a fresh process, not tracemalloc: torch's allocator is invisible to tracemalloc.)"""
    good = small(tmp_path, hidden_dim=8)
    meta, tensors = parts(good)
    hostile = []
    for hidden in (3000, 30000):
        edited = {**meta, "config": {**meta["config"], "hidden_dim": hidden}}
        for rehash in (False, True):
            name = f"hidden{hidden}-{'crafted' if rehash else 'edited'}.safetensors"
            hostile.append(rewrite(tmp_path / name, edited, tensors, rehash))
    assert all(p.stat().st_size < 20_000 for p in hostile)
    run = subprocess.run([sys.executable, "-c", _MEASURE, str(good), *map(str, hostile)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    results = json.loads(run.stdout)
    for path in hostile:
        grown, outcome = results[str(path)]
        assert outcome.startswith(f"CheckpointError: {path}"), outcome
        reason = "expects [" if "crafted" in path.name else "edited or corrupt"
        assert reason in outcome, outcome
        assert grown < 20 * 2**20, f"{path.name}: peak RSS grew {grown / 2**20:.0f} MiB"
