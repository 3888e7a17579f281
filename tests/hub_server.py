"""A Hugging Face Hub on loopback: a real HTTP server on 127.0.0.1 that serves staged folders the
way the Hub does, for ``huggingface_hub`` pointed at it through ``HF_ENDPOINT``.

What it speaks (the URL patterns and headers of ``huggingface_hub``'s ``hf_hub_url``,
``get_hf_file_metadata``, ``http_get`` and ``HfApi.dataset_info``/``model_info``):

* ``HEAD``/``GET /[datasets/]<org>/<repo>/resolve/<revision>/<path>``: ``X-Repo-Commit``; a
  binary file (LFS on the Hub) answers ``302`` to ``/blobs/<sha256>`` with ``X-Linked-Etag``
  (its sha256) and ``X-Linked-Size``; a text file answers ``200`` with ``ETag`` (its git blob
  sha1) and ``Content-Length``. ``GET /blobs/<sha256>`` serves the bytes with ``Range`` support
  (``206``).
* ``GET /api/<type>s/<org>/<repo>/revision/<revision>``: ``{"id", "sha", "siblings": [...]}``
  with each file's ``lfs`` ``sha256``/``size`` (the revision API).
* 404s with the ``X-Error-Code`` the library maps to its errors: ``RepoNotFound``,
  ``RevisionNotFound``, ``EntryNotFound``.

A repo's commit is a hash of its files (as a git commit names its tree); ``main`` resolves to
it, so a branch name is served here and only the client refuses it. :class:`Faults` drops a
connection after some bytes (once per path) or serves tampered bytes under the published
sha256. Every request is recorded. The server runs in a daemon thread, stops when its ``with``
block ends and stops itself after ``lifetime`` seconds.
"""

from __future__ import annotations

import hashlib
import http.server
import json
import re
import threading
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

TEXT_SUFFIXES = (".md", ".json", ".txt", ".gitattributes")


def repo_commit(folder: Path) -> str:
    """A 40-hex commit id of a folder's files (names and sha256), stable across runs."""
    h = hashlib.sha1()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        h.update(path.relative_to(folder).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(path.read_bytes()).digest())
    return h.hexdigest()


