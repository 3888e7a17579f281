"""Manifest format: the shipped manifest, parsing, validation errors, entries built from files."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
from data_support import make_published_dataset, manifest_with

from kcpo_gym.core.files import sha256_file
from kcpo_gym.data.errors import ManifestError
from kcpo_gym.data.manifest import (
    Manifest,
    load_manifest,
    parse_manifest,
    write_manifest,
)
from kcpo_gym.data.schema import FORMAT_VERSION, dataset_file_name

REPO = Path(__file__).resolve().parent.parent


def _entry() -> dict:
    return {
        "file": "pendulum_boxddp-T10-v0.h5",
        "size": 1234,
        "sha256": "ab" * 32,
        "format_version": 1,
        "env_id": "KCPO/Pendulum-v0",
        "horizon": 10,
        "seed": 0,
        "n_state": 3,
        "n_ctrl": 1,
        "splits": {"train": 1000, "val": 100, "test": 100, "val_ood": 100, "test_ood": 100},
        "bounds": {
            "in_dist": {"lower": [-2.0], "upper": [2.0]},
            "ood": {"lower": [-1.0], "upper": [1.0]},
        },
        "expert": {"name": "BoxDDPExpert", "parameters": {"tol": 1e-3, "max_iter": 500}},
        "description": "Pendulum, Box-DDP expert, T=10",
        "stats": {"converged_fraction": 1.0},
    }


def test_shipped_manifest_is_valid():
    path = REPO / "datasets" / "manifest.json"
    m = load_manifest(path)
    assert isinstance(m, Manifest)
    for dataset_id, entry in m.entries.items():
        assert entry.format_version <= FORMAT_VERSION, dataset_id
        shipped = REPO / "datasets" / entry.file
        if shipped.exists() and entry.sha256 is not None:  # shipped files match their entry
            assert shipped.stat().st_size == entry.size, dataset_id
            assert sha256_file(shipped) == entry.sha256, dataset_id


def test_parse_good_manifest():
    data = manifest_with({"pendulum/boxddp-T10-v0": _entry()})
    m = parse_manifest(data, "x.json")
    e = m.get("pendulum/boxddp-T10-v0")
    assert e.published and e.size == 1234 and e.horizon == 10
    assert e.bounds["ood"].lower == (-1.0,) and e.bounds["in_dist"].upper == (2.0,)
    assert e.splits["train"] == 1000
    assert m.ids() == ["pendulum/boxddp-T10-v0"]
    assert parse_manifest(m.to_json()).entries == m.entries  # lossless round trip


def test_unpublished_entry():
    e = _entry()
    e["sha256"] = None
    e["size"] = None
    m = parse_manifest(manifest_with({"pendulum/boxddp-T20-v0": e | {"file": "p20.h5"}}))
    assert not m.get("pendulum/boxddp-T20-v0").published


def test_unknown_id_lists_known():
    m = parse_manifest(manifest_with({"pendulum/boxddp-T10-v0": _entry()}))
    with pytest.raises(ValueError, match=r"unknown dataset id 'nope/x'.*pendulum/boxddp-T10-v0"):
        m.get("nope/x")


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda e: e.pop("file"), r"missing key\(s\) file"),
        (lambda e: e.__setitem__("file", "../evil.h5"), r"\.file.*plain file name"),
        (lambda e: e.__setitem__("file", "x.txt"), r"\.file"),
        (lambda e: e.__setitem__("sha256", "XYZ"), r"\.sha256"),
        (lambda e: e.__setitem__("size", None), r"\.size"),
        (lambda e: e.update(sha256=None), r"size without sha256"),
        (lambda e: e.__setitem__("horizon", 0), r"\.horizon"),
        (lambda e: e.__setitem__("horizon", "10"), r"\.horizon"),
        (lambda e: e.__setitem__("seed", True), r"\.seed"),
        (lambda e: e.__setitem__("splits", {"holdout": 3}), r"unknown split 'holdout'"),
        (lambda e: e["splits"].__setitem__("train", 0), r"splits\.train"),
        (lambda e: e["bounds"].pop("ood"), r"\.bounds"),
        (lambda e: e["bounds"]["ood"].__setitem__("lower", [3.0]), r"bounds\.ood.*needs lo < hi"),
        (lambda e: e["bounds"]["ood"].__setitem__("lower", [-1.0, 0.0]), r"bounds\.ood"),
        (lambda e: e["bounds"]["in_dist"].__setitem__("upper", [float("nan")]), r"finite"),
        (lambda e: e.__setitem__("n_ctrl", 2), r"n_ctrl=2"),
        (lambda e: e.__setitem__("expert", {"parameters": {}}), r"\.expert"),
        (lambda e: e.__setitem__("colour", "blue"), r"unknown key\(s\) colour"),
        (lambda e: e.__setitem__("format_version", 0), r"\.format_version"),
    ],
)
def test_bad_entries(edit, match):
    e = copy.deepcopy(_entry())
    edit(e)
    with pytest.raises(ManifestError, match=match) as info:
        parse_manifest(manifest_with({"pendulum/boxddp-T10-v0": e}), "/some/manifest.json")
    assert "/some/manifest.json" in str(info.value)
    assert "pendulum/boxddp-T10-v0" in str(info.value)


def test_bad_top_level(tmp_path):
    good = manifest_with({})
    with pytest.raises(ManifestError, match="format"):
        parse_manifest(good | {"format": "other"})
    with pytest.raises(ManifestError, match="newer than this reader supports"):
        parse_manifest(good | {"manifest_version": 2})
    with pytest.raises(ManifestError, match="unknown key"):
        parse_manifest(good | {"extra": 1})
    with pytest.raises(ManifestError, match="datasets"):
        parse_manifest(good | {"datasets": []})
    with pytest.raises(ManifestError, match="dataset id"):
        parse_manifest(manifest_with({"NoSlash": _entry()}))
    two = manifest_with({"a/x": _entry(), "b/y": _entry()})
    with pytest.raises(ManifestError, match="share the file name"):
        parse_manifest(two)
    p = tmp_path / "manifest.json"
    p.write_text("{not json")
    with pytest.raises(ManifestError, match=r"manifest\.json.*not valid JSON"):
        load_manifest(p)


def test_make_entry_and_write_manifest(tmp_path):
    path, entry = make_published_dataset(
        tmp_path, "reacher/boxddp-T10-v0", n_state=4, n_ctrl=2, goal=True
    )
    assert path.name == dataset_file_name("reacher/boxddp-T10-v0") == "reacher_boxddp-T10-v0.h5"
    assert entry["sha256"] == sha256_file(path) and entry["size"] == path.stat().st_size
    assert entry["splits"] == {"train": 20, "val": 5, "test": 5, "val_ood": 5, "test_ood": 5}
    assert entry["bounds"] == {
        "in_dist": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0]},
        "ood": {"lower": [-1.0, -1.0], "upper": [1.0, 1.0]},
    }
    assert entry["n_state"] == 4 and entry["n_ctrl"] == 2 and entry["horizon"] == 10
    out = write_manifest(
        tmp_path / "manifest.json", manifest_with({"reacher/boxddp-T10-v0": entry})
    )
    text = out.read_text()
    assert text.endswith("\n") and json.loads(text)["datasets"]["reacher/boxddp-T10-v0"] == entry
    assert load_manifest(out).get("reacher/boxddp-T10-v0").sha256 == entry["sha256"]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    with pytest.raises(ManifestError):
        write_manifest(tmp_path / "manifest.json", {"format": "nope"})
    assert load_manifest(out).ids() == ["reacher/boxddp-T10-v0"]  # untouched by the failed write
