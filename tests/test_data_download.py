"""Real downloads from an HTTP server on 127.0.0.1: good, corrupt, truncated, dropped, no Range."""

from __future__ import annotations

import hashlib
import os
import shutil
import threading
from pathlib import Path

import pytest
from data_support import (
    ServerFaults,
    make_published_dataset,
    manifest_with,
    serve_directory,
)

from kcpo_gym.data import ChecksumError, DownloadError, download, open_dataset
from kcpo_gym.data import registry as reg
from kcpo_gym.data.download import fetch, part_path, remote_url
from kcpo_gym.data.manifest import write_manifest

SIZE = 300_000


@pytest.fixture
def blob(tmp_path):
    """A remote directory with one file of random bytes; returns (dir, name, sha256, size)."""
    remote = tmp_path / "remote"
    remote.mkdir()
    data = os.urandom(SIZE)
    (remote / "blob.h5").write_bytes(data)
    return remote, "blob.h5", hashlib.sha256(data).hexdigest(), len(data)


def _leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if not p.name.endswith(".lock"))


class _Watcher:
    """Polls the final path during a download; records every size seen there."""

    def __init__(self, path: Path):
        self.path, self.sizes, self._stop = path, set(), threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            try:
                self.sizes.add(self.path.stat().st_size)
            except FileNotFoundError:
                pass

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def test_good_file(blob, tmp_path):
    remote, name, sha, size = blob
    dest = tmp_path / "cache" / name
    with serve_directory(remote) as srv, _Watcher(dest) as w:
        out = fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, progress=False)
    assert out == dest and dest.read_bytes() == (remote / name).read_bytes()
    assert w.sizes <= {size}  # never a partial file under the final name
    assert _leftovers(dest.parent) == [name]
    assert srv.faults.requests == [(f"/{name}", None)]


def test_progress_bar_on(blob, tmp_path, capsys):
    remote, name, sha, size = blob
    with serve_directory(remote) as srv:
        fetch(f"{srv.url}/{name}", tmp_path / name, sha256=sha, size=size, progress=True)
    assert (tmp_path / name).stat().st_size == size


def test_existing_good_file_kept_unless_forced(blob, tmp_path):
    remote, name, sha, size = blob
    dest = tmp_path / name
    shutil.copy(remote / name, dest)
    with serve_directory(remote) as srv:
        fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, progress=False)
        assert srv.faults.requests == []
        fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, force=True, progress=False)
        assert len(srv.faults.requests) == 1


def test_flipped_byte(blob, tmp_path):
    remote, name, sha, size = blob
    dest = tmp_path / "cache" / name
    with serve_directory(remote, ServerFaults(flip_byte=1234)) as srv, _Watcher(dest) as w:
        with pytest.raises(ChecksumError, match="sha256") as info:
            fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, progress=False)
    assert str(dest) in str(info.value) and name in str(info.value)
    assert not dest.exists() and w.sizes == set()
    assert _leftovers(dest.parent) == []  # no .part either


def test_flipped_byte_replaces_nothing_existing(blob, tmp_path):
    """A stale cached file is not replaced by a corrupt download."""
    remote, name, sha, size = blob
    dest = tmp_path / name
    dest.write_bytes(b"old stale content")
    with serve_directory(remote, ServerFaults(flip_byte=10)) as srv:
        with pytest.raises(ChecksumError):
            fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, progress=False)
    assert dest.read_bytes() == b"old stale content"


