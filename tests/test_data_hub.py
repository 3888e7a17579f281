"""The hf:// remote against a Hub on loopback (tests/hub_server.py): a pinned commit, an unknown
commit, a tampered file, a dropped connection, offline mode, a branch refused, staging, cards and
pinning. Nothing here contacts an address but 127.0.0.1 (the guard of ``point_at``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from hub_server import DATASET_REPO, DATASETS_FIXTURE, LoopbackHub, point_at

import kcpo_gym.data as kd
from kcpo_gym.core.files import sha256_file
from kcpo_gym.data import cli as data_cli
from kcpo_gym.data import hub
from kcpo_gym.data import registry as reg

ID = "pendulum/boxddp-T20-v0"
ENTRY = reg.get_entry(ID)
PATH = ENTRY.hub.path  # boxddp/pendulum_boxddp-T20-v0.h5


@pytest.fixture
def loopback(monkeypatch, tmp_path):
    """The loopback Hub serving the staged T=20 sets; an empty cache; no $KCPO_GYM_REMOTE."""
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    with LoopbackHub({("dataset", DATASET_REPO): DATASETS_FIXTURE}, lifetime=120) as server:
        server.refused = point_at(monkeypatch, server)
        server.remote = f"hf://{DATASET_REPO}@{server.commit('dataset', DATASET_REPO)}"
        yield server
    assert server.refused == []


def _cache_names(tmp_path: Path) -> list[str]:
    d = tmp_path / "home" / "datasets"
    return sorted(p.name for p in d.iterdir() if not p.name.endswith(".lock")) if d.exists() else []


def test_the_fixture_is_the_published_bytes():
    """Every published id that does not ship is in the staged Hub folder with its sha256."""
    unshipped = sorted(set(kd.list_datasets()) - set(kd.shipped_datasets()))
    # the T=20 sets, the dense mpc sets, the box-randomized ones and the mpc families' OOD
    # curves
    assert unshipped and all("-T20-" in i or "/mpc-" in i and i.endswith(("-v1", "-boxes-v0"))
                             or "/oodcurve-H" in i for i in unshipped)
    assert sum("-T20-" in i for i in unshipped) == 5
    assert sum(i.endswith("-boxes-v0") for i in unshipped) == 4
    for dataset_id in unshipped:
        e = reg.get_entry(dataset_id)
        assert e.hub.repo == DATASET_REPO and e.hub.commit is None  # not uploaded yet
        assert sha256_file(DATASETS_FIXTURE / e.hub.path) == e.sha256


def test_download_at_a_pinned_commit(loopback, tmp_path):
    ds = kd.load(ID, remote=loopback.remote)
    assert ds.source == "remote" and ds.path == tmp_path / "home" / "datasets" / ENTRY.file
    assert sha256_file(ds.path) == ENTRY.sha256
    commit = loopback.commit("dataset", DATASET_REPO)
    assert ("HEAD", f"/datasets/{DATASET_REPO}/resolve/{commit}/{PATH}", None) in loopback.requests
    assert _cache_names(tmp_path) == [ENTRY.file]  # the staging folder is gone
    n = len(loopback.requests)
    assert kd.load(ID, remote=loopback.remote).path == ds.path and len(loopback.requests) == n


def test_hf_remote_from_the_environment_and_the_cli(loopback, monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("KCPO_GYM_REMOTE", loopback.remote)
    assert data_cli.main(["datasets", "download", ID, "--no-progress"]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "home" / "datasets" / ENTRY.file)


def test_an_unknown_commit(loopback, tmp_path):
    with pytest.raises(kd.DownloadError, match=f"has no commit {'0' * 40}"):
        kd.download(ID, remote=f"hf://{DATASET_REPO}@{'0' * 40}")
    assert _cache_names(tmp_path) == []
    with pytest.raises(kd.DownloadError, match="no Hub dataset repo someone/else"):
        kd.download(ID, remote=f"hf://someone/else@{'0' * 40}")


def test_a_tampered_file_leaves_nothing_in_the_cache(loopback, tmp_path):
    loopback.faults.tamper.add(PATH)
    with pytest.raises(kd.ChecksumError, match="does not match the manifest.*nothing was written"):
        kd.load(ID, remote=loopback.remote)
    assert _cache_names(tmp_path) == []
    loopback.faults.tamper.clear()
    assert kd.load(ID, remote=loopback.remote).source == "remote"


def test_a_dropped_connection_is_retried(loopback):
    loopback.faults.drop_after[PATH] = 100_000
    ds = kd.load(ID, remote=loopback.remote)
    assert sha256_file(ds.path) == ENTRY.sha256 and PATH in loopback.faults.dropped
    blob_gets = [r for r in loopback.requests if r[0] == "GET" and r[1].startswith("/blobs/")]
    assert len(blob_gets) == 2  # the dropped transfer, then the retry


def test_offline_with_and_without_a_cached_copy(loopback, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(kd.DatasetNotFoundError) as info:
        kd.load(ID, remote=loopback.remote)
    msg = str(info.value)
    assert "\n" not in msg and ID in msg and "HF_HUB_OFFLINE" in msg
    assert "from the Hub" in msg and "--remote" in msg and "generate=True" in msg
    assert loopback.requests == []
    monkeypatch.delenv("HF_HUB_OFFLINE")
    kd.load(ID, remote=loopback.remote)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    n = len(loopback.requests)
    assert kd.load(ID, remote=loopback.remote).source == "cache" and len(loopback.requests) == n


def test_no_network_is_the_same_one_line(loopback, monkeypatch):
    loopback.stop()  # nothing listens on the port any more
    with pytest.raises(kd.DatasetNotFoundError, match="cannot reach the Hub.*generate=True"):
        kd.load(ID, remote=loopback.remote)


@pytest.mark.parametrize("revision", ["main", "v0", "6e20e31a"])
def test_a_branch_or_tag_is_refused(loopback, revision, capsys):
    with pytest.raises(ValueError, match=f"'{revision}' is not a 40-hex commit"):
        kd.load(ID, remote=f"hf://{DATASET_REPO}@{revision}")
    assert data_cli.main(["datasets", "download", ID, "--remote",
                          f"hf://{DATASET_REPO}@{revision}"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert loopback.requests == []  # refused before asking: the Hub would have served `main`
    with pytest.raises(ValueError, match="no commit"):  # no revision and none pinned
        kd.download(ID, remote=f"hf://{DATASET_REPO}")


def test_remote_parsing():
    r = hub.parse_remote(f"hf://datasets/org/name@{'a' * 40}")
    assert (r.repo_type, r.repo, r.revision) == ("dataset", "org/name", "a" * 40)
    assert hub.parse_remote("hf://org/name").revision is None
    with pytest.raises(ValueError, match="remote 'hf://nope'"):
        hub.parse_remote("hf://nope")
    with pytest.raises(ValueError, match="a model repo"):
        kd.download(ID, remote=f"hf://models/org/name@{'a' * 40}")


@pytest.mark.parametrize("commit", ["a" * 40 + "\n", "a" * 41, "\n" + "a" * 40, "a" * 39])
def test_a_commit_with_a_trailing_newline_or_41_digits_is_refused(commit):
    with pytest.raises(ValueError, match="is not a 40-hex commit"):
        hub.check_commit(commit)
    with pytest.raises(ValueError, match="commit: expected 40 lowercase hex"):
        hub.HubLocation.from_json({"repo": "org/name", "path": "a.h5", "commit": commit}, "hub")
    assert hub.check_commit("a" * 40) == "a" * 40


@pytest.mark.parametrize("key, bad", [("repo", "org/name\n"), ("path", "boxddp/a.h5\n")])
def test_a_hub_repo_or_path_with_a_trailing_newline_is_refused(key, bad):
    block = {"repo": "org/name", "path": "boxddp/a.h5", "commit": None, key: bad}
    with pytest.raises(ValueError, match=f"hub.{key}: expected"):
        hub.HubLocation.from_json(block, "hub")
    with pytest.raises(ValueError, match="expected hf://"):
        hub.parse_remote(f"hf://org/name\n@{'a' * 40}")


def _manifest_copy(tmp_path: Path) -> Path:
    path = tmp_path / "manifest.json"
    shutil.copyfile(reg.manifest_path(), path)
    return path


def test_pin_checks_the_commit_and_then_the_hub_is_the_default(loopback, tmp_path, capsys):
    manifest = _manifest_copy(tmp_path)
    commit = loopback.commit("dataset", DATASET_REPO)
    # a branch, short hex: one line, exit 2, nothing written
    for bad in ("main", commit[:12]):
        assert data_cli.main(["datasets", "pin", bad, "--manifest", str(manifest)]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    # the loopback repo holds only the T=20 sets: the revision API shows the shipped ones missing
    assert data_cli.main(["datasets", "pin", commit, "--manifest", str(manifest)]) == 2
    err = capsys.readouterr().err
    assert "boxddp/pendulum_boxddp-T10-v0.h5: missing" in err
    assert manifest.read_bytes() == reg.manifest_path().read_bytes()
    assert data_cli.main(["datasets", "pin", commit, "--manifest", str(manifest),
                          "--no-check"]) == 0
    pinned = json.loads(manifest.read_text())["datasets"]
    assert {e["hub"]["commit"] for e in pinned.values()} == {commit}
    # pinned: the Hub is the default remote, no remote named
    ds = kd.load(ID, manifest=manifest)
    assert ds.source == "remote" and sha256_file(ds.path) == ENTRY.sha256


def test_check_pinned_files_through_the_revision_api(loopback):
    commit = loopback.commit("dataset", DATASET_REPO)
    hub.check_pinned_files(DATASET_REPO, commit, {PATH: (ENTRY.sha256, ENTRY.size)})
    with pytest.raises(ValueError, match="sha256"):
        hub.check_pinned_files(DATASET_REPO, commit, {PATH: ("0" * 64, ENTRY.size)})
    assert ("GET", f"/api/datasets/{DATASET_REPO}/revision/{commit}", None) in loopback.requests


def test_stage_writes_the_files_and_a_card_that_parses(tmp_path, monkeypatch, capsys):
    from huggingface_hub import DatasetCard

    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    out = tmp_path / "staged"
    shipped = "pendulum/boxddp-T10-v0"
    assert data_cli.main(["datasets", "stage", str(out), "--ids", shipped, ID, "--remote",
                          DATASETS_FIXTURE.parent.as_uri() + "/nowhere"]) != 0  # T=20 missing
    capsys.readouterr()
    monkeypatch.setenv("KCPO_GYM_REMOTE", (DATASETS_FIXTURE / "boxddp").as_uri())
    assert data_cli.main(["datasets", "stage", str(out), "--ids", shipped, ID]) == 0
    for dataset_id in (shipped, ID):
        e = reg.get_entry(dataset_id)
        assert sha256_file(out / e.hub.path) == e.sha256
    card = DatasetCard.load(out / "README.md")
    assert card.data.license == "mit" and "kcpo-gym" in card.data.tags
    meta = card.data.kcpo_gym["datasets"][ID]
    assert meta["sha256"] == ENTRY.sha256 and meta["env_id"] == "KCPO/Pendulum-v0"
    assert meta["generator"]["parameters"]["tol"] == ENTRY.expert["parameters"]["tol"]
    assert f"`{ENTRY.sha256}`" in card.text and "hf://kcpo-gym/kcpo-gym-datasets@" in card.text
    # the committed fixture is what `stage` writes for the published sets that do not ship
    assert DatasetCard.load(DATASETS_FIXTURE / "README.md").data.kcpo_gym["datasets"].keys() == \
        set(kd.list_datasets()) - set(kd.shipped_datasets())


def test_a_bad_hub_block_is_a_manifest_error(tmp_path):
    data = json.loads(reg.manifest_path().read_text())
    data["datasets"][ID]["hub"]["commit"] = "main"
    with pytest.raises(kd.ManifestError, match=r"hub.commit: expected 40 lowercase hex"):
        kd.manifest.parse_manifest(data)