def _git_blob_sha1(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


@dataclass
class Faults:
    """What goes wrong: ``drop_after[path] = n`` closes the connection after n body bytes, once
    per path; ``tamper`` holds paths whose served bytes differ from the staged file (one byte
    flipped) while the headers still announce the staged file's sha256 and size."""

    drop_after: dict[str, int] = field(default_factory=dict)
    tamper: set[str] = field(default_factory=set)
    dropped: set[str] = field(default_factory=set)


@dataclass
class _Repo:
    repo_type: str
    repo_id: str
    folder: Path
    commit: str
    files: dict[str, bytes]


class LoopbackHub:
    """``with LoopbackHub({("dataset", "org/name"): folder}) as hub:`` then set
    ``HF_ENDPOINT=hub.url``; ``hub.commit("dataset", "org/name")`` is the repo's commit."""

    def __init__(self, repos: dict[tuple[str, str], Path], lifetime: float = 300.0):
        self.repos: dict[tuple[str, str], _Repo] = {}
        for (repo_type, repo_id), folder in repos.items():
            folder = Path(folder)
            files = {p.relative_to(folder).as_posix(): p.read_bytes()
                     for p in sorted(folder.rglob("*")) if p.is_file()}
            self.repos[(repo_type, repo_id)] = _Repo(repo_type, repo_id, folder,
                                                     repo_commit(folder), files)
        self.blobs = {hashlib.sha256(b).hexdigest(): (r, p) for r in self.repos.values()
                      for p, b in r.files.items()}
        self.faults = Faults()
        self.requests: list[tuple[str, str, str | None]] = []  # (method, path, Range)
        self.lifetime = lifetime
        self._server: http.server.ThreadingHTTPServer | None = None
        self._threads: list[threading.Thread] = []

    def commit(self, repo_type: str, repo_id: str) -> str:
        return self.repos[(repo_type, repo_id)].commit

    @property
    def url(self) -> str:
        assert self._server is not None, "the server is not running"
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}"

    def __enter__(self) -> LoopbackHub:
        hub = self

        class Handler(_Handler):
            pass

        Handler.hub = hub
        self._server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        serve = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05},
                                 daemon=True)
        serve.start()
        timer = threading.Timer(self.lifetime, self.stop)
        timer.daemon = True
        timer.start()
        self._threads = [serve]
        self._timer = timer
        return self

    def stop(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.shutdown()
            server.server_close()

    def __exit__(self, *exc: Any) -> None:
        self._timer.cancel()
        self.stop()
        for t in self._threads:
            t.join(timeout=5)


_RESOLVE = re.compile(r"^/(?:(?P<kind>datasets)/)?(?P<repo>[^/]+/[^/]+)/resolve/(?P<rev>[^/]+)/"
                      r"(?P<path>.+)$")
_API = re.compile(r"^/api/(?P<kind>datasets|models)/(?P<repo>[^/]+/[^/]+)/revision/(?P<rev>[^/]+)$")
_BLOB = re.compile(r"^/blobs/(?P<sha>[0-9a-f]{64})$")


class _Handler(http.server.BaseHTTPRequestHandler):
    hub: LoopbackHub
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # silence
        pass

    def do_HEAD(self) -> None:  # noqa: N802 - http.server API
        self._dispatch(body=False)

    def do_GET(self) -> None:  # noqa: N802 - http.server API
        self._dispatch(body=True)

    # -- replies -----------------------------------------------------------------------------
    def _reply(self, status: int, headers: dict[str, str], data: bytes = b"",
               body: bool = True) -> None:
        self.send_response(status)
        for k, v in headers.items():
            self.send_header(k, v)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        if body and data:
            self.wfile.write(data)

    def _error(self, code: str, message: str, body: bool, commit: str | None = None) -> None:
        headers = {"X-Error-Code": code, "X-Error-Message": message,
                   "Content-Type": "application/json"}
        if commit:
            headers["X-Repo-Commit"] = commit
        self._reply(404, headers, json.dumps({"error": message}).encode(), body)

    def _repo(self, kind: str | None, repo_id: str, rev: str, body: bool) -> _Repo | None:
        repo_type = "dataset" if kind == "datasets" else "model"
        repo = self.hub.repos.get((repo_type, repo_id))
        if repo is None:
            self._error("RepoNotFound", f"Repository Not Found for {repo_type} {repo_id}", body)
            return None
        if urllib.parse.unquote(rev) not in (repo.commit, "main"):
            self._error("RevisionNotFound", f"Invalid rev id: {rev}", body)
            return None
        return repo

    # -- routes ------------------------------------------------------------------------------
    def _dispatch(self, body: bool) -> None:
        path = urllib.parse.urlsplit(self.path).path
        self.hub.requests.append((self.command, path, self.headers.get("Range")))
        if m := _RESOLVE.match(path):
            return self._resolve(m, body)
        if m := _API.match(path):
            return self._revision_api(m, body)
        if m := _BLOB.match(path):
            return self._blob(m["sha"], body)
        self._error("EntryNotFound", f"no route {path}", body)

    def _resolve(self, m: re.Match, body: bool) -> None:
        repo = self._repo(m["kind"], m["repo"], m["rev"], body)
        if repo is None:
            return
        name = urllib.parse.unquote(m["path"])
        data = repo.files.get(name)
        if data is None:
            return self._error("EntryNotFound", f"Entry not found: {name}", body, repo.commit)
        headers = {"X-Repo-Commit": repo.commit}
        if name.endswith(TEXT_SUFFIXES):
            headers["ETag"] = f'"{_git_blob_sha1(data)}"'
            return self._reply(200, headers, data, body)
        sha = hashlib.sha256(data).hexdigest()
        headers.update({"X-Linked-Etag": f'"{sha}"', "X-Linked-Size": str(len(data)),
                        "ETag": f'"{_git_blob_sha1(data)}"', "Location": f"/blobs/{sha}"})
        self._reply(302, headers, b"", body)

    def _revision_api(self, m: re.Match, body: bool) -> None:
        repo = self._repo(m["kind"], m["repo"], m["rev"], body)
        if repo is None:
            return
        siblings = []
        for name, data in sorted(repo.files.items()):
            sib: dict[str, Any] = {"rfilename": name, "size": len(data),
                                   "blobId": _git_blob_sha1(data)}
            if not name.endswith(TEXT_SUFFIXES):
                sib["lfs"] = {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data),
                              "pointerSize": 134}
            siblings.append(sib)
        doc = {"id": repo.repo_id, "sha": repo.commit, "private": False, "siblings": siblings}
        self._reply(200, {"Content-Type": "application/json"}, json.dumps(doc).encode(), body)

    def _blob(self, sha: str, body: bool) -> None:
        found = self.hub.blobs.get(sha)
        if found is None:
            return self._error("EntryNotFound", f"no blob {sha}", body)
        repo, name = found
        data = repo.files[name]
        faults = self.hub.faults
        if name in faults.tamper:
            data = data[:-1] + bytes([data[-1] ^ 0xFF])
        start = 0
        rng = self.headers.get("Range")
        status = 200
        headers = {"Content-Type": "application/octet-stream", "Accept-Ranges": "bytes"}
        if rng and (mr := re.match(r"^bytes=(\d+)-$", rng.strip())):
            start = int(mr.group(1))
            if start >= len(data):
                return self._reply(416, {"Content-Range": f"bytes */{len(data)}"}, b"", body)
            status = 206
            headers["Content-Range"] = f"bytes {start}-{len(data) - 1}/{len(data)}"
        part = data[start:]
        drop = faults.drop_after.get(name)
        if not body or drop is None or name in faults.dropped:
            return self._reply(status, headers, part, body)
        faults.dropped.add(name)  # once: the retry gets the rest
        self.send_response(status)
        for k, v in headers.items():
            self.send_header(k, v)
        self.send_header("Content-Length", str(len(part)))
        self.end_headers()
        self.wfile.write(part[:drop])
        self.wfile.flush()
        self.close_connection = True
        self.connection.shutdown(2)


