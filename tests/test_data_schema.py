"""HDF5 schema, writer and reader: round trips, validation, atomic writes, bad files."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from data_support import synthetic_metadata, synthetic_splits
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import kcpo_gym.data.dataset as dataset_mod
from kcpo_gym.data.dataset import Dataset, open_dataset, write_dataset
from kcpo_gym.data.errors import DatasetFormatError
from kcpo_gym.data.schema import (
    FIELDS,
    FORMAT,
    FORMAT_VERSION,
    SPLITS,
    DatasetName,
    dataset_file_name,
    format_dataset_id,
    parse_dataset_id,
)


def _write(tmp_path: Path, name: str = "d.h5", **kw) -> Path:
    meta = kw.pop("meta", synthetic_metadata())
    return write_dataset(tmp_path / name, synthetic_splits(**kw), meta)


# --------------------------------------------------------------------------------------------------
# round trips


def test_round_trip_pendulum_like(tmp_path):
    splits = synthetic_splits(n_state=3, n_ctrl=1, horizon=10, seed=1)
    meta = synthetic_metadata("pendulum/boxddp-T10-v0", "KCPO/Pendulum-v0")
    path = write_dataset(tmp_path / "p.h5", splits, meta)
    assert path == tmp_path / "p.h5"
    ds = open_dataset(path)
    assert isinstance(ds, Dataset)
    assert ds.path == path and isinstance(ds.path, Path)
    assert ds.splits == SPLITS
    assert ds.counts == {"train": 20, "val": 5, "test": 5, "val_ood": 5, "test_ood": 5}
    m = ds.metadata
    assert m["format"] == FORMAT and m["format_version"] == FORMAT_VERSION
    assert m["dataset_id"] == "pendulum/boxddp-T10-v0" and m["env_id"] == "KCPO/Pendulum-v0"
    assert (m["horizon"], m["n_state"], m["n_ctrl"], m["seed"]) == (10, 3, 1, 0)
    assert m["expert"] == {"name": "SyntheticExpert", "parameters": {"max_iter": 500, "tol": 1e-3}}
    assert m["created"] == "2026-01-01T00:00:00Z"
    assert isinstance(m["kcpo_gym_version"], str)
    for split in SPLITS:
        got = ds[split]
        assert set(got) == set(splits[split])
        assert "goal" not in got
        for field, want in splits[split].items():
            np.testing.assert_array_equal(got[field], want)
        assert got["x"].dtype == np.float64 and got["u"].dtype == np.float64
        assert got["converged"].dtype == np.bool_ and got["iterations"].dtype == np.int64
        assert got["x"].shape == (got.n_samples, 11, 3) and got["u"].shape == (got.n_samples, 10, 1)
    assert not ds.has_goal
    assert "pendulum/boxddp-T10-v0" in repr(ds) and "train=20" in repr(ds)
    assert "x[20, 11, 3]" in repr(ds["train"])


def test_round_trip_reacher_like_with_goal(tmp_path):
    splits = synthetic_splits(n_state=4, n_ctrl=2, horizon=10, goal=True, seed=2)
    path = write_dataset(tmp_path / "r.h5", splits, synthetic_metadata("reacher/boxddp-T10-v0"))
    with open_dataset(path) as ds:
        assert ds.has_goal and ds.n_state == 4 and ds.n_ctrl == 2
        for split in SPLITS:
            np.testing.assert_array_equal(ds[split]["goal"], splits[split]["goal"])
            assert ds[split]["goal"].shape == (ds.counts[split], 4)
        np.testing.assert_array_equal(ds["test"]["x_init"], ds["test_ood"]["x_init"])
    assert ds.closed
    with pytest.raises(ValueError, match="closed"):
        ds["train"]


def test_storage_is_float64_compressed_chunked_by_sample(tmp_path):
    splits = synthetic_splits(counts={"train": 300})
    for k in ("x", "u", "x_init", "u_lower", "u_upper", "cost"):
        splits["train"][k] = splits["train"][k].astype(np.float32).astype(np.float64)
    splits["train"]["u"] = splits["train"]["u"].astype(np.float32)  # converted on write
    path = write_dataset(tmp_path / "c.h5", splits, synthetic_metadata())
    with h5py.File(path) as f:
        for field in FIELDS:
            if field == "goal":
                continue
            d = f["train"][field]
            assert d.compression == "gzip" and d.fletcher32 and d.shuffle
            assert d.chunks[1:] == d.shape[1:]  # whole samples per chunk
        assert f["train/u"].dtype == np.float64 and f["train/x"].dtype == np.float64
        assert f["train/converged"].dtype == np.bool_


def test_rewrite_is_byte_identical(tmp_path):
    a = _write(tmp_path, "a.h5", seed=3)
    b = _write(tmp_path, "b.h5", seed=3)
    assert a.read_bytes() == b.read_bytes()


def test_torch_tensors_accepted(tmp_path):
    splits = synthetic_splits()
    splits["train"] = {k: torch.as_tensor(v) for k, v in splits["train"].items()}
    path = write_dataset(tmp_path / "t.h5", splits, synthetic_metadata())
    ds = open_dataset(path)
    np.testing.assert_array_equal(ds["train"]["u"], splits["train"]["u"].numpy())


def test_subset_of_splits_and_inferred_metadata(tmp_path):
    meta = synthetic_metadata()
    path = write_dataset(tmp_path / "s.h5", synthetic_splits(counts={"train": 4}, horizon=3), meta)
    ds = open_dataset(path)
    assert ds.splits == ("train",) and ds.horizon == 3
    with pytest.raises(KeyError, match="no split 'val'"):
        ds["val"]
    with pytest.raises(KeyError, match="no field 'goal'"):
        ds["train"]["goal"]


def test_source_date_epoch_sets_created(tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "0")
    meta = synthetic_metadata()
    del meta["created"]
    ds = open_dataset(write_dataset(tmp_path / "e.h5", synthetic_splits(), meta))
    assert ds.metadata["created"] == "1970-01-01T00:00:00Z"


def test_summary(tmp_path):
    ds = open_dataset(_write(tmp_path))
    s = ds.summary()
    assert set(s) == set(SPLITS)
    assert s["train"]["n_samples"] == 20
    assert 0 < s["train"]["at_bound_fraction"] <= 1
    assert 0 <= s["train"]["converged_fraction"] <= 1


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    n=st.integers(1, 6),
    m=st.integers(1, 3),
    horizon=st.integers(1, 12),
    count=st.integers(1, 30),
    goal=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_round_trip_property(tmp_path, n, m, horizon, count, goal, seed):
    counts = {s: count for s in SPLITS}
    splits = synthetic_splits(n, m, horizon, counts=counts, goal=goal, seed=seed)
    path = write_dataset(tmp_path / f"h{seed}.h5", splits,
                         synthetic_metadata(f"synthetic/plans-T{horizon}-v0"))
    ds = open_dataset(path)
    for s in SPLITS:
        for k, v in splits[s].items():
            np.testing.assert_array_equal(ds[s][k], v)


# --------------------------------------------------------------------------------------------------
# validation on write


def _bad(mutate, match, tmp_path, **kw):
    splits = synthetic_splits(**kw)
    meta = synthetic_metadata()
    mutate(splits, meta)
    target = tmp_path / "bad.h5"
    with pytest.raises(ValueError, match=match):
        write_dataset(target, splits, meta)
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda s, m: s["val"].__setitem__("u", s["val"]["u"][:, :5]), r"'val'.*'u'.*shape"),
        (lambda s, m: s["val"].__setitem__("x", s["val"]["x"][..., :2]), r"'val'.*'x'.*shape"),
        (lambda s, m: s["train"]["x"].__setitem__((0, 3, 1), np.nan), r"'x'.*non-finite"),
        (lambda s, m: s["test"]["cost"].__setitem__(2, np.inf), r"'test'.*'cost'.*non-finite"),
        (
            lambda s, m: s["train"].__setitem__("converged", s["train"]["converged"].astype(int)),
            r"'converged'.*bool",
        ),
        (
            lambda s, m: s["train"].__setitem__("iterations", s["train"]["iterations"] * 1.0),
            r"'iterations'.*integer",
        ),
        (lambda s, m: s["train"].__setitem__("u", s["train"]["u"] * 2.0), r"'u'.*outside"),
        (
            lambda s, m: s["train"]["u_upper"].__setitem__(0, -3.0),
            r"'train'.*u_lower/u_upper needs lo < hi",
        ),
        (lambda s, m: s["train"]["x"].__setitem__((0, 0, 0), 9.0), r"x\[:, 0\] must equal x_init"),
        (lambda s, m: s["train"].__setitem__("extra", s["train"]["cost"]), r"unknown field.*extra"),
        (lambda s, m: s["train"].pop("cost"), r"'train'.*missing field.*cost"),
        (lambda s, m: s.__setitem__("holdout", s["val"]), r"unknown split.*holdout"),
        (lambda s, m: s["train"].__setitem__("goal", s["train"]["x_init"]), r"goal"),
        (
            lambda s, m: s["train"].__setitem__("x_init", s["train"]["x_init"].astype(complex)),
            r"'x_init'.*real float",
        ),
        (lambda s, m: m.pop("dataset_id"), r"missing metadata: dataset_id"),
        (lambda s, m: m.__setitem__("dataset_id", "no slash"), r"dataset_id"),
        (lambda s, m: m.__setitem__("expert", {"parameters": {}}), r"expert.*name"),
        (lambda s, m: m.__setitem__("expert", "not json"), r"expert.*JSON"),
        (lambda s, m: m.__setitem__("n_state", 4), r"'x_init'.*shape"),
        (lambda s, m: m.__setitem__("horizon", 9), r"'x'.*shape"),
        (lambda s, m: m.__setitem__("seed", -1), r"seed"),
        (lambda s, m: m.__setitem__("created", "yesterday"), r"created"),
        (lambda s, m: m.__setitem__("format_version", 2), r"format_version"),
        (lambda s, m: m.__setitem__("notes", {"a": 1}), r"notes.*extra metadata"),
    ],
)
def test_write_rejects_bad_input(tmp_path, mutate, match):
    _bad(mutate, match, tmp_path)


def test_write_rejects_empty_and_non_dict(tmp_path):
    with pytest.raises(ValueError, match="splits"):
        write_dataset(tmp_path / "x.h5", {}, synthetic_metadata())
    with pytest.raises(ValueError, match="at least one sample"):
        write_dataset(
            tmp_path / "x.h5", synthetic_splits(counts={"train": 0}), synthetic_metadata()
        )
    with pytest.raises(ValueError, match="metadata"):
        write_dataset(tmp_path / "x.h5", synthetic_splits(), ["not", "a", "dict"])
    assert list(tmp_path.iterdir()) == []


def test_extra_scalar_metadata_round_trips(tmp_path):
    meta = synthetic_metadata(protocol="default", n_train=20, bound_scale=1.5, mixed=False)
    ds = open_dataset(write_dataset(tmp_path / "m.h5", synthetic_splits(), meta))
    assert ds.metadata["protocol"] == "default" and ds.metadata["n_train"] == 20
    assert ds.metadata["bound_scale"] == 1.5 and ds.metadata["mixed"] is False


# --------------------------------------------------------------------------------------------------
# atomic writes


def test_failed_write_leaves_no_file(tmp_path, monkeypatch):
    calls = []
    real = dataset_mod._write_split

    def failing(f, name, arrays):
        calls.append(name)
        if len(calls) == 3:
            raise OSError("disk full (simulated)")
        real(f, name, arrays)

    monkeypatch.setattr(dataset_mod, "_write_split", failing)
    target = tmp_path / "out.h5"
    with pytest.raises(OSError, match="simulated"):
        write_dataset(target, synthetic_splits(), synthetic_metadata())
    assert len(calls) == 3
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []  # the temporary file is gone too


def test_failed_rewrite_keeps_old_file(tmp_path, monkeypatch):
    target = _write(tmp_path, "out.h5", seed=5)
    before = target.read_bytes()

    def failing(f, name, arrays):
        raise KeyboardInterrupt  # e.g. Ctrl-C midway

    monkeypatch.setattr(dataset_mod, "_write_split", failing)
    with pytest.raises(KeyboardInterrupt):
        write_dataset(target, synthetic_splits(seed=6), synthetic_metadata())
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["out.h5"]


def test_write_creates_parent_directories(tmp_path):
    path = write_dataset(tmp_path / "a" / "b" / "d.h5", synthetic_splits(), synthetic_metadata())
    assert open_dataset(path).counts["train"] == 20


# --------------------------------------------------------------------------------------------------
# reading bad files


def _err(path: Path, *needles: str) -> str:
    with pytest.raises(DatasetFormatError) as info:
        ds = open_dataset(path)
        ds.load_all()
    msg = str(info.value)
    assert str(path) in msg, msg
    for n in needles:
        assert n in msg, msg
    return msg


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.h5"):
        open_dataset(tmp_path / "nope.h5")


def test_directory(tmp_path):
    _err(tmp_path, "directory")


def test_garbage_bytes(tmp_path):
    p = tmp_path / "garbage.h5"
    p.write_bytes(os.urandom(4096))
    _err(p, "not an HDF5 file")
    e = tmp_path / "empty.h5"
    e.write_bytes(b"")
    _err(e, "not an HDF5 file")
    t = tmp_path / "text.h5"
    t.write_text(json.dumps({"format": "kcpo-gym-dataset"}))
    _err(t, "not an HDF5 file")


def test_hdf5_of_another_layout(tmp_path):
    p = tmp_path / "other.h5"
    with h5py.File(p, "w") as f:
        f.create_dataset("observations", data=np.zeros((10, 3)))
        f.attrs["author"] = "someone"
    _err(p, "another layout", "no root attribute 'format'", "observations")
    q = tmp_path / "minari_like.h5"
    with h5py.File(q, "w") as f:
        f.attrs["format"] = "minari"
    _err(q, "another layout", "'minari'")


def test_future_format_version(tmp_path):
    p = _write(tmp_path)
    with h5py.File(p, "r+") as f:
        f.attrs["format_version"] = np.int64(FORMAT_VERSION + 1)
    msg = _err(p, f"format_version {FORMAT_VERSION + 1}", "newer than this reader supports")
    assert f"format_version {FORMAT_VERSION})" in msg or f"({FORMAT_VERSION})" in msg


def test_truncated_file(tmp_path):
    p = _write(tmp_path, counts={"train": 200})
    data = p.read_bytes()
    for cut in (8, 100, 2000, len(data) // 2, len(data) - 10):
        q = tmp_path / f"trunc{cut}.h5"
        q.write_bytes(data[:cut])
        with pytest.raises(DatasetFormatError) as info:
            open_dataset(q).load_all()
        assert str(q) in str(info.value)
        if cut >= 100:
            assert f"truncated HDF5 file ({cut} of {len(data)} bytes" in str(info.value)


def test_flipped_data_byte_detected_on_read(tmp_path):
    splits = synthetic_splits(counts={"train": 500})
    p = write_dataset(tmp_path / "f.h5", splits, synthetic_metadata())
    with h5py.File(p) as f:
        offset = f["train/x"].id.get_chunk_info(0).byte_offset
    data = bytearray(p.read_bytes())
    data[offset + 50] ^= 0xFF
    p.write_bytes(bytes(data))
    _err(p, "'train'", "'x'", "corrupted")


def _rewrite_field(path: Path, split: str, field: str, value: np.ndarray) -> None:
    with h5py.File(path, "r+") as f:
        del f[split][field]
        f[split].create_dataset(field, data=value)


def test_bad_arrays_in_file_never_returned(tmp_path):
    p = _write(tmp_path)
    u = open_dataset(p)["train"]["u"].copy()
    u[0, 0, 0] = np.nan
    _rewrite_field(p, "train", "u", u)
    _err(p, "'train'", "'u'", "non-finite")

    p2 = _write(tmp_path, "b.h5")
    _rewrite_field(p2, "val", "x", np.zeros((5, 11, 2)))
    _err(p2, "'val'", "'x'", "shape")

    p3 = _write(tmp_path, "c.h5")
    _rewrite_field(p3, "test", "u", open_dataset(p3)["test"]["u"].astype(np.float32))
    _err(p3, "'test'", "'u'", "dtype")

    p4 = _write(tmp_path, "d.h5")
    with h5py.File(p4, "r+") as f:
        del f["train"]["cost"]
    _err(p4, "'train'", "missing field", "cost")

    p5 = _write(tmp_path, "e.h5")
    with h5py.File(p5, "r+") as f:
        f.create_group("scratch")
    _err(p5, "unexpected member '/scratch'")

    p6 = _write(tmp_path, "f.h5")
    with h5py.File(p6, "r+") as f:
        del f.attrs["env_id"]
    _err(p6, "env_id")

    p7 = _write(tmp_path, "g.h5")
    with h5py.File(p7, "r+") as f:
        f.attrs["expert"] = "{broken"
    _err(p7, "expert")

    p8 = _write(tmp_path, "h.h5")
    u8 = open_dataset(p8)["train"]["u"].copy()
    u8[1, 2, 0] = 5.0  # outside the box
    _rewrite_field(p8, "train", "u", u8)
    _err(p8, "'train'", "'u'", "outside")


# --------------------------------------------------------------------------------------------------
# dataset ids


def test_published_ids_keep_their_names():
    assert format_dataset_id("pendulum", 10) == "pendulum/boxddp-T10-v0"
    assert format_dataset_id("cartpole-swingup", 20, 0) == "cartpole-swingup/boxddp-T20-v0"
    assert dataset_file_name("pendulum/boxddp-T10-v0") == "pendulum_boxddp-T10-v0.h5"
    assert parse_dataset_id("differential-drive/boxddp-T20-v0") == DatasetName(
        "differential-drive", "boxddp", 20, 0, 0)


def test_other_seeds_get_their_own_id_and_file():
    seeded = format_dataset_id("pendulum", 10, seed=3)
    assert seeded == "pendulum/boxddp-T10-seed3-v0" != format_dataset_id("pendulum", 10)
    assert dataset_file_name(seeded) == "pendulum_boxddp-T10-seed3-v0.h5"
    assert parse_dataset_id(seeded).seed == 3


@pytest.mark.parametrize("bad", [
    "pendulum/boxddp-T10-seed0-v0",  # seed 0 has exactly one id: without the seed part
    "pendulum/boxddp-T0-v0", "pendulum/boxddp-T010-v0", "pendulum/boxddp-T10",
    "Pendulum/boxddp-T10-v0", "pendulum/box-ddp-T10-v0", "pendulum/boxddp-T10-seed-1-v0",
    "pendulum", 3, None,
])
def test_parse_rejects_other_ids(bad):
    with pytest.raises(ValueError, match="dataset_id"):
        parse_dataset_id(bad)


@settings(max_examples=60, deadline=None)
@given(env=st.from_regex(r"[a-z0-9][a-z0-9-]{0,15}", fullmatch=True),
       expert=st.from_regex(r"[a-z][a-z0-9]{0,8}", fullmatch=True),
       horizon=st.integers(1, 10**4), seed=st.integers(0, 2**32), version=st.integers(0, 99))
def test_id_round_trip_property(env, expert, horizon, seed, version):
    dataset_id = format_dataset_id(env, horizon, seed, expert=expert, version=version)
    assert parse_dataset_id(dataset_id) == DatasetName(env, expert, horizon, seed, version)


def test_metadata_must_match_the_id(tmp_path):
    splits = synthetic_splits(horizon=10)
    with pytest.raises(ValueError, match="seed: 0 does not match dataset_id"):
        write_dataset(tmp_path / "a.h5", splits, synthetic_metadata("pendulum/boxddp-T10-seed4-v0"))
    with pytest.raises(ValueError, match="horizon: 10 does not match"):
        write_dataset(tmp_path / "b.h5", splits, synthetic_metadata("pendulum/boxddp-T20-v0"))
    path = write_dataset(tmp_path / "c.h5", splits,
                         synthetic_metadata("pendulum/boxddp-T10-seed4-v0", seed=4))
    assert open_dataset(path).metadata["seed"] == 4
    assert not (tmp_path / "a.h5").exists() and not (tmp_path / "b.h5").exists()


# --------------------------------------------------------------------------------------------------
# arrays handed out


def test_split_arrays_are_read_only(tmp_path):
    path = _write(tmp_path, seed=4)
    ds = open_dataset(path)
    u = ds["train"]["u"]
    before = u.copy()
    assert not u.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        u[0, 0, 0] = 123.0
    with pytest.raises(ValueError, match="read-only"):
        ds["train"]["cost"] += 1.0
    with pytest.raises(ValueError, match="read-only"):
        np.clip(ds["val"]["x"], 0, 1, out=ds["val"]["x"])
    np.testing.assert_array_equal(ds["train"]["u"], before)  # the cached split is unchanged
    np.testing.assert_array_equal(open_dataset(path)["train"]["u"], before)
    assert all(not a.flags.writeable for split in ds.splits for a in ds[split].values())
    copy = np.array(ds["train"]["u"])  # a copy is the caller's to edit
    copy[0, 0, 0] = 1.0
