"""The dataset manifest (``datasets/manifest.json``): which dataset ids exist, how to verify them.

Format (``manifest_version`` 1)::

    {
      "format": "kcpo-gym-manifest",
      "manifest_version": 1,
      "datasets": {
        "pendulum/boxddp-T10-v0": {
          "file": "pendulum_boxddp-T10-v0.h5",  # plain file name (datasets/, cache, remote)
          "size": 123456,                       # bytes, or null when not published
          "sha256": "<64 hex digits>",          # or null when not published (size null too)
          "format_version": 1,
          "env_id": "KCPO/Pendulum-v0",
          "horizon": 10,
          "seed": 0,
          "n_state": 3,                              # optional
          "n_ctrl": 1,                               # optional
          "plan_horizon": 40,                        # optional: H of files with u_plan (mpc)
          "splits": {"train": 1000, "val": 100, "test": 100, "val_ood": 100, "test_ood": 100},
          "bounds": {"in_dist": {"lower": [-2.0], "upper": [2.0]},
                     "ood":     {"lower": [-1.0], "upper": [1.0]}},
          "expert": {"name": "BoxDDPExpert", "parameters": {"tol": 0.001, "max_iter": 500}},
          "description": "...",                 # optional
          "created": "2026-12-15T00:00:00Z",    # optional: the published file's time stamp
          "stats": {...},                       # optional, free-form JSON (converged fraction...)
          "hub": {"repo": "kcpo-gym/kcpo-gym-datasets",   # optional: where the file is on the
                  "path": "boxddp/pendulum_boxddp-T10-v0.h5",  # Hugging Face Hub, pinned to
                  "commit": "<40 hex digits>"}          # a commit (null until pinned)
        }
      }
    }

An entry without ``sha256`` describes a dataset that is not published: it can be generated
(``load(id, generate=True)``) but not downloaded, and a local copy is checked for format only.
``created`` (the file's own ``created`` attribute) lets a local generation write the published
bytes: the file's only field that is not a function of the protocol. Unknown keys are rejected
(they are usually typos). :func:`make_entry` builds an entry from a
dataset file and :func:`write_manifest` writes a manifest atomically, sorted and indented.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kcpo_gym.core.files import sha256_file, write_text
from kcpo_gym.core.validation import check_box

from .errors import ManifestError
from .hub import HubLocation
from .schema import (
    EXPERT_ID_PATTERN,
    IN_DIST_SPLITS,
    OOD_SPLITS,
    SPLITS,
    parse_dataset_id,
    validate_dataset_id,
)

__all__ = [
    "MANIFEST_FORMAT",
    "MANIFEST_VERSION",
    "Bounds",
    "DatasetEntry",
    "Manifest",
    "load_manifest",
    "parse_manifest",
    "make_entry",
    "write_manifest",
]

MANIFEST_FORMAT = "kcpo-gym-manifest"
MANIFEST_VERSION = 1

_SHA256 = re.compile(r"[0-9a-f]{64}")
_FILE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*\.(h5|hdf5)")
_REQUIRED = ("file", "format_version", "env_id", "horizon", "seed", "splits", "bounds", "expert")
_OPTIONAL = ("size", "sha256", "n_state", "n_ctrl", "plan_horizon", "description", "stats",
             "hub", "created")
_CREATED = re.compile(r"\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}Z")


@dataclass(frozen=True)
class Bounds:
    """A control box: ``lower`` and ``upper``, each of length m."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]

    def to_json(self) -> dict[str, list[float]]:
        return {"lower": list(self.lower), "upper": list(self.upper)}