def test_truncated_file(blob, tmp_path):
    remote, name, sha, size = blob
    dest = tmp_path / name
    with serve_directory(remote, ServerFaults(truncate_to=size // 3)) as srv:
        with pytest.raises(ChecksumError, match=f"size {size // 3} bytes, expected {size}"):
            fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, progress=False)
    assert not dest.exists() and _leftovers(tmp_path) == ["remote"]
    # with no size known, the sha256 catches it
    with serve_directory(remote, ServerFaults(truncate_to=size // 3)) as srv:
        with pytest.raises(ChecksumError, match="sha256"):
            fetch(f"{srv.url}/{name}", dest, sha256=sha, size=None, progress=False)
    assert not dest.exists()


def test_dropped_connection_resumes_with_range(blob, tmp_path):
    remote, name, sha, size = blob
    dest = tmp_path / name
    faults = ServerFaults(drop_after=100_000)
    with serve_directory(remote, faults) as srv, _Watcher(dest) as w:
        fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, progress=False)
    assert dest.read_bytes() == (remote / name).read_bytes()
    assert w.sizes <= {size}
    assert [r for _, r in faults.requests] == [None, "bytes=100000-"]
    assert _leftovers(tmp_path) == ["blob.h5", "remote"]


def test_dropped_connection_then_later_call_resumes(blob, tmp_path):
    remote, name, sha, size = blob
    dest = tmp_path / name
    faults = ServerFaults(drop_after=120_000)
    with serve_directory(remote, faults) as srv:
        with pytest.raises(DownloadError, match=r"1 attempt.*a later download resumes") as info:
            fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, retries=0, progress=False)
        assert str(part_path(dest)) in str(info.value)
        assert not dest.exists()
        assert part_path(dest).stat().st_size == 120_000
        fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, retries=0, progress=False)
    assert dest.read_bytes() == (remote / name).read_bytes()
    assert not part_path(dest).exists()
    assert [r for _, r in faults.requests] == [None, "bytes=120000-"]


def test_server_without_range_restarts(blob, tmp_path):
    remote, name, sha, size = blob
    dest = tmp_path / name
    faults = ServerFaults(range_support=False, drop_after=50_000)
    with serve_directory(remote, faults) as srv, _Watcher(dest) as w:
        fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, progress=False)
    assert dest.read_bytes() == (remote / name).read_bytes()
    assert w.sizes <= {size}
    assert [r for _, r in faults.requests] == [None, "bytes=50000-"]  # asked; got 200; restarted


def test_persistent_failure_gives_up(blob, tmp_path):
    remote, name, sha, size = blob
    dest = tmp_path / name
    faults = ServerFaults(drop_after=10_000, drop_requests=100)
    with serve_directory(remote, faults) as srv:
        with pytest.raises(DownloadError, match="after 3 attempt"):
            fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, retries=2, progress=False)
    assert len(faults.requests) == 3 and not dest.exists()


def test_stale_part_file_from_another_version(blob, tmp_path):
    """A leftover .part with wrong bytes: resumed, mismatch, one clean restart, success."""
    remote, name, sha, size = blob
    dest = tmp_path / name
    part_path(dest).write_bytes(b"\0" * 500)
    with serve_directory(remote) as srv:
        fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, progress=False)
    assert dest.read_bytes() == (remote / name).read_bytes()
    assert [r for _, r in srv.faults.requests] == ["bytes=500-", None]
    part_path(dest).write_bytes(b"\0" * (size + 10))  # longer than the file: discarded
    with serve_directory(remote) as srv:
        fetch(f"{srv.url}/{name}", dest, sha256=sha, size=size, force=True, progress=False)
    assert [r for _, r in srv.faults.requests] == [None]
    assert not part_path(dest).exists()


def test_http_errors(blob, tmp_path):
    remote, name, sha, size = blob
    with serve_directory(remote) as srv:
        with pytest.raises(DownloadError, match="HTTP 404"):
            fetch(f"{srv.url}/missing.h5", tmp_path / "m.h5", sha256=sha, progress=False)
        assert len(srv.faults.requests) == 1  # not retried
    with serve_directory(remote, ServerFaults(status=503)) as srv:
        with pytest.raises(DownloadError, match="503"):
            fetch(f"{srv.url}/{name}", tmp_path / name, sha256=sha, retries=1, progress=False)
        assert len(srv.faults.requests) == 2
    assert _leftovers(tmp_path) == ["remote"]


def test_connection_refused(blob, tmp_path):
    with serve_directory(blob[0]) as srv:
        url = srv.url
    with pytest.raises(DownloadError, match="cannot connect|no response"):
        fetch(f"{url}/x.h5", tmp_path / "x.h5", sha256="0" * 64, retries=1, progress=False)


