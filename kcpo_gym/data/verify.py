"""Verification of dataset files: format, checksum against the manifest, and regeneration.

:func:`verify_file` checks one file: it must open as a valid dataset (:func:`open_dataset`) and,
when the manifest knows its dataset id and checksum, match the published size and sha256 (a copy
that was generated locally is not expected to be byte-identical; pass ``checksum=False``).

:func:`regenerate_and_compare` runs the generator hook (see :mod:`kcpo_gym.data.registry`) for the
file's own dataset id -- which names its horizon and seed, so a seed-3 file is regenerated with
seed 3 -- into a temporary directory and compares the result with the file within these documented
tolerances:

* metadata: ``dataset_id``, ``env_id``, ``horizon``, ``plan_horizon``, ``n_state``, ``n_ctrl``,
  ``seed``, ``expert`` and the split names and sample counts must be equal;
* inputs ``x_init``, ``u_lower``, ``u_upper``, ``goal``: ``|a - b| <= INPUT_ATOL`` (1e-12; they come
  from the seeded sampler and should be bit-identical; for the receding-horizon ``mpc`` family
  ``x_init`` are visited closed-loop states, compared the same way);
* ``episode`` and ``t`` (where a sample was visited): equal;
* plans ``x``, ``u`` and ``u_plan``: ``|a - b| <= PLAN_ATOL`` (1e-6);
* ``cost``: ``|a - b| <= COST_ATOL + COST_RTOL * |b|`` (1e-6 each);
* ``converged``: equal; ``iterations`` may differ (counted, not a failure: the solver's path to the
  same optimum can change with the floating-point library).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kcpo_gym.core.files import sha256_file

from .dataset import Dataset, open_dataset
from .errors import DatasetFormatError
from .manifest import DatasetEntry, Manifest
from .registry import get_generator, get_manifest

__all__ = [
    "INPUT_ATOL",
    "PLAN_ATOL",
    "COST_ATOL",
    "COST_RTOL",
    "FileReport",
    "Comparison",
    "verify_file",
    "compare_datasets",
    "regenerate_and_compare",
]

INPUT_ATOL = 1e-12
PLAN_ATOL = 1e-6
COST_ATOL = 1e-6
COST_RTOL = 1e-6

_META_KEYS = ("dataset_id", "env_id", "horizon", "plan_horizon", "n_state", "n_ctrl", "seed",
              "expert")
_EXACT_FIELDS = ("converged", "episode", "t")


@dataclass
class FileReport:
    """Result of :func:`verify_file`: ``ok`` and human-readable ``checks`` / ``problems``."""

    path: Path
    dataset_id: str | None = None
    checks: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass
class Comparison:
    """Result of :func:`compare_datasets` / :func:`regenerate_and_compare`."""

    problems: list[str] = field(default_factory=list)
    max_abs_diff: dict[str, float] = field(default_factory=dict)
    iterations_differ: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_file(
    path: str | os.PathLike[str],
    *,
    manifest: Manifest | str | os.PathLike[str] | None = None,
    checksum: bool = True,
) -> FileReport:
    """Check that ``path`` is a valid dataset (all splits read and validated) and, with
    ``checksum``, that it matches the manifest's size and sha256 for its dataset id."""
    p = Path(os.fspath(path))
    report = FileReport(path=p)
    try:
        ds = open_dataset(p).load_all()
    except (OSError, DatasetFormatError) as exc:
        report.problems.append(f"format: {exc}")
        return report
    report.dataset_id = ds.dataset_id
    counts = ", ".join(f"{k}={v}" for k, v in ds.counts.items())
    report.checks.append(f"format: OK (format_version {ds.metadata['format_version']}; {counts})")
    if not checksum:
        return report
    entries = get_manifest(manifest).entries
    entry: DatasetEntry | None = entries.get(ds.dataset_id)
    if entry is None:
        report.checks.append(f"sha256: not checked ({ds.dataset_id!r} is not in the manifest)")
    elif entry.sha256 is None:
        report.checks.append(f"sha256: not checked ({ds.dataset_id!r} is not published)")
    else:
        size = p.stat().st_size
        digest = sha256_file(p)
        if entry.size is not None and size != entry.size:
            report.problems.append(f"size: {size} bytes, the manifest says {entry.size}")
        if digest != entry.sha256:
            report.problems.append(f"sha256: {digest} does not match the manifest ({entry.sha256})")
        else:
            report.checks.append(f"sha256: OK ({digest})")
    return report


def compare_datasets(actual: Dataset, expected: Dataset) -> Comparison:
    """Compare two datasets within the module's tolerances (``expected`` is the reference)."""
    out = Comparison()
    for key in _META_KEYS:
        a, b = actual.metadata.get(key), expected.metadata.get(key)
        if a != b:
            out.problems.append(f"metadata {key!r}: {a!r} != {b!r}")
    if actual.counts != expected.counts:
        out.problems.append(f"splits: {actual.counts} != {expected.counts}")
        return out
    for split in expected.splits:
        sa, sb = actual[split], expected[split]
        if set(sa) != set(sb):
            out.problems.append(f"{split}: fields {sorted(sa)} != {sorted(sb)}")
            continue
        for fld in sb:
            a, b = sa[fld], sb[fld]
            name = f"{split}/{fld}"
            if a.shape != b.shape:
                out.problems.append(f"{name}: shape {list(a.shape)} != {list(b.shape)}")
                continue
            if fld == "iterations":
                out.iterations_differ += int((a != b).sum())
                continue
            if fld in _EXACT_FIELDS:
                n = int((a != b).sum())
                if n:
                    out.problems.append(f"{name}: {n} sample(s) differ")
                continue
            diff = np.abs(a - b)
            worst = float(diff.max()) if diff.size else 0.0
            out.max_abs_diff[name] = worst
            if fld in ("x", "u", "u_plan"):
                bad = diff > PLAN_ATOL
                tol = f"atol {PLAN_ATOL:g}"
            elif fld == "cost":
                bad = diff > COST_ATOL + COST_RTOL * np.abs(b)
                tol = f"atol {COST_ATOL:g} + rtol {COST_RTOL:g}"
            else:
                bad = diff > INPUT_ATOL
                tol = f"atol {INPUT_ATOL:g}"
            if bad.any():
                out.problems.append(
                    f"{name}: {int(bad.sum())} value(s) outside {tol} (max |diff| {worst:.3g})"
                )
    return out


def regenerate_and_compare(
    dataset: Dataset | str | os.PathLike[str],
    *,
    workdir: str | os.PathLike[str] | None = None,
    progress: bool | None = False,
) -> Comparison:
    """Regenerate ``dataset`` (same id, hence same horizon and seed) with the generator hook and
    compare it with the file.

    Raises :class:`kcpo_gym.data.GeneratorUnavailableError` when no generator exists. The
    regenerated file is written to a temporary directory (inside ``workdir`` if given) and deleted
    afterwards.
    """
    ds = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)
    fn = get_generator(ds.dataset_id)
    with tempfile.TemporaryDirectory(prefix="kcpo-gym-verify-", dir=workdir) as tmp:
        target = Path(tmp) / ds.path.name
        result = fn(ds.dataset_id, target, progress=progress)
        fresh = open_dataset(Path(os.fspath(result)) if result is not None else target)
        try:
            return compare_datasets(fresh, ds)
        finally:
            fresh.close()
