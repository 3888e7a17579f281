"""The Hugging Face Hub remote: ``hf://<org>/<repo>@<commit>``, staging, cards and pins.

A published file is pinned twice: to a 40-hex commit of its Hub repo and to its sha256, both in
the manifest (a dataset entry's ``hub`` block ``{"repo", "path", "commit"}``; the zoo manifest's
entries the same). Through :mod:`huggingface_hub`:

* :func:`parse_remote` reads ``hf://<org>/<repo>@<commit>``; ``hf://datasets/<org>/<repo>@...``
  and ``hf://models/<org>/<repo>@...`` name the repo type (else: a dataset repo for datasets, a
  model repo for the zoo). Without ``@<commit>`` the manifest's pinned commit is used. A branch
  or tag as the revision is refused (:func:`check_commit`): a moving revision can serve other
  bytes without a word (LeRobot #4017).
* :func:`hub_fetch` downloads one file with ``hf_hub_download(revision=<commit>)`` into a staging
  folder beside its destination, checks size and sha256, and only then renames it into the
  project's cache (:func:`kcpo_gym.core.files.commit`); a mismatch leaves nothing in the cache. A
  dropped connection is resumed by the library (HTTP ``Range``); an interrupted call keeps its
  partial bytes in the staging folder, where the next call resumes.
* ``HF_HUB_OFFLINE=1`` (read at every call) or no network: :class:`HubUnavailableError`, which the
  registry turns into one line naming the id and the three ways to get it.
* ``HF_ENDPOINT`` is read at every call (the tests point it at a Hub on loopback).
* :func:`dataset_card` / :func:`model_card` write the ``README.md`` cards of the staged folders
  (YAML metadata that ``huggingface_hub``'s ``DatasetCard`` / ``ModelCard`` parse);
  :func:`pin_entries` writes a commit into manifest entries, :func:`check_pinned_files` checks the
  files at a commit through the Hub's revision API (``/api/<type>s/<repo>/revision/<commit>``).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kcpo_gym.core.files import commit as commit_file
from kcpo_gym.core.files import file_lock, sha256_file

from .errors import ChecksumError, DownloadError

__all__ = [
    "SCHEME",
    "DATASET_REPO",
    "ZOO_REPO",
    "HubLocation",
    "HubRemote",
    "HubUnavailableError",
    "is_hub_remote",
    "parse_remote",
    "check_commit",
    "offline",
    "endpoint",
    "hub_fetch",
    "pin_entries",
    "check_pinned_files",
    "yaml_card",
]

SCHEME = "hf://"
#: The Hub repos the manifests name for the published datasets (a dataset repo) and the zoo (a
#: model repo).
DATASET_REPO = "kcpo-gym/kcpo-gym-datasets"
ZOO_REPO = "kcpo-gym/kcpo-gym-zoo"
REPO_TYPES = ("dataset", "model")
LICENSE = "mit"

# whole-string grammars: always ``fullmatch`` (``$`` would also match before a final newline)
_COMMIT = re.compile(r"[0-9a-f]{40}")
_REPO = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*/[A-Za-z0-9][A-Za-z0-9._-]*")
_PATH = re.compile(r"(?!/)(?!.*\.\.)[A-Za-z0-9._/-]+")
_TYPE_PREFIX = {"datasets": "dataset", "models": "model"}


class HubUnavailableError(DownloadError):
    """The Hub cannot be reached: offline mode (``HF_HUB_OFFLINE=1``) or no network."""


@dataclass(frozen=True)
class HubLocation:
    """Where a published file lives on the Hub: ``repo`` (``org/name``), ``path`` inside it and
    the pinned ``commit`` (40 hex digits; ``None`` until a maintainer pins the upload)."""

    repo: str
    path: str
    commit: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"repo": self.repo, "path": self.path, "commit": self.commit}

    @classmethod
    def from_json(cls, value: Any, where: str) -> HubLocation:
        """Parse a manifest's ``hub`` block; ``ValueError`` naming ``where`` and the key."""
        if not isinstance(value, dict) or set(value) != {"repo", "path", "commit"}:
            raise ValueError(f"{where}: expected {{'repo': 'org/name', 'path': str, "
                             f"'commit': 40 hex digits or null}}, got {value!r}")
        repo, path, commit = value["repo"], value["path"], value["commit"]
        if not isinstance(repo, str) or not _REPO.fullmatch(repo):
            raise ValueError(f"{where}.repo: expected 'org/name', got {repo!r}")
        if not isinstance(path, str) or not _PATH.fullmatch(path):
            raise ValueError(f"{where}.path: expected a relative path inside the repo, got "
                             f"{path!r}")
        if commit is not None and (not isinstance(commit, str) or not _COMMIT.fullmatch(commit)):
            raise ValueError(f"{where}.commit: expected 40 lowercase hex digits or null, got "
                             f"{commit!r}")
        return cls(repo, path, commit)