def test_file_remote(blob, tmp_path):
    remote, name, sha, size = blob
    dest = tmp_path / "c" / name
    url = remote_url(remote.as_uri(), name)
    assert url.startswith("file://")
    fetch(url, dest, sha256=sha, size=size, progress=False)
    assert dest.read_bytes() == (remote / name).read_bytes()
    # a local directory path works as a remote too
    assert remote_url(str(remote), name) == url
    # corrupt remote copy
    bad = tmp_path / "badremote"
    bad.mkdir()
    data = bytearray((remote / name).read_bytes())
    data[7] ^= 1
    (bad / name).write_bytes(bytes(data))
    dest2 = tmp_path / "d" / name
    with pytest.raises(ChecksumError):
        fetch(remote_url(bad.as_uri(), name), dest2, sha256=sha, size=size, progress=False)
    assert not dest2.exists() and _leftovers(dest2.parent) == []
    with pytest.raises(DownloadError, match="does not exist"):
        fetch(remote_url(remote.as_uri(), "nope.h5"), dest2, sha256=sha, progress=False)


def test_bad_urls(tmp_path):
    with pytest.raises(ValueError, match="unsupported scheme"):
        remote_url("ftp://example.org/x", "a.h5")
    with pytest.raises(ValueError, match="unsupported scheme"):
        fetch("ftp://example.org/a.h5", tmp_path / "a.h5", sha256="0" * 64)
    with pytest.raises(ValueError, match="remote"):
        remote_url("  ", "a.h5")


# --------------------------------------------------------------------------------------------------
# through the registry: kcpo_gym.data.download(id)


@pytest.fixture
def published(tmp_path, monkeypatch):
    """A shipped manifest (no files shipped) and a remote directory holding the dataset file."""
    remote = tmp_path / "remote"
    remote.mkdir()
    path, entry = make_published_dataset(remote, "pendulum/boxddp-T10-v0")
    shipped = tmp_path / "shipped"
    write_manifest(shipped / "manifest.json", manifest_with({"pendulum/boxddp-T10-v0": entry}))
    monkeypatch.setattr(reg, "shipped_dirs", lambda: [shipped])
    monkeypatch.setenv("KCPO_GYM_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("KCPO_GYM_REMOTE", raising=False)
    return remote, path, entry


def test_download_by_id_over_http(published, tmp_path):
    remote, path, entry = published
    with serve_directory(remote, ServerFaults(drop_after=5000)) as srv:
        out = download("pendulum/boxddp-T10-v0", remote=srv.url + "/", progress=False)
    assert out == tmp_path / "home" / "datasets" / entry["file"]
    assert out.read_bytes() == path.read_bytes()
    assert open_dataset(out).dataset_id == "pendulum/boxddp-T10-v0"
    assert [r for _, r in srv.faults.requests] == [None, "bytes=5000-"]


def test_download_by_id_checksum_error(published, tmp_path):
    remote, path, entry = published
    with serve_directory(remote, ServerFaults(flip_byte=entry["size"] // 2)) as srv:
        with pytest.raises(ChecksumError):
            download("pendulum/boxddp-T10-v0", remote=srv.url, progress=False)
    cache = tmp_path / "home" / "datasets"
    assert not (cache / entry["file"]).exists()
    assert _leftovers(cache) == []


def test_download_needs_remote_and_checksum(published, monkeypatch, tmp_path):
    with pytest.raises(ValueError, match="KCPO_GYM_REMOTE"):
        download("pendulum/boxddp-T10-v0")
    with pytest.raises(ValueError, match="known ids: pendulum/boxddp-T10-v0"):
        download("cartpole-swingup/boxddp-T10-v0", remote="file:///nowhere")
    remote, path, entry = published
    unpublished = dict(entry, sha256=None, size=None)
    shipped = tmp_path / "shipped"
    write_manifest(
        shipped / "manifest.json", manifest_with({"pendulum/boxddp-T10-v0": unpublished})
    )
    with pytest.raises(ValueError, match="not published"):
        download("pendulum/boxddp-T10-v0", remote=remote.as_uri())
