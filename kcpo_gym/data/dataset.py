"""Reading and writing kcpo-gym dataset files (the HDF5 schema of :mod:`kcpo_gym.data.schema`).

``write_dataset(path, splits, metadata)`` validates the arrays and writes them through
:func:`kcpo_gym.core.files.atomic_path` (a unique temporary file beside the target, fsynced, then
renamed; removed on failure), so a failed or killed write never leaves a file under the final name
and never damages an existing one, and two writers never share a temporary file. The content is
deterministic: the same arrays and metadata (including ``created``) give a byte-identical file.

``open_dataset(path)`` verifies the file before returning anything: that it is HDF5, not truncated,
has the kcpo-gym layout, a ``format_version`` this reader supports, and arrays whose shapes and
dtypes match the schema. A split's arrays are read on first access and validated again (finite
values, bounds), and HDF5's Fletcher-32 checksums catch corrupted bytes; every failure is a
:class:`DatasetFormatError` whose message names the file and what is wrong. A bad array is never
returned. The arrays handed out are read-only (``flags.writeable`` is false), so an in-place edit
cannot change what later reads of the same :class:`Dataset` see.
"""

from __future__ import annotations

import datetime as _dt
import errno
import os
import re
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from kcpo_gym.core.files import atomic_path

from .errors import DatasetFormatError
from .schema import (
    ALL_FIELDS,
    FORMAT,
    FORMAT_VERSION,
    OPTIONAL_FIELDS,
    PLAN_FIELDS,
    REQUIRED_FIELDS,
    ROOT_ATTRS,
    SPLITS,
    chunk_shape,
    encode_expert,
    field_dtype,
    field_shape,
    validate_metadata,
    validate_splits,
)

__all__ = ["Dataset", "Split", "open_dataset", "write_dataset", "utc_now_iso"]

_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_TRUNCATED = re.compile(r"truncated file: eof = (\d+).*stored_eof = (\d+)")
_GZIP_LEVEL = 4
# Pin both bounds of the HDF5 file-format version: compact chunk indexes (smaller files than
# the 1.8 format), readable by HDF5 >= 1.10, and the same bytes whichever newer HDF5 writes them.
_LIBVER = ("v110", "v110")