@dataclass(frozen=True)
class HubRemote:
    """A parsed ``hf://`` remote: ``repo_type`` (``None``: by use), ``repo`` and ``revision``
    (``None``: the manifest's pinned commit)."""

    repo_type: str | None
    repo: str
    revision: str | None

    def applies_to(self, repo_type: str) -> bool:
        """Whether this remote can serve files of a ``repo_type`` repo."""
        return self.repo_type in (None, repo_type)


def is_hub_remote(remote: str | None) -> bool:
    """Whether ``remote`` is an ``hf://`` remote."""
    return isinstance(remote, str) and remote.strip().lower().startswith(SCHEME)


def parse_remote(remote: str) -> HubRemote:
    """``hf://[datasets/|models/]<org>/<repo>[@<commit>]`` -> :class:`HubRemote`. ``ValueError``
    naming ``remote`` for anything else, and for a branch or tag as the revision."""
    if not is_hub_remote(remote):
        raise ValueError(f"remote {remote!r}: not an hf:// remote")
    rest = remote.strip()[len(SCHEME):].strip("/")
    repo_type = None
    head = rest.split("/", 1)[0]
    if head in _TYPE_PREFIX and rest.count("/") >= 2:
        repo_type, rest = _TYPE_PREFIX[head], rest.split("/", 1)[1]
    repo, _, revision = rest.partition("@")
    if not _REPO.fullmatch(repo):
        raise ValueError(f"remote {remote!r}: expected hf://<org>/<repo>@<commit> (the Hub "
                         f"repo as org/name), got repo {repo!r}")
    if revision:
        check_commit(revision, f"remote {remote!r}")
    return HubRemote(repo_type, repo, revision or None)


def check_commit(value: Any, what: str = "commit") -> str:
    """``value`` when it is a 40-hex commit; else ``ValueError`` in one line (a branch or tag is
    refused: the published files are pinned to commits)."""
    if isinstance(value, str) and _COMMIT.fullmatch(value):
        return value
    if isinstance(value, str) and re.fullmatch(r"[0-9a-fA-F]{40}", value):
        raise ValueError(f"{what}: commit {value!r} must be lowercase hex")
    raise ValueError(f"{what}: {value!r} is not a 40-hex commit; a branch or tag can move and "
                     "serve other bytes, so published files are pinned to a commit "
                     "(hf://<org>/<repo>@<40-hex commit>)")


def offline() -> bool:
    """``HF_HUB_OFFLINE`` (read now) or the library's own offline setting."""
    value = os.environ.get("HF_HUB_OFFLINE", "").strip().upper()
    if value in ("1", "ON", "YES", "TRUE"):
        return True
    with contextlib.suppress(ImportError):
        from huggingface_hub import constants

        return bool(constants.HF_HUB_OFFLINE)
    return False


def endpoint() -> str | None:
    """``HF_ENDPOINT`` read now (``None``: the library's default, https://huggingface.co)."""
    value = os.environ.get("HF_ENDPOINT", "").strip().rstrip("/")
    return value or None


def _where(repo: str, repo_type: str, commit: str) -> str:
    prefix = "datasets/" if repo_type == "dataset" else ""
    return f"{SCHEME}{prefix}{repo}@{commit}"


def _good(path: Path, sha256: str, size: int | None) -> str | None:
    got = path.stat().st_size
    if size is not None and got != size:
        return f"size {got} bytes, expected {size}"
    digest = sha256_file(path)
    return None if digest == sha256 else f"sha256 {digest}, expected {sha256}"