#: The staged Hub dataset repo of the published sets that do not ship (the T=20 sets), written by
#: ``kcpo-gym datasets stage``: their published bytes (regenerating them on another CPU does not
#: reproduce the manifest's sha256 bit for bit), served by :class:`LoopbackHub` in the tests.
DATASET_REPO = "kcpo-gym/kcpo-gym-datasets"
DATASETS_FIXTURE = Path(__file__).resolve().parent / "hub" / "datasets" / "kcpo-gym" / \
    "kcpo-gym-datasets"


class ForeignAddressError(OSError):
    """A test tried to reach an address other than the loopback Hub."""


def point_at(monkeypatch: Any, hub: LoopbackHub) -> list[Any]:
    """Point ``huggingface_hub`` at ``hub`` for one test (``HF_ENDPOINT``, read at every call by
    :mod:`kcpo_gym.data.hub`; telemetry off, so the library asks for nothing else) and refuse any
    connection to an address other than 127.0.0.1. Returns the list of refused addresses."""
    import socket

    from huggingface_hub import constants

    monkeypatch.setenv("HF_ENDPOINT", hub.url)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr(constants, "HF_HUB_DISABLE_TELEMETRY", True)
    monkeypatch.setattr(constants, "HF_HUB_DISABLE_XET", True)
    refused: list[Any] = []
    connect = socket.socket.connect

    def guarded(sock: socket.socket, address: Any) -> Any:
        host = address[0] if isinstance(address, tuple) else address
        if sock.family in (socket.AF_INET, socket.AF_INET6) and host not in ("127.0.0.1",):
            refused.append(address)
            raise ForeignAddressError(f"test contacted {address!r}: only the loopback Hub")
        return connect(sock, address)

    monkeypatch.setattr(socket.socket, "connect", guarded)
    return refused
