"""Test helpers for the data tests: synthetic datasets that satisfy the schema, and a local HTTP
server with faults. They live in tests/ (pytest puts it on ``sys.path``), not in the package::

    from data_support import synthetic_splits, synthetic_metadata, serve_directory
    write_dataset(path, synthetic_splits(n_state=3, n_ctrl=1, horizon=10), synthetic_metadata())
    with serve_directory(folder) as server:   # http://127.0.0.1:<port>
        download(dataset_id, remote=server.url)

The synthetic plans follow the horizon convention (``x[:, 0] == x_init``, T controls, T+1 states)
and respect their bounds, but they are not solutions of any control problem.
"""

from __future__ import annotations

import contextlib
import http.server
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kcpo_gym.data.schema import IN_DIST_SPLITS, SPLITS

__all__ = [
    "synthetic_splits",
    "synthetic_metadata",
    "make_published_dataset",
    "manifest_with",
    "ServerFaults",
    "serve_directory",
]


def synthetic_splits(
    n_state: int = 3,
    n_ctrl: int = 1,
    horizon: int = 10,
    *,
    counts: dict[str, int] | None = None,
    bounds: tuple[float, float] = (-2.0, 2.0),
    ood_bounds: tuple[float, float] = (-1.0, 1.0),
    goal: bool = False,
    seed: int = 0,
) -> dict[str, dict[str, np.ndarray]]:
    """Random, schema-valid splits (default counts 20/5/5/5/5). OOD splits reuse the initial states
    (and goals) of their in-dist twins, as the protocol does."""
    rng = np.random.default_rng(seed)
    counts = counts or {"train": 20, "val": 5, "test": 5, "val_ood": 5, "test_ood": 5}
    out: dict[str, dict[str, np.ndarray]] = {}
    for name in SPLITS:
        if name not in counts:
            continue
        n = counts[name]
        twin = name.replace("_ood", "")
        if name not in IN_DIST_SPLITS and twin in out and out[twin]["x_init"].shape[0] == n:
            x_init = out[twin]["x_init"].copy()
            g = out[twin].get("goal")
        else:
            x_init = rng.uniform(-1.0, 1.0, (n, n_state))
            g = rng.uniform(-2.0, 2.0, (n, n_state)) if goal else None
        lo_v, hi_v = bounds if name in IN_DIST_SPLITS else ood_bounds
        lo = np.full((n, n_ctrl), float(lo_v))
        hi = np.full((n, n_ctrl), float(hi_v))
        u = rng.uniform(lo[:, None, :], hi[:, None, :], (n, horizon, n_ctrl))
        u[:, 0, 0] = hi[:, 0]  # some controls sit at a bound
        x = np.empty((n, horizon + 1, n_state))
        x[:, 0] = x_init
        mix = rng.normal(size=(n_ctrl, n_state))
        for t in range(horizon):
            x[:, t + 1] = 0.99 * x[:, t] + 0.05 * (u[:, t] @ mix)
        ref = g[:, None, :] if g is not None else 0.0
        cost = 0.5 * ((x - ref) ** 2).sum(axis=(1, 2)) + 0.5e-3 * (u**2).sum(axis=(1, 2))
        split = {
            "x_init": x_init,
            "u_lower": lo,
            "u_upper": hi,
            "x": x,
            "u": u,
            "cost": cost,
            "converged": rng.random(n) < 0.95,
            "iterations": rng.integers(1, 50, n).astype(np.int64),
        }
        if g is not None:
            split["goal"] = g
        out[name] = split
    return out


def synthetic_metadata(
    dataset_id: str = "synthetic/random-plans-v0",
    env_id: str = "KCPO/Pendulum-v0",
    **extra: Any,
) -> dict[str, Any]:
    """Metadata for :func:`synthetic_splits`, with a fixed ``created`` (deterministic files)."""
    meta: dict[str, Any] = {
        "dataset_id": dataset_id,
        "env_id": env_id,
        "expert": {"name": "SyntheticExpert", "parameters": {"tol": 1e-3, "max_iter": 500}},
        "seed": 0,
        "created": "2026-01-01T00:00:00Z",
    }
    meta.update(extra)
    return meta