def hub_fetch(repo: str, path: str, commit: str, dest: str | os.PathLike[str], *,
              sha256: str, size: int | None = None, repo_type: str = "dataset",
              force: bool = False, label: str | None = None) -> Path:
    """Download ``path`` of the Hub repo ``repo`` at ``commit`` to ``dest``, verified.

    An existing ``dest`` with the right size and sha256 is kept unless ``force``. Raises
    ``ValueError`` for a revision that is not a 40-hex commit, :class:`ChecksumError` when the
    bytes do not match (nothing left under ``dest`` nor in the staging folder),
    :class:`HubUnavailableError` offline or without network, :class:`DownloadError` when the
    Hub has no such repo, commit or file.
    """
    label = label or path
    check_commit(commit, label)
    if repo_type not in REPO_TYPES:
        raise ValueError(f"repo_type: expected one of {REPO_TYPES}, got {repo_type!r}")
    dest = Path(os.fspath(dest))
    dest.parent.mkdir(parents=True, exist_ok=True)
    where = _where(repo, repo_type, commit)
    with file_lock(dest):
        if dest.exists() and not force and _good(dest, sha256, size) is None:
            return dest
        if offline():
            raise HubUnavailableError(f"{label}: the Hub is offline (HF_HUB_OFFLINE=1), cannot "
                                      f"download {path} from {where}")
        stage = dest.with_name(f".hub-{dest.name}")
        got = _download(repo, path, commit, repo_type, stage, force, label, where)
        problem = _good(got, sha256, size)
        if problem is not None:
            shutil.rmtree(stage, ignore_errors=True)
            raise ChecksumError(f"{where}/{path}: downloaded file does not match the manifest "
                                f"({problem}); nothing was written to {dest}")
        commit_file(got, dest)
        shutil.rmtree(stage, ignore_errors=True)
        return dest


def _transport_errors() -> tuple[type[BaseException], ...]:
    """The HTTP client's connection errors (``httpx2`` under huggingface_hub 2.x)."""
    try:
        import httpx2 as httpx
    except ImportError:  # pragma: no cover - a huggingface_hub on httpx
        import httpx  # type: ignore[no-redef]
    return (httpx.TransportError,)