@dataclass(frozen=True)
class DatasetEntry:
    """One manifest entry (see the module docstring for the meaning of each field)."""

    dataset_id: str
    file: str
    size: int | None
    sha256: str | None
    format_version: int
    env_id: str
    horizon: int
    seed: int
    splits: dict[str, int]
    bounds: dict[str, Bounds]
    expert: dict[str, Any]
    n_state: int | None = None
    n_ctrl: int | None = None
    description: str | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    plan_horizon: int | None = None
    hub: HubLocation | None = None
    created: str | None = None

    @property
    def published(self) -> bool:
        """Whether the manifest knows a checksum (so the file can be downloaded and verified)."""
        return self.sha256 is not None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "file": self.file,
            "size": self.size,
            "sha256": self.sha256,
            "format_version": self.format_version,
            "env_id": self.env_id,
            "horizon": self.horizon,
            "seed": self.seed,
        }
        if self.n_state is not None:
            out["n_state"] = self.n_state
        if self.n_ctrl is not None:
            out["n_ctrl"] = self.n_ctrl
        if self.plan_horizon is not None:
            out["plan_horizon"] = self.plan_horizon
        out["splits"] = dict(self.splits)
        out["bounds"] = {k: v.to_json() for k, v in self.bounds.items()}
        out["expert"] = self.expert
        if self.description is not None:
            out["description"] = self.description
        if self.stats:
            out["stats"] = self.stats
        if self.hub is not None:
            out["hub"] = self.hub.to_json()
        if self.created is not None:
            out["created"] = self.created
        return out


@dataclass(frozen=True)
class Manifest:
    """A validated manifest: ``entries`` maps dataset id -> :class:`DatasetEntry`."""

    entries: dict[str, DatasetEntry]
    path: Path | None = None

    def ids(self) -> list[str]:
        return sorted(self.entries)

    def __contains__(self, dataset_id: object) -> bool:
        return dataset_id in self.entries

    def get(self, dataset_id: str) -> DatasetEntry:
        """The entry for ``dataset_id``; ``ValueError`` listing the known ids when unknown."""
        try:
            return self.entries[dataset_id]
        except (KeyError, TypeError):
            known = ", ".join(self.ids()) or "none"
            where = f" (manifest {self.path})" if self.path else ""
            raise ValueError(
                f"unknown dataset id {dataset_id!r}; known ids: {known}{where}"
            ) from None

    def to_json(self) -> dict[str, Any]:
        return {
            "format": MANIFEST_FORMAT,
            "manifest_version": MANIFEST_VERSION,
            "datasets": {k: self.entries[k].to_json() for k in self.ids()},
        }


def _fail(where: str, msg: str) -> ManifestError:
    return ManifestError(f"{where}: {msg}")


