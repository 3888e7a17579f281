"""Dataset registry and resolution: ``load``, ``download``, ``list_datasets``, the generator hook.

Where files live
----------------
* **Manifest**: ``manifest.json`` in the first *shipped directory* that has one (below).
* **Shipped directories**, searched in order: ``kcpo_gym/_datasets/`` (package data, for a built
  wheel that bundles the published files), then ``<repo>/datasets/`` next to the package (a source
  checkout or an editable install). Missing directories are skipped.
* **Cache**: ``$KCPO_GYM_HOME/datasets/`` (``$KCPO_GYM_HOME`` read at every call; default
  ``~/.cache/kcpo-gym``). Downloads land here; locally generated files in its ``generated/``
  subdirectory.

Resolution of ``load(dataset_id, remote=None, generate=False)``
--------------------------------------------------------------
1. the cache: ``<cache>/<file>``;
2. the shipped directories: ``<dir>/<file>``;
3. a remote, when ``remote=`` or ``$KCPO_GYM_REMOTE`` (read at call time) names one: downloaded
   into the cache from ``<remote>/<file>`` (``http(s)://``, ``file://`` or a directory path),
   sha256-checked;
4. a locally generated copy ``<cache>/generated/<file>``, and, if there is none and
   ``generate=True``, the generator hook writes one (the expert runs locally).

A copy in 1 or 2 is used only if its size and sha256 match the manifest (when the manifest knows
them) and the file verifies as a dataset with the right id; a copy that fails is skipped with a
warning and resolution goes on. Generated copies are checked for format and id (their bytes need not
equal the published file). When nothing works, :class:`DatasetNotFoundError` lists every source
tried.

Generator hook
--------------
``generate=True`` calls ``generator(dataset_id: str, path: pathlib.Path) -> pathlib.Path``, which
must write a complete dataset file for ``dataset_id`` at ``path`` (atomically, e.g. with
:func:`kcpo_gym.data.write_dataset`) and return the path written. The generator is the callable
registered with :func:`set_generator`, else ``kcpo_gym.experts.generation.generate_dataset``
imported lazily; :class:`GeneratorUnavailableError` when neither exists.
"""

from __future__ import annotations

import importlib
import os
import warnings
from collections.abc import Callable
from pathlib import Path

from .dataset import Dataset, open_dataset
from .download import fetch, remote_url
from .errors import (
    ChecksumError,
    DatasetFormatError,
    DatasetNotFoundError,
    DownloadError,
    GeneratorUnavailableError,
)
from .manifest import DatasetEntry, Manifest, load_manifest, sha256_file

__all__ = [
    "ENV_HOME",
    "ENV_REMOTE",
    "GENERATOR_MODULE",
    "GENERATOR_FUNCTION",
    "Generator",
    "home_dir",
    "cache_dir",
    "generated_dir",
    "shipped_dirs",
    "manifest_path",
    "get_manifest",
    "get_entry",
    "list_datasets",
    "local_copies",
    "check_copy",
    "load",
    "download",
    "generate",
    "set_generator",
    "get_generator",
    "default_remote",
]

ENV_HOME = "KCPO_GYM_HOME"
ENV_REMOTE = "KCPO_GYM_REMOTE"
GENERATOR_MODULE = "kcpo_gym.experts.generation"
GENERATOR_FUNCTION = "generate_dataset"

#: ``generator(dataset_id, path) -> path``: writes the dataset file for ``dataset_id`` at ``path``.
Generator = Callable[[str, Path], "Path | str | os.PathLike[str] | None"]

_PACKAGE_DIR = Path(__file__).resolve().parent.parent  # .../kcpo_gym
_generator: Generator | None = None
_manifest_cache: dict[tuple[str, int, int], Manifest] = {}
_sha_cache: dict[tuple[str, int, int], str] = {}


# --------------------------------------------------------------------------------------------------
# locations


def home_dir() -> Path:
    """``$KCPO_GYM_HOME`` (read now), default ``~/.cache/kcpo-gym``."""
    value = os.environ.get(ENV_HOME, "").strip()
    return Path(value).expanduser() if value else Path.home() / ".cache" / "kcpo-gym"


def cache_dir() -> Path:
    """Where downloaded datasets live: ``<home>/datasets``."""
    return home_dir() / "datasets"


def generated_dir() -> Path:
    """Where locally generated datasets live: ``<home>/datasets/generated``."""
    return cache_dir() / "generated"


def shipped_dirs() -> list[Path]:
    """Existing directories with shipped dataset files, in search order (see the module
    docstring)."""
    out: list[Path] = []
    seen: set[Path] = set()
    for d in (_PACKAGE_DIR / "_datasets", _PACKAGE_DIR.parent / "datasets"):
        if d.is_dir():
            key = d.resolve()
            if key not in seen:
                seen.add(key)
                out.append(d)
    return out