def _download(repo: str, path: str, commit: str, repo_type: str, stage: Path, force: bool,
              label: str, where: str) -> Path:
    """``hf_hub_download`` into ``stage``, its errors as ours (one line each)."""
    try:
        from huggingface_hub import hf_hub_download
        from huggingface_hub.errors import (
            EntryNotFoundError,
            HfHubHTTPError,
            LocalEntryNotFoundError,
            OfflineModeIsEnabled,
        )
    except ImportError:
        raise DownloadError(f"{label}: hf:// remotes need huggingface_hub "
                            "(pip install huggingface_hub)") from None
    from kcpo_gym import __version__

    try:
        got = hf_hub_download(repo, path, repo_type=repo_type, revision=commit,
                              local_dir=stage, endpoint=endpoint(), force_download=force,
                              library_name="kcpo-gym", library_version=__version__)
    except (OfflineModeIsEnabled, LocalEntryNotFoundError, *_transport_errors()) as exc:
        # the partial bytes stay in ``stage``: the next call resumes from them
        raise HubUnavailableError(f"{label}: cannot reach the Hub for {where} "
                                  f"({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
    except (HfHubHTTPError, EntryNotFoundError, OSError) as exc:
        shutil.rmtree(stage, ignore_errors=True)  # nothing to resume
        raise _refused(exc, repo, path, commit, repo_type, label, where) from None
    return Path(got)


def _refused(exc: BaseException, repo: str, path: str, commit: str, repo_type: str, label: str,
             where: str) -> DownloadError:
    """The one-line error of a request the Hub refused."""
    from huggingface_hub.errors import (
        EntryNotFoundError,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    if isinstance(exc, RevisionNotFoundError):
        return DownloadError(f"{label}: the Hub {repo_type} repo {repo} has no commit "
                             f"{commit} ({where})")
    if isinstance(exc, RepositoryNotFoundError):
        return DownloadError(f"{label}: no Hub {repo_type} repo {repo} (or it is private) "
                             f"({where})")
    if isinstance(exc, EntryNotFoundError):
        return DownloadError(f"{label}: no file {path} at {where}")
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return DownloadError(f"{label}: download of {path} from {where} failed: {first}")


def pin_entries(entries: Mapping[str, Mapping[str, Any]], commit: str,
                repo: str | None = None) -> tuple[dict[str, dict[str, Any]], str, list[str]]:
    """Entries (a manifest's ``{id: entry JSON}``) with ``commit`` written into the ``hub``
    block of each entry of ``repo`` (default: the one repo they name). Returns the new entries,
    the repo and the ids pinned. ``ValueError`` for a commit that is not 40-hex, no entry with a
    ``hub`` block, or several repos and no ``repo``."""
    check_commit(commit, "commit")
    repos = sorted({e["hub"]["repo"] for e in entries.values() if e.get("hub")})
    if not repos:
        raise ValueError("the manifest names no Hub repo (no entry has a 'hub' block)")
    if repo is None:
        if len(repos) > 1:
            raise ValueError(f"the manifest names several Hub repos ({', '.join(repos)}); "
                             "pass --repo")
        repo = repos[0]
    elif repo not in repos:
        raise ValueError(f"--repo {repo}: the manifest names {', '.join(repos)}")
    out = {k: dict(v) for k, v in entries.items()}
    pinned = []
    for key, entry in out.items():
        if entry.get("hub") and entry["hub"]["repo"] == repo:
            entry["hub"] = {**entry["hub"], "commit": commit}
            pinned.append(key)
    return out, repo, sorted(pinned)


def check_pinned_files(repo: str, commit: str, files: Mapping[str, tuple[str, int | None]], *,
                       repo_type: str = "dataset") -> None:
    """Check through the Hub's revision API that the repo at ``commit`` holds every
    ``{path: (sha256, size)}`` with that sha256 (the LFS metadata); ``ValueError`` listing what
    is missing or different, :class:`HubUnavailableError` offline or without network."""
    check_commit(commit, "commit")
    if offline():
        raise HubUnavailableError(f"the Hub is offline (HF_HUB_OFFLINE=1): cannot check "
                                  f"{_where(repo, repo_type, commit)}; pass --no-check")
    from huggingface_hub import HfApi
    from huggingface_hub.errors import HfHubHTTPError

    api = HfApi(endpoint=endpoint(), library_name="kcpo-gym")
    info_fn = api.dataset_info if repo_type == "dataset" else api.model_info
    try:
        info = info_fn(repo, revision=commit, files_metadata=True)
    except _transport_errors() as exc:
        raise HubUnavailableError(f"cannot reach the Hub for {_where(repo, repo_type, commit)} "
                                  f"({type(exc).__name__}); pass --no-check") from None
    except HfHubHTTPError as exc:
        raise ValueError(f"{_where(repo, repo_type, commit)}: "
                         f"{str(exc).strip().splitlines()[0]}") from None
    found = {s.rfilename: s for s in (info.siblings or [])}
    problems = []
    for path, (sha, size) in sorted(files.items()):
        sib = found.get(path)
        lfs = getattr(sib, "lfs", None) if sib is not None else None
        got = getattr(lfs, "sha256", None) if lfs is not None else None
        if sib is None:
            problems.append(f"{path}: missing")
        elif got != sha:
            problems.append(f"{path}: sha256 {got}, the manifest says {sha}")
        elif size is not None and getattr(lfs, "size", size) != size:
            problems.append(f"{path}: size {lfs.size}, the manifest says {size}")
    if problems:
        raise ValueError(f"{_where(repo, repo_type, commit)} does not hold the manifest's files: "
                         + "; ".join(problems))


def yaml_card(metadata: Mapping[str, Any], body: str) -> str:
    """A Hub card: ``---`` YAML metadata ``---`` then the markdown ``body``."""
    import yaml

    head = yaml.safe_dump(dict(metadata), sort_keys=False, allow_unicode=True, width=100)
    return f"---\n{head}---\n\n{body.strip()}\n"


def _copy_verified(src: Path, target: Path, sha256: str, size: int | None, what: str) -> None:
    """Copy ``src`` to ``target`` atomically, only when its bytes are the published ones."""
    from kcpo_gym.core.files import atomic_path

    problem = _good(src, sha256, size)
    if problem is not None:
        raise ChecksumError(f"{what}: {src} is not the published file ({problem})")
    with atomic_path(target) as tmp:
        shutil.copyfile(src, tmp)


def stage_datasets(out_dir: str | os.PathLike[str],
                   files: list[tuple[str, Any, Path, HubLocation]]) -> list[Path]:
    """Write the Hub dataset repo folder ``out_dir``: each ``(dataset_id, entry, source,
    location)``'s verified file at ``location.path`` and the dataset card ``README.md``. Returns
    the paths written. ``ValueError`` when the files name several repos."""
    from kcpo_gym.core.files import write_text

    out = Path(os.fspath(out_dir))
    repos = sorted({loc.repo for *_, loc in files})
    if len(repos) != 1:
        raise ValueError(f"staging: the files name {len(repos) or 'no'} Hub repos "
                         f"({', '.join(repos)}); stage one repo at a time")
    written = []
    for dataset_id, entry, source, loc in files:
        _copy_verified(source, out / loc.path, entry.sha256, entry.size, dataset_id)
        written.append(out / loc.path)
    written.append(write_text(out / "README.md", dataset_card(repos[0], files)))
    return written


def dataset_card(repo: str, files: list[tuple[str, Any, Path, HubLocation]]) -> str:
    """The dataset card (``README.md``) of a staged dataset repo: YAML metadata (license, tags,
    each dataset's env, generator parameters, sha256) and a body with the sha256 table and how
    to load."""
    rows = sum(sum(e.splits.values()) for _, e, *_ in files)
    size_cat = next(c for n, c in ((1e3, "n<1K"), (1e4, "1K<n<10K"), (1e5, "10K<n<100K"),
                                   (1e6, "100K<n<1M"), (float("inf"), "n>1M")) if rows < n)
    meta = {
        "license": LICENSE,
        "pretty_name": "kcpo-gym expert datasets",
        "tags": ["kcpo-gym", "robotics", "imitation-learning", "optimal-control",
                 "box-constraints", "offline-rl", "hdf5"],
        "task_categories": ["robotics"],
        "size_categories": [size_cat],
        "kcpo_gym": {
            "repo": repo,
            "datasets": {
                dataset_id: {
                    "path": loc.path, "sha256": e.sha256, "size": e.size,
                    "env_id": e.env_id, "horizon": e.horizon, "seed": e.seed,
                    **({} if e.plan_horizon is None else {"plan_horizon": e.plan_horizon}),
                    "splits": dict(e.splits),
                    "bounds": {k: b.to_json() for k, b in e.bounds.items()},
                    "generator": {"name": e.expert["name"],
                                  "parameters": dict(e.expert.get("parameters", {}))},
                } for dataset_id, e, _, loc in files
            },
        },
    }
    table = ["| id | env | T | samples | file | bytes | sha256 |", "|---|---|---|---|---|---|---|"]
    for dataset_id, e, _, loc in sorted(files, key=lambda f: f[0]):
        table.append(f"| `{dataset_id}` | {e.env_id} | {e.horizon} | {sum(e.splits.values())} "
                     f"| `{loc.path}` | {e.size} | `{e.sha256}` |")
    first = sorted(f[0] for f in files)[0]
    body = f"""
# kcpo-gym expert datasets

Expert datasets of [kcpo-gym](https://pypi.org/project/kcpo-gym/): box-constrained control
problems labelled with certified plans of the Box-DDP expert (and of the H-step MPC for the `mpc`
family). Each file is one HDF5 dataset with the splits `train`, `val`, `test`, `val_ood`,
`test_ood`; the generator's parameters of each id are in this card's metadata (`kcpo_gym`).

Every file is pinned twice in kcpo-gym's manifest: to a commit of this repo and to its sha256
(below). kcpo-gym refuses a branch or tag as the revision and checks the sha256 after every
download.

## Files

{chr(10).join(table)}

## How to load

```bash
pip install kcpo-gym
KCPO_GYM_REMOTE=hf://{repo}@<commit> kcpo-gym datasets download {first}
```

```python
import kcpo_gym.data as kd
ds = kd.load("{first}", remote="hf://{repo}@<commit>")
# or, offline: the expert regenerates it on this machine
ds = kd.load("{first}", generate=True)
```

`<commit>` is the 40-hex commit that kcpo-gym's manifest pins (`kcpo-gym datasets pin`); once
pinned, `kcpo_gym.data.load("{first}")` finds it without naming the remote. Without kcpo-gym:
`huggingface_hub.hf_hub_download("{repo}", "<path>", repo_type="dataset", revision="<commit>")`,
then compare the file's sha256 with the table.

License: MIT.
"""
    return yaml_card(meta, body)