def _int(value: Any, where: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _fail(where, f"expected an integer >= {minimum}, got {value!r}")
    return value


def _str(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise _fail(where, f"expected a non-empty string, got {value!r}")
    return value


def _floats(value: Any, where: str) -> tuple[float, ...]:
    if not isinstance(value, list) or not value:
        raise _fail(where, f"expected a non-empty list of numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise _fail(where, f"expected finite numbers, got {v!r}")
        out.append(float(v))
    return tuple(out)


def _parse_bounds(value: Any, where: str) -> dict[str, Bounds]:
    if not isinstance(value, dict) or set(value) != {"in_dist", "ood"}:
        raise _fail(where, "expected {'in_dist': {'lower': [...], 'upper': [...]}, 'ood': {...}}")
    out: dict[str, Bounds] = {}
    m = None
    for key in ("in_dist", "ood"):
        box = value[key]
        w = f"{where}.{key}"
        if not isinstance(box, dict) or set(box) != {"lower", "upper"}:
            raise _fail(w, "expected {'lower': [...], 'upper': [...]}")
        lo, hi = _floats(box["lower"], f"{w}.lower"), _floats(box["upper"], f"{w}.upper")
        if len(lo) != len(hi) or (m is not None and len(lo) != m):
            raise _fail(w, "lower and upper must have the same length m in both boxes")
        m = len(lo)
        try:
            check_box(lo, hi, m, name="bounds", where=w)
        except ValueError as exc:
            raise ManifestError(str(exc)) from None
        out[key] = Bounds(lo, hi)
    return out


def _parse_entry(dataset_id: str, value: Any, where: str) -> DatasetEntry:
    w = f"{where}: datasets[{dataset_id!r}]"
    try:
        validate_dataset_id(dataset_id)
    except ValueError as exc:
        raise _fail(w, str(exc)) from None
    if not isinstance(value, dict):
        raise _fail(w, f"expected an object, got {type(value).__name__}")
    missing = [k for k in _REQUIRED if k not in value]
    if missing:
        raise _fail(w, f"missing key(s) {', '.join(missing)}")
    unknown = sorted(set(value) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise _fail(w, f"unknown key(s) {', '.join(unknown)}")
    file = _str(value["file"], f"{w}.file")
    if not _FILE_NAME.fullmatch(file):
        raise _fail(f"{w}.file", f"expected a plain file name ending in .h5 or .hdf5, got {file!r}")
    sha, size = value.get("sha256"), value.get("size")
    if sha is not None:
        if not isinstance(sha, str) or not _SHA256.fullmatch(sha):
            raise _fail(f"{w}.sha256", f"expected 64 lowercase hex digits or null, got {sha!r}")
        size = _int(size, f"{w}.size", 1)
    elif size is not None:
        raise _fail(f"{w}.size", "size without sha256 (an unpublished dataset has neither)")
    fv = _int(value["format_version"], f"{w}.format_version", 1)
    splits = value["splits"]
    if not isinstance(splits, dict) or not splits:
        raise _fail(f"{w}.splits", "expected a non-empty object {split: count}")
    for name, count in splits.items():
        if name not in SPLITS:
            raise _fail(f"{w}.splits", f"unknown split {name!r}; splits are {', '.join(SPLITS)}")
        _int(count, f"{w}.splits.{name}", 1)
    expert = value["expert"]
    if (
        not isinstance(expert, dict)
        or not isinstance(expert.get("name"), str)
        or not isinstance(expert.get("parameters", {}), dict)
    ):
        raise _fail(f"{w}.expert", "expected {'name': str, 'parameters': {...}}")
    description = value.get("description")
    if description is not None:
        _str(description, f"{w}.description")
    stats = value.get("stats", {})
    if not isinstance(stats, dict):
        raise _fail(f"{w}.stats", "expected an object")
    created = value.get("created")
    if created is not None and (not isinstance(created, str) or not _CREATED.fullmatch(created)):
        raise _fail(f"{w}.created", f"expected a UTC time stamp like 2026-12-15T00:00:00Z, got "
                                    f"{created!r}")
    bounds = _parse_bounds(value["bounds"], f"{w}.bounds")
    n_ctrl = value.get("n_ctrl")
    if n_ctrl is not None:
        _int(n_ctrl, f"{w}.n_ctrl", 1)
        if len(bounds["in_dist"].lower) != n_ctrl:
            raise _fail(
                f"{w}.bounds", f"boxes have length {len(bounds['in_dist'].lower)}, n_ctrl={n_ctrl}"
            )
    n_state = value.get("n_state")
    if n_state is not None:
        _int(n_state, f"{w}.n_state", 1)
    horizon = _int(value["horizon"], f"{w}.horizon", 1)
    plan_horizon = value.get("plan_horizon")
    if plan_horizon is not None:
        _int(plan_horizon, f"{w}.plan_horizon", horizon)
    named = None
    if EXPERT_ID_PATTERN.fullmatch(dataset_id):
        try:
            named = parse_dataset_id(dataset_id).plan_horizon
        except ValueError as exc:  # an id of the grammar with too short an H
            raise _fail(w, str(exc)) from None
    if named is not None and plan_horizon != named:
        raise _fail(f"{w}.plan_horizon", f"expected {named} (the id's H), got {plan_horizon!r}")
    hub = None
    if value.get("hub") is not None:
        if sha is None:
            raise _fail(f"{w}.hub", "a Hub location without sha256 (only published files are "
                                    "on the Hub)")
        try:
            hub = HubLocation.from_json(value["hub"], f"{w}.hub")
        except ValueError as exc:
            raise ManifestError(str(exc)) from None
    return DatasetEntry(
        dataset_id=dataset_id,
        file=file,
        size=size,
        sha256=sha,
        format_version=fv,
        env_id=_str(value["env_id"], f"{w}.env_id"),
        horizon=horizon,
        seed=_int(value["seed"], f"{w}.seed", 0),
        splits=dict(splits),
        bounds=bounds,
        expert={"name": expert["name"], "parameters": dict(expert.get("parameters", {}))},
        n_state=n_state,
        n_ctrl=n_ctrl,
        description=description,
        stats=dict(stats),
        plan_horizon=plan_horizon,
        hub=hub,
        created=created,
    )


def parse_manifest(data: Any, path: str | os.PathLike[str] | None = None) -> Manifest:
    """Validate decoded manifest JSON; raises :class:`ManifestError` naming the manifest and key."""
    where = str(path) if path is not None else "manifest"
    if not isinstance(data, dict):
        raise _fail(where, "expected a JSON object")
    if data.get("format") != MANIFEST_FORMAT:
        raise _fail(where, f"format must be {MANIFEST_FORMAT!r}, got {data.get('format')!r}")
    version = data.get("manifest_version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise _fail(where, f"manifest_version must be an integer, got {version!r}")
    if version > MANIFEST_VERSION:
        raise _fail(
            where,
            f"manifest_version {version} is newer than this reader supports "
            f"({MANIFEST_VERSION}); upgrade kcpo-gym",
        )
    unknown = sorted(set(data) - {"format", "manifest_version", "datasets"})
    if unknown:
        raise _fail(where, f"unknown key(s) {', '.join(unknown)}")
    datasets = data.get("datasets")
    if not isinstance(datasets, dict):
        raise _fail(where, "'datasets' must be an object {dataset_id: entry}")
    entries = {k: _parse_entry(k, v, where) for k, v in datasets.items()}
    files: dict[str, str] = {}
    for k, e in entries.items():
        if e.file in files:
            raise _fail(
                where, f"datasets {files[e.file]!r} and {k!r} share the file name {e.file!r}"
            )
        files[e.file] = k
    return Manifest(entries=entries, path=Path(path) if path is not None else None)


def load_manifest(path: str | os.PathLike[str]) -> Manifest:
    """Read and validate a manifest file."""
    p = Path(os.fspath(path))
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError) as exc:
        raise ManifestError(f"{p}: cannot be read ({exc})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{p}: not valid JSON ({exc})") from None
    return parse_manifest(data, p)


def write_manifest(path: str | os.PathLike[str], manifest: Manifest | Mapping[str, Any]) -> Path:
    """Validate and atomically write a manifest (sorted ids, 2-space indent, trailing newline)."""
    p = Path(os.fspath(path))
    data = manifest.to_json() if isinstance(manifest, Manifest) else dict(manifest)
    parsed = parse_manifest(data, p)
    return write_text(p, json.dumps(parsed.to_json(), indent=2, sort_keys=False) + "\n")


def make_entry(
    path: str | os.PathLike[str],
    *,
    published: bool = True,
    description: str | None = None,
    stats: Mapping[str, Any] | None = None,
    bounds: Mapping[str, Any] | None = None,
) -> tuple[str, dict[str, Any]]:
    """Build ``(dataset_id, entry JSON)`` for a dataset file (opened and verified first).

    ``bounds`` defaults to the boxes found in the file: the box shared by every sample of the
    in-dist splits and of the OOD splits; where the samples' boxes differ (a mixed-bound dataset,
    such as an OOD-curve sweep), the smallest box containing all of them. With
    ``published=False`` size and sha256 are null.
    """
    import numpy as np

    from .dataset import open_dataset

    p = Path(os.fspath(path))
    with open_dataset(p) as ds:
        meta = ds.metadata
        if bounds is None:
            found: dict[str, Any] = {}
            for key, group in (("in_dist", IN_DIST_SPLITS), ("ood", OOD_SPLITS)):
                present = [s for s in group if s in ds]
                if not present:
                    continue
                lo = np.concatenate([ds[s]["u_lower"] for s in present])
                hi = np.concatenate([ds[s]["u_upper"] for s in present])
                found[key] = {"lower": lo.min(axis=0).tolist(), "upper": hi.max(axis=0).tolist()}
            if set(found) != {"in_dist", "ood"}:
                box = found.get("in_dist") or found.get("ood")
                found.setdefault("in_dist", box)
                found.setdefault("ood", box)
            bounds = found
        entry: dict[str, Any] = {
            "file": p.name,
            "size": p.stat().st_size if published else None,
            "sha256": sha256_file(p) if published else None,
            "format_version": meta["format_version"],
            "env_id": meta["env_id"],
            "horizon": meta["horizon"],
            "seed": meta["seed"],
            "n_state": meta["n_state"],
            "n_ctrl": meta["n_ctrl"],
            **({} if ds.plan_horizon is None else {"plan_horizon": ds.plan_horizon}),
            "splits": dict(ds.counts),
            "bounds": dict(bounds),
            "expert": meta["expert"],
            **({"created": meta["created"]} if published and meta.get("created") else {}),
        }
        dataset_id = ds.dataset_id
    if description is not None:
        entry["description"] = description
    if stats:
        entry["stats"] = dict(stats)
    _parse_entry(dataset_id, entry, str(p))
    return dataset_id, entry