def manifest_path() -> Path | None:
    """``manifest.json`` of the first shipped directory that has one, or ``None``."""
    for d in shipped_dirs():
        if (d / "manifest.json").is_file():
            return d / "manifest.json"
    return None


def default_remote() -> str | None:
    """``$KCPO_GYM_REMOTE`` (read now), or ``None`` when unset or empty."""
    value = os.environ.get(ENV_REMOTE, "").strip()
    return value or None


# --------------------------------------------------------------------------------------------------
# manifest


def get_manifest(manifest: Manifest | str | os.PathLike[str] | None = None) -> Manifest:
    """The manifest to use: ``manifest`` itself, the file it names, or the shipped one (empty when
    the package has none). Files are re-read when they change."""
    if isinstance(manifest, Manifest):
        return manifest
    path = Path(os.fspath(manifest)) if manifest is not None else manifest_path()
    if path is None:
        return Manifest(entries={}, path=None)
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _manifest_cache:
        _manifest_cache.clear()
        _manifest_cache[key] = load_manifest(path)
    return _manifest_cache[key]


def get_entry(
    dataset_id: str, manifest: Manifest | str | os.PathLike[str] | None = None
) -> DatasetEntry:
    """The manifest entry of ``dataset_id``; ``ValueError`` listing the known ids when unknown."""
    return get_manifest(manifest).get(dataset_id)


def list_datasets(manifest: Manifest | str | os.PathLike[str] | None = None) -> list[str]:
    """The dataset ids in the manifest, sorted."""
    return get_manifest(manifest).ids()


# --------------------------------------------------------------------------------------------------
# verification of local copies


def _sha256_cached(path: Path) -> str:
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _sha_cache:
        if len(_sha_cache) > 256:
            _sha_cache.clear()
        _sha_cache[key] = sha256_file(path)
    return _sha_cache[key]


def check_copy(path: Path, entry: DatasetEntry, *, checksum: bool = True) -> str | None:
    """Why the local file ``path`` is not a good copy of ``entry`` (``None`` when it is).

    Checks size and sha256 against the manifest (when ``checksum`` and the manifest knows them),
    then that the file opens as a dataset whose ``dataset_id`` is the entry's.
    """
    try:
        if checksum and entry.sha256 is not None:
            size = path.stat().st_size
            if entry.size is not None and size != entry.size:
                return f"size {size} bytes, the manifest says {entry.size}"
            digest = _sha256_cached(path)
            if digest != entry.sha256:
                return f"sha256 {digest} does not match the manifest ({entry.sha256})"
        ds = open_dataset(path)
    except (OSError, DatasetFormatError) as exc:
        return str(exc)
    if ds.dataset_id != entry.dataset_id:
        return f"holds dataset {ds.dataset_id!r}, not {entry.dataset_id!r}"
    return None


def local_copies(
    dataset_id: str, manifest: Manifest | str | os.PathLike[str] | None = None
) -> list[tuple[str, Path]]:
    """``(source, path)`` of every place a copy of ``dataset_id`` may be, in resolution order
    (``cache``, ``shipped`` per directory, ``generated``), whether present or not."""
    entry = get_entry(dataset_id, manifest)
    out = [("cache", cache_dir() / entry.file)]
    out += [("shipped", d / entry.file) for d in shipped_dirs()]
    out.append(("generated", generated_dir() / entry.file))
    return out


# --------------------------------------------------------------------------------------------------
# generator hook


def set_generator(fn: Generator | None) -> Generator | None:
    """Register the dataset generator (``fn(dataset_id, path) -> path``); ``None`` restores the
    default (lazy import of ``kcpo_gym.experts.generation.generate_dataset``). Returns the previous
    registration."""
    global _generator
    if fn is not None and not callable(fn):
        raise TypeError(f"set_generator: expected a callable or None, got {type(fn).__name__}")
    previous, _generator = _generator, fn
    return previous


def get_generator() -> Generator:
    """The registered generator, else ``kcpo_gym.experts.generation.generate_dataset``."""
    if _generator is not None:
        return _generator
    try:
        module = importlib.import_module(GENERATOR_MODULE)
    except ModuleNotFoundError as exc:
        if exc.name and (
            GENERATOR_MODULE == exc.name or GENERATOR_MODULE.startswith(exc.name + ".")
        ):
            raise GeneratorUnavailableError(
                f"no dataset generator: {GENERATOR_MODULE} is not available and none was "
                "registered with kcpo_gym.data.registry.set_generator()"
            ) from None
        raise
    fn = getattr(module, GENERATOR_FUNCTION, None)
    if not callable(fn):
        raise GeneratorUnavailableError(
            f"no dataset generator: {GENERATOR_MODULE} has no callable {GENERATOR_FUNCTION}()"
        )
    return fn