def make_published_dataset(
    directory: str | os.PathLike[str],
    dataset_id: str = "synthetic/random-plans-v0",
    *,
    published: bool = True,
    **synthetic: Any,
) -> tuple[Path, dict[str, Any]]:
    """Write a synthetic dataset file named as the manifest would name it into ``directory`` and
    return ``(path, manifest entry JSON)``; ``synthetic`` goes to :func:`synthetic_splits`."""
    from kcpo_gym.data.dataset import write_dataset
    from kcpo_gym.data.manifest import make_entry
    from kcpo_gym.data.schema import dataset_file_name

    path = Path(os.fspath(directory)) / dataset_file_name(dataset_id)
    write_dataset(path, synthetic_splits(**synthetic), synthetic_metadata(dataset_id))
    _, entry = make_entry(path, published=published)
    return path, entry


def manifest_with(entries: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Manifest JSON holding ``entries`` (``{dataset_id: entry JSON}``)."""
    from kcpo_gym.data.manifest import MANIFEST_FORMAT, MANIFEST_VERSION

    return {"format": MANIFEST_FORMAT, "manifest_version": MANIFEST_VERSION, "datasets": entries}


@dataclass
class ServerFaults:
    """Misbehaviour of :func:`serve_directory` (mutable while the server runs).

    ``range_support``: honour ``Range`` requests with 206 (else always 200 with the whole file).
    ``drop_after``: on the next ``drop_requests`` requests, close the connection after this many
    body bytes (the headers promise the full length). ``truncate_to``: serve only this many bytes,
    with an honest Content-Length. ``flip_byte``: serve the file with the byte at this offset
    inverted. ``status``: answer every request with this HTTP error status. The server records each
    request's path and Range header in ``requests``.
    """

    range_support: bool = True
    drop_after: int | None = None
    drop_requests: int = 1
    truncate_to: int | None = None
    flip_byte: int | None = None
    status: int | None = None
    requests: list[tuple[str, str | None]] = field(default_factory=list)


class _Server(http.server.ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    root: Path
    faults: ServerFaults


class _Handler(http.server.BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # silence
        pass

    def do_GET(self) -> None:  # noqa: N802 - http.server API
        faults = self.server.faults
        rng_header = self.headers.get("Range")
        faults.requests.append((self.path, rng_header))
        if faults.status is not None:
            self.send_error(faults.status)
            return
        name = os.path.basename(self.path.split("?", 1)[0])
        path = self.server.root / name
        if not name or not path.is_file():
            self.send_error(404)
            return
        data = bytearray(path.read_bytes())
        if faults.flip_byte is not None and faults.flip_byte < len(data):
            data[faults.flip_byte] ^= 0xFF
        if faults.truncate_to is not None:
            data = data[: faults.truncate_to]
        start = 0
        if rng_header and faults.range_support:
            spec = rng_header.strip().removeprefix("bytes=")
            first = spec.split("-", 1)[0]
            start = int(first) if first.isdigit() else 0
            if start >= len(data):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(data)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        body = bytes(data[start:])
        self.send_header("Content-Type", "application/octet-stream")
        self.send_header("Content-Length", str(len(body)))
        if faults.range_support:
            self.send_header("Accept-Ranges", "bytes")
        self.end_headers()
        if faults.drop_after is not None and faults.drop_requests > 0:
            faults.drop_requests -= 1
            self.wfile.write(body[: faults.drop_after])
            self.wfile.flush()
            self.close_connection = True
            with contextlib.suppress(OSError):
                self.connection.shutdown(2)
            return
        self.wfile.write(body)


@dataclass
class RunningServer:
    """A server started by :func:`serve_directory`: ``url`` (``http://127.0.0.1:<port>``),
    ``faults``."""

    url: str
    faults: ServerFaults


@contextlib.contextmanager
def serve_directory(
    root: str | os.PathLike[str], faults: ServerFaults | None = None
) -> Iterator[RunningServer]:
    """Serve the files of ``root`` on ``http://127.0.0.1:<free port>`` in a thread."""
    server = _Server(("127.0.0.1", 0), _Handler)
    server.root = Path(os.fspath(root))
    server.faults = faults or ServerFaults()
    thread = threading.Thread(
        target=server.serve_forever,
        kwargs={"poll_interval": 0.02},
        name="kcpo-gym-http",
        daemon=True,
    )
    thread.start()
    try:
        host, port = server.server_address[:2]
        yield RunningServer(url=f"http://{host}:{port}", faults=server.faults)
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)