def utc_now_iso() -> str:
    """The current UTC time as ISO 8601 (``2026-01-01T00:00:00Z``); honours
    ``$SOURCE_DATE_EPOCH``."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch and epoch.strip().isdigit():
        now = _dt.datetime.fromtimestamp(int(epoch), tz=_dt.timezone.utc)
    else:
        now = _dt.datetime.now(tz=_dt.timezone.utc)
    return now.strftime("%Y-%m-%dT%H:%M:%SZ")


def _package_version() -> str:
    try:
        from kcpo_gym import __version__

        return str(__version__)
    except Exception:  # noqa: BLE001 - version is informative only
        return "unknown"


# --------------------------------------------------------------------------------------------------
# writing


def _complete_metadata(
    metadata: Mapping[str, Any], splits: Mapping[str, Mapping[str, Any]]
) -> dict[str, Any]:
    """Fill in what can be inferred (n_state, n_ctrl, horizon, version, created) and check the
    rest."""
    if not isinstance(metadata, Mapping):
        raise ValueError(f"metadata: expected a dict, got {type(metadata).__name__}")
    meta = dict(metadata)
    if "format" in meta and meta["format"] != FORMAT:
        raise ValueError(f"format: this writer writes {FORMAT!r}, got {meta['format']!r}")
    if "format_version" in meta and meta["format_version"] != FORMAT_VERSION:
        raise ValueError(
            f"format_version: this writer writes version {FORMAT_VERSION}, "
            f"got {meta['format_version']!r}"
        )
    meta["format"], meta["format_version"] = FORMAT, FORMAT_VERSION
    meta.setdefault("kcpo_gym_version", _package_version())
    meta.setdefault("created", utc_now_iso())
    if isinstance(splits, Mapping) and splits:
        first = next((splits[s] for s in SPLITS if s in splits), None)
        if isinstance(first, Mapping):
            inferred = {"n_state": ("x_init", 1), "n_ctrl": ("u_lower", 1), "horizon": ("u", 1),
                        "plan_horizon": ("u_plan", 1)}
            for key, (field, axis) in inferred.items():
                if key not in meta and field in first:
                    shape = np.shape(first[field])
                    if len(shape) > axis:
                        meta[key] = int(shape[axis])
    return validate_metadata(meta)


def _write_attrs(f: Any, meta: Mapping[str, Any]) -> None:
    ordered = [k for k in ROOT_ATTRS if k in meta] + sorted(k for k in meta if k not in ROOT_ATTRS)
    for key in ordered:
        value = meta[key]
        if key == "expert":
            f.attrs[key] = encode_expert(value)
        elif isinstance(value, bool):
            f.attrs[key] = np.bool_(value)
        elif isinstance(value, int):
            f.attrs[key] = np.int64(value)
        elif isinstance(value, float):
            f.attrs[key] = np.float64(value)
        else:
            f.attrs[key] = str(value)


def _write_split(f: Any, name: str, arrays: Mapping[str, np.ndarray]) -> None:
    group = f.create_group(name, track_order=False)
    for field in ALL_FIELDS:
        if field not in arrays:
            continue
        arr = arrays[field]
        group.create_dataset(
            field,
            data=arr,
            chunks=chunk_shape(arr.shape, arr.dtype.itemsize),
            compression="gzip",
            compression_opts=_GZIP_LEVEL,
            shuffle=True,
            fletcher32=True,
            track_times=False,
        )


def write_dataset(
    path: str | os.PathLike[str],
    splits: Mapping[str, Mapping[str, Any]],
    metadata: Mapping[str, Any],
) -> Path:
    """Validate and atomically write a dataset file; return its path.

    Parameters
    ----------
    path:
        Target file (``.h5``). Its directory is created if missing. An existing file is replaced
        only once the new one is complete.
    splits:
        ``{split: {field: array}}`` for splits among ``train, val, test, val_ood, test_ood`` and the
        fields of the schema (numpy arrays or CPU torch tensors). Float fields are stored as
        float64.
    metadata:
        Root attributes. Required: ``dataset_id``, ``env_id``, ``expert`` (``{"name": str,
        "parameters": dict}``), ``seed``. ``horizon``, ``n_state`` and ``n_ctrl`` are inferred from
        the arrays when absent (and checked against them when given); ``kcpo_gym_version`` defaults
        to the installed version and ``created`` to now (or ``$SOURCE_DATE_EPOCH``). Pass
        ``created`` for a byte-identical rewrite. Extra scalar keys are stored as further
        attributes.

    Raises ``ValueError`` naming the field for bad metadata or arrays; nothing is written then.
    """
    import h5py

    if not isinstance(splits, Mapping) or not splits:
        raise ValueError(f"splits: expected a non-empty dict of splits ({', '.join(SPLITS)})")
    meta = _complete_metadata(metadata, splits)
    arrays = validate_splits(
        splits, horizon=meta["horizon"], n_state=meta["n_state"], n_ctrl=meta["n_ctrl"],
        plan_horizon=meta.get("plan_horizon"),
    )
    target = Path(os.fspath(path))
    if target.is_dir():
        raise IsADirectoryError(
            errno.EISDIR, "cannot write a dataset over a directory", str(target)
        )
    with atomic_path(target) as tmp, h5py.File(tmp, "w", libver=_LIBVER,
                                                track_order=False) as f:
        _write_attrs(f, meta)
        for name, split_arrays in arrays.items():
            _write_split(f, name, split_arrays)
    return target


# --------------------------------------------------------------------------------------------------
# reading


def _has_hdf5_signature(path: Path) -> bool:
    """HDF5 files start with an 8-byte signature at offset 0, 512, 1024, 2048, ..."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            offset = 0
            while offset + 8 <= size:
                fh.seek(offset)
                if fh.read(8) == _HDF5_SIGNATURE:
                    return True
                offset = 512 if offset == 0 else offset * 2
    except OSError:
        return False
    return False