def generate(
    dataset_id: str,
    path: str | os.PathLike[str] | None = None,
    *,
    manifest: Manifest | str | os.PathLike[str] | None = None,
) -> Path:
    """Run the generator for ``dataset_id`` (known to the manifest) and verify what it wrote.

    ``path`` defaults to ``<cache>/generated/<file>``. Returns the path of the verified file.
    """
    entry = get_entry(dataset_id, manifest)
    target = Path(os.fspath(path)) if path is not None else generated_dir() / entry.file
    return _run_generator(dataset_id, target)


def _run_generator(dataset_id: str, target: Path) -> Path:
    fn = get_generator()
    target.parent.mkdir(parents=True, exist_ok=True)
    result = fn(dataset_id, target)
    written = Path(os.fspath(result)) if result is not None else target
    ds = open_dataset(written)
    if ds.dataset_id != dataset_id:
        raise DatasetFormatError(
            f"{written}: the generator wrote dataset {ds.dataset_id!r}, not {dataset_id!r}"
        )
    return written


# --------------------------------------------------------------------------------------------------
# download and load


def download(
    dataset_id: str,
    remote: str | None = None,
    force: bool = False,
    *,
    progress: bool | None = None,
    retries: int = 3,
    timeout: float = 60.0,
    manifest: Manifest | str | os.PathLike[str] | None = None,
) -> Path:
    """Download ``dataset_id`` into the cache (verified by sha256) and return its path.

    ``remote`` defaults to ``$KCPO_GYM_REMOTE``; the file is fetched from ``<remote>/<file>``. A
    cached copy with the right checksum is reused unless ``force``. Raises ``ValueError`` for an
    unknown id, a missing remote or an unpublished dataset (no sha256 in the manifest),
    :class:`ChecksumError` on a mismatch (nothing left under the final name), :class:`DownloadError`
    when the transfer fails.
    """
    entry = get_entry(dataset_id, manifest)
    remote = remote if remote is not None else default_remote()
    if not remote:
        raise ValueError(
            f"no remote to download {dataset_id!r} from: pass remote= (or --remote) or set "
            f"${ENV_REMOTE}"
        )
    if entry.sha256 is None:
        raise ValueError(
            f"dataset {dataset_id!r} is not published (the manifest has no sha256 for it), so it "
            "cannot be downloaded and verified; generate it instead (generate=True)"
        )
    url = remote_url(remote, entry.file)
    return fetch(
        url,
        cache_dir() / entry.file,
        sha256=entry.sha256,
        size=entry.size,
        force=force,
        retries=retries,
        timeout=timeout,
        progress=progress,
        desc=dataset_id,
    )


def load(
    dataset_id: str,
    remote: str | None = None,
    generate: bool = False,
    *,
    progress: bool | None = None,
    manifest: Manifest | str | os.PathLike[str] | None = None,
) -> Dataset:
    """Find, verify and open ``dataset_id`` (resolution order in the module docstring).

    Returns a :class:`Dataset` whose ``source`` says where it came from. Raises ``ValueError``
    listing the known ids for an unknown id, :class:`ChecksumError` when a download does not match
    (and ``generate`` is false), :class:`DatasetNotFoundError` listing what was tried when no source
    has it.
    """
    entry = get_entry(dataset_id, manifest)
    tried: list[str] = []

    for source, path in local_copies(dataset_id, manifest)[:-1]:
        if not path.is_file():
            tried.append(f"{source} {path}: not present")
            continue
        problem = check_copy(path, entry)
        if problem is None:
            return open_dataset(path, source=source)
        tried.append(f"{source} {path}: {problem}")
        warnings.warn(f"skipping {source} copy of {dataset_id!r}: {path}: {problem}", stacklevel=2)

    url_base = remote if remote is not None else default_remote()
    if url_base and entry.sha256 is None:
        tried.append("remote: not published (no sha256 in the manifest)")
    elif url_base:
        try:
            path = download(dataset_id, url_base, progress=progress, manifest=manifest)
            return open_dataset(path, source="remote")
        except (ChecksumError, DownloadError, DatasetFormatError) as exc:
            if not generate:
                raise
            tried.append(f"remote {url_base}: {exc}")
            warnings.warn(f"download of {dataset_id!r} failed, generating it: {exc}", stacklevel=2)
    else:
        tried.append(f"remote: none (pass remote= or set ${ENV_REMOTE})")

    gen_path = generated_dir() / entry.file
    if gen_path.is_file():
        problem = check_copy(gen_path, entry, checksum=False)
        if problem is None:
            return open_dataset(gen_path, source="generated")
        tried.append(f"generated {gen_path}: {problem}")
        warnings.warn(f"skipping generated copy of {dataset_id!r}: {problem}", stacklevel=2)
    if generate:
        written = _run_generator(dataset_id, gen_path)
        return open_dataset(written, source="generated")
    tried.append("generate: not requested (pass generate=True to run the expert locally)")
    raise DatasetNotFoundError(
        f"dataset {dataset_id!r} ({entry.file}) is not available: " + "; ".join(tried)
    )