def _attr_value(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value[()]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _describe_layout(f: Any) -> str:
    members = sorted(f.keys())
    attrs = sorted(f.attrs.keys())
    shown = ", ".join(members[:8]) + (", ..." if len(members) > 8 else "")
    shown_attrs = ", ".join(attrs[:8]) + (", ..." if len(attrs) > 8 else "")
    return f"root members: [{shown}], root attributes: [{shown_attrs}]"


def _check_header(path: Path, f: Any) -> tuple[dict[str, Any], dict[str, int]]:
    """Verify root attributes and layout (shapes, dtypes) without reading the arrays."""
    import h5py

    raw = {key: _attr_value(f.attrs[key]) for key in f.attrs.keys()}
    if "format" not in raw:
        raise DatasetFormatError(
            f"{path}: not a kcpo-gym dataset: an HDF5 file of another layout "
            f"(no root attribute 'format'; {_describe_layout(f)})"
        )
    if raw["format"] != FORMAT:
        raise DatasetFormatError(
            f"{path}: not a kcpo-gym dataset: an HDF5 file of another layout "
            f"(format is {raw['format']!r}, expected {FORMAT!r})"
        )
    version = raw.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise DatasetFormatError(f"{path}: format_version must be an integer, got {version!r}")
    if version > FORMAT_VERSION:
        raise DatasetFormatError(
            f"{path}: format_version {version} is newer than this reader supports "
            f"(it reads format_version {FORMAT_VERSION}); upgrade kcpo-gym to read this file"
        )
    try:
        meta = validate_metadata(raw)
    except ValueError as exc:
        raise DatasetFormatError(f"{path}: bad root attributes: {exc}") from None

    horizon, n, m = meta["horizon"], meta["n_state"], meta["n_ctrl"]
    counts: dict[str, int] = {}
    for key in f.keys():
        obj = f.get(key, getlink=False)
        if key not in SPLITS or not isinstance(obj, h5py.Group):
            raise DatasetFormatError(
                f"{path}: unexpected member '/{key}' (a kcpo-gym dataset holds only the split "
                f"groups {', '.join(SPLITS)})"
            )
    for split in SPLITS:
        if split not in f:
            continue
        group = f[split]
        for key in group.keys():
            if key not in ALL_FIELDS or not isinstance(group.get(key), h5py.Dataset):
                raise DatasetFormatError(
                    f"{path}: split {split!r}: unexpected member {key!r} "
                    f"(fields are {', '.join(ALL_FIELDS)})"
                )
        missing = [fld for fld in REQUIRED_FIELDS if fld not in group]
        if missing:
            raise DatasetFormatError(
                f"{path}: split {split!r}: missing field(s) {', '.join(missing)}"
            )
        shape0 = group["x_init"].shape
        n_samples = shape0[0] if len(shape0) >= 1 else 0
        if n_samples < 1:
            raise DatasetFormatError(f"{path}: split {split!r}: no samples")
        present = [fld for fld in PLAN_FIELDS if fld in group]
        if present and len(present) != len(PLAN_FIELDS):
            raise DatasetFormatError(
                f"{path}: split {split!r}: field(s) "
                f"{', '.join(f for f in PLAN_FIELDS if f not in group)} missing beside "
                f"{', '.join(present)} ({', '.join(PLAN_FIELDS)} come together)"
            )
        if present and meta.get("plan_horizon") is None:
            raise DatasetFormatError(
                f"{path}: split {split!r} has plans (u_plan) but the file has no root "
                "attribute 'plan_horizon'"
            )
        for fld in ALL_FIELDS:
            if fld not in group:
                continue
            dset = group[fld]
            want = field_shape(fld, n_samples, horizon, n, m, meta.get("plan_horizon"))
            if tuple(dset.shape) != want:
                raise DatasetFormatError(
                    f"{path}: split {split!r}, field {fld!r}: shape {list(dset.shape)} does not "
                    f"match the schema {list(want)} (N={n_samples}, T={horizon}, n={n}, m={m})"
                )
            want_dtype = field_dtype(fld)
            ok = dset.dtype.kind in "iu" if want_dtype.kind == "i" else dset.dtype == want_dtype
            if not ok:
                raise DatasetFormatError(
                    f"{path}: split {split!r}, field {fld!r}: dtype {dset.dtype} does not match "
                    f"the schema ({want_dtype})"
                )
        counts[split] = n_samples
    if not counts:
        raise DatasetFormatError(f"{path}: no split groups (expected some of {', '.join(SPLITS)})")
    for fld in ("goal", "u_plan"):
        having = {s for s in counts if fld in f[s]}
        if having and having != set(counts):
            raise DatasetFormatError(
                f"{path}: field {fld!r} is in split(s) {sorted(having)} but not in "
                f"{sorted(set(counts) - having)} (it must be in every split or in none)"
            )
    return meta, counts


def _open_h5(path: Path) -> Any:
    import h5py

    try:
        return h5py.File(path, "r")
    except FileNotFoundError:
        raise
    except OSError as exc:
        if not _has_hdf5_signature(path):
            size = path.stat().st_size if path.exists() else 0
            raise DatasetFormatError(
                f"{path}: not an HDF5 file (no HDF5 signature in its {size} bytes)"
            ) from None
        m = _TRUNCATED.search(str(exc))
        if m:
            raise DatasetFormatError(
                f"{path}: truncated HDF5 file ({m.group(1)} of {m.group(2)} bytes present)"
            ) from None
        raise DatasetFormatError(
            f"{path}: unreadable HDF5 file, truncated or corrupted ({exc})"
        ) from None


def _read_only(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.flags.writeable = False
    return view


class Split(Mapping[str, np.ndarray]):
    """One split of a dataset: a read-only mapping ``field -> numpy array`` (validated).

    The arrays are read-only views (``flags.writeable`` false): copy one (``np.array(a)``) to
    modify it.
    """

    def __init__(self, name: str, arrays: Mapping[str, np.ndarray]):
        self.name = name
        self._arrays = {field: _read_only(np.asarray(a)) for field, a in arrays.items()}

    def __getitem__(self, field: str) -> np.ndarray:
        try:
            return self._arrays[field]
        except KeyError:
            hint = ""
            if field == "goal":
                hint = " (this dataset has no goals)"
            elif field in OPTIONAL_FIELDS:
                hint = " (this dataset has no receding-horizon plans: u_plan, episode, t)"
            raise KeyError(
                f"split {self.name!r} has no field {field!r}{hint}; "
                f"fields: {', '.join(self._arrays)}"
            ) from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)

    @property
    def n_samples(self) -> int:
        """Number of samples N."""
        return int(self._arrays["x_init"].shape[0])

    def __repr__(self) -> str:
        shapes = ", ".join(f"{k}{list(v.shape)}" for k, v in self._arrays.items())
        return f"Split({self.name!r}, n_samples={self.n_samples}, {shapes})"


class Dataset(Mapping[str, Split]):
    """A verified kcpo-gym dataset file: ``ds["train"]["u"]`` is a numpy array.

    Attributes: ``path`` (:class:`pathlib.Path`), ``metadata`` (root attributes, ``expert`` decoded
    from JSON), ``splits`` (split names in the file), ``counts`` (samples per split), ``source``
    (where :func:`kcpo_gym.data.load` found it: ``"cache"``, ``"shipped"``, ``"remote"``,
    ``"generated"``; ``None`` from :func:`open_dataset`). Splits are read on first access and kept
    in memory; ``close()`` (or leaving a ``with`` block) drops them. No file handle stays open.
    """

    def __init__(
        self,
        path: Path,
        metadata: dict[str, Any],
        counts: dict[str, int],
        source: str | None = None,
    ):
        self.path = Path(path)
        self.metadata = metadata
        self.counts = dict(counts)
        self.source = source
        self._cache: dict[str, Split] = {}
        self._closed = False

    # --- convenience accessors
    @property
    def splits(self) -> tuple[str, ...]:
        """Names of the splits in the file, in schema order."""
        return tuple(self.counts)

    @property
    def dataset_id(self) -> str:
        return str(self.metadata["dataset_id"])

    @property
    def env_id(self) -> str:
        return str(self.metadata["env_id"])

    @property
    def horizon(self) -> int:
        return int(self.metadata["horizon"])

    @property
    def n_state(self) -> int:
        return int(self.metadata["n_state"])

    @property
    def n_ctrl(self) -> int:
        return int(self.metadata["n_ctrl"])

    @property
    def plan_horizon(self) -> int | None:
        """H, the length of the stored plans ``u_plan`` (None: the file has none)."""
        value = self.metadata.get("plan_horizon")
        return None if value is None else int(value)

    @property
    def has_goal(self) -> bool:
        return "goal" in self[self.splits[0]]

    @property
    def closed(self) -> bool:
        return self._closed

    # --- mapping protocol
    def __getitem__(self, split: str) -> Split:
        if self._closed:
            raise ValueError(f"{self.path}: dataset is closed")
        if split not in self.counts:
            raise KeyError(f"{self.path}: no split {split!r}; splits: {', '.join(self.counts)}")
        if split not in self._cache:
            self._cache[split] = self._read_split(split)
        return self._cache[split]

    def __iter__(self) -> Iterator[str]:
        return iter(self.counts)

    def __len__(self) -> int:
        return len(self.counts)

    def __contains__(self, split: object) -> bool:
        return split in self.counts

    def _read_split(self, split: str) -> Split:
        f = _open_h5(self.path)
        raw: dict[str, np.ndarray] = {}
        try:
            meta, counts = _check_header(self.path, f)
            if counts.get(split) != self.counts[split] or meta != self.metadata:
                raise DatasetFormatError(f"{self.path}: the file changed since it was opened")
            for field in ALL_FIELDS:
                if field in f[split]:
                    try:
                        raw[field] = f[split][field][()]
                    except Exception as exc:  # noqa: BLE001 - h5py raises OSError/RuntimeError
                        raise DatasetFormatError(
                            f"{self.path}: split {split!r}, field {field!r}: cannot be read, the "
                            f"file is corrupted or truncated ({exc})"
                        ) from None
        finally:
            f.close()
        try:
            arrays = validate_splits(
                {split: raw},
                horizon=self.horizon,
                n_state=self.n_state,
                n_ctrl=self.n_ctrl,
                plan_horizon=self.plan_horizon,
            )[split]
        except ValueError as exc:
            raise DatasetFormatError(f"{self.path}: {exc}") from None
        return Split(split, arrays)

    def load_all(self) -> Dataset:
        """Read and validate every split now (instead of on first access); returns ``self``."""
        for split in self.counts:
            self[split]
        return self

    def summary(self, bound_atol: float = 1e-6) -> dict[str, dict[str, float]]:
        """Per split: samples, converged fraction, mean cost, mean iterations, and the share of
        controls within ``bound_atol`` of a bound."""
        out: dict[str, dict[str, float]] = {}
        for name in self.splits:
            s = self[name]
            lo, hi, u = s["u_lower"][:, None, :], s["u_upper"][:, None, :], s["u"]
            at_bound = (u <= lo + bound_atol) | (u >= hi - bound_atol)
            out[name] = {
                "n_samples": float(s.n_samples),
                "converged_fraction": float(s["converged"].mean()),
                "mean_cost": float(s["cost"].mean()),
                "mean_iterations": float(s["iterations"].mean()),
                "at_bound_fraction": float(at_bound.mean()),
            }
        return out

    # --- lifetime
    def close(self) -> None:
        """Drop the arrays read so far; later access raises ``ValueError``."""
        self._cache.clear()
        self._closed = True

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        counts = ", ".join(f"{k}={v}" for k, v in self.counts.items())
        state = ", closed" if self._closed else ""
        src = f", source={self.source!r}" if self.source else ""
        return (
            f"Dataset({self.dataset_id!r}, env_id={self.env_id!r}, horizon={self.horizon}, "
            f"n_state={self.n_state}, n_ctrl={self.n_ctrl}, splits=[{counts}]{src}, "
            f"path='{self.path}'{state})"
        )

    # Mapping's __eq__ compares contents; identity is what a file handle-like object wants.
    __hash__ = object.__hash__

    def __eq__(self, other: object) -> bool:
        return self is other


def open_dataset(path: str | os.PathLike[str], *, source: str | None = None) -> Dataset:
    """Open and verify a kcpo-gym dataset file (any path); see the module docstring.

    Raises ``FileNotFoundError`` for a missing file and :class:`DatasetFormatError` (a
    ``ValueError``) naming the file for anything that is not a valid dataset of a supported
    ``format_version``.
    """
    p = Path(os.fspath(path))
    if not p.exists():
        raise FileNotFoundError(errno.ENOENT, "dataset file not found", str(p))
    if p.is_dir():
        raise DatasetFormatError(f"{p}: is a directory, not a dataset file")
    f = _open_h5(p)
    try:
        meta, counts = _check_header(p, f)
    except DatasetFormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - corrupted metadata blocks raise assorted h5py errors
        raise DatasetFormatError(f"{p}: unreadable HDF5 file, corrupted ({exc})") from None
    finally:
        f.close()
    return Dataset(p, meta, counts, source=source)
