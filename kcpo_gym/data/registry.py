"""Dataset registry and resolution: ``load``, ``download``, ``list_datasets``, the generator hook.

Where files live
----------------
* **Shipped directory**: ``kcpo_gym/_datasets/`` inside the package -- real files, package data in
  a wheel (the repository's top-level ``datasets`` links to it). Only the package's own folder is
  searched (never a ``datasets`` folder beside the package: in ``site-packages`` that is another
  distribution, Hugging Face's ``datasets``).
* **Manifest**: ``manifest.json`` in the shipped directory. It lists every published id; the T=20
  sets are published but not shipped (:func:`shipped_datasets`): they come from the Hugging Face
  Hub (each entry's ``hub`` block: repo, path, pinned commit; :mod:`kcpo_gym.data.hub`), another
  remote, or the generator.
* **Cache**: ``$KCPO_GYM_HOME/datasets/`` (``$KCPO_GYM_HOME`` read at every call; default
  ``~/.cache/kcpo-gym``). Downloads land here; locally generated files in its ``generated/``
  subdirectory.

Which ids resolve
-----------------
Every id in the manifest, and every expert-dataset id of the grammar in
:mod:`kcpo_gym.data.schema` (``<env>/boxddp-T<T>-v0``, ``<env>/boxddp-T<T>-seed<k>-v0``) even when
no manifest lists it: such a file is named :func:`~kcpo_gym.data.schema.dataset_file_name` of its
id, has no known checksum, and can be generated but not downloaded.

Resolution of ``load(dataset_id, remote=None, generate=False)``
--------------------------------------------------------------
1. the cache: ``<cache>/<file>``;
2. the shipped directory: ``<dir>/<file>``;
3. a remote, when the manifest publishes the id: ``remote=`` or ``$KCPO_GYM_REMOTE`` (read at
   call time), else the Hub location of the entry when its commit is pinned. ``http(s)://``,
   ``file://`` or a directory path: ``<remote>/<file>``; ``hf://<org>/<repo>@<commit>``: the
   entry's Hub path in that repo at that 40-hex commit (without ``@<commit>``, the pinned one;
   a branch or tag is refused). Downloaded into the cache, sha256-checked; offline
   (``HF_HUB_OFFLINE=1``) or without network, one line naming the id and the three ways to get
   it (:func:`three_ways`);
4. a locally generated copy ``<cache>/generated/<file>``, and, if there is none and
   ``generate=True``, the generator writes one (the expert runs locally).

A copy in 1 or 2 is used only if its size and sha256 match the manifest (when the manifest knows
them) and the file verifies as a dataset with the right id; a copy that fails is skipped with a
warning and resolution goes on. Generated copies are checked for format and id (their bytes need not
equal the published file: a generation that does not reproduce the published sha256, say from
another CPU's last bits, warns once and is used). When nothing works,
:class:`DatasetNotFoundError` lists every source tried.

Generator hook
--------------
The generator is ``generator(dataset_id: str, path: pathlib.Path, *, progress: bool | None) ->
pathlib.Path``: it writes a complete dataset file for ``dataset_id`` at ``path`` (atomically, e.g.
with :func:`kcpo_gym.data.write_dataset`) and returns the path written; ``progress`` shows a
progress bar (``None``: on a terminal). When the manifest records the published file's
``created`` stamp (and ``$SOURCE_DATE_EPOCH`` is unset), a generator that takes ``created=`` is
passed it, so that a deterministic generation writes the published bytes. It is the callable
registered with :func:`set_generator`,
else the entry point of the group :data:`GENERATOR_GROUP` named after the id's expert
(``boxddp`` -> ``kcpo_gym.experts.generation:generate_dataset``, declared by the kcpo-gym
distribution): the data layer never imports the packages that generate. Two processes generating
the same id are serialised by :func:`kcpo_gym.core.files.file_lock` on the target
(``.<file>.lock``); the second one finds the first one's file and uses it.

The entry point group :data:`POLICY_GROUP` gives, under the dataset's expert name
(``metadata["expert"]["name"]``), a factory ``factory(metadata) -> BasePolicy`` of the policy that
acts like the expert in closed loop (:func:`expert_policy`, used by the Minari export).
"""

from __future__ import annotations

import importlib.metadata
import os
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from kcpo_gym.core.files import file_lock, sha256_file

from . import hub
from .dataset import Dataset, open_dataset
from .download import fetch, remote_url
from .errors import (
    ChecksumError,
    DatasetFormatError,
    DatasetNotFoundError,
    DownloadError,
    GeneratorUnavailableError,
)
from .manifest import DatasetEntry, Manifest, load_manifest
from .schema import dataset_file_name, format_dataset_id, parse_dataset_id

__all__ = [
    "DATA_FAMILIES",
    "family_dataset_id",
    "ENV_HOME",
    "ENV_REMOTE",
    "GENERATOR_GROUP",
    "POLICY_GROUP",
    "DEFAULT_EXPERT",
    "DEFAULT_HORIZONS",
    "Generator",
    "home_dir",
    "cache_dir",
    "generated_dir",
    "shipped_dirs",
    "manifest_path",
    "get_manifest",
    "get_entry",
    "list_datasets",
    "shipped_datasets",
    "default_dataset_ids",
    "dataset_file",
    "local_copies",
    "check_copy",
    "load",
    "download",
    "generate",
    "set_generator",
    "get_generator",
    "expert_policy",
    "default_remote",
    "hub_location",
    "three_ways",
]

ENV_HOME = "KCPO_GYM_HOME"
ENV_REMOTE = "KCPO_GYM_REMOTE"
#: Entry point group of dataset generators, one per expert name of the id grammar.
GENERATOR_GROUP = "kcpo_gym.dataset_generators"
#: Entry point group of closed-loop expert policies, one per ``metadata["expert"]["name"]``.
POLICY_GROUP = "kcpo_gym.dataset_policies"
#: The expert of the default protocol, and its horizons.
DEFAULT_EXPERT = "boxddp"
DEFAULT_HORIZONS: tuple[int, ...] = (10, 20)

#: ``generator(dataset_id, path, *, progress) -> path``: writes ``dataset_id`` at ``path``.
Generator = Callable[..., "Path | str | os.PathLike[str] | None"]

_PACKAGE_DIR = Path(__file__).resolve().parent.parent  # .../kcpo_gym
_generator: Generator | None = None
_manifest_cache: dict[tuple[str, int, int], Manifest] = {}
_sha_cache: dict[tuple[str, int, int], str] = {}


def _entry_points(group: str) -> Sequence[importlib.metadata.EntryPoint]:
    """The installed entry points of ``group`` (a seam for tests)."""
    return tuple(importlib.metadata.entry_points(group=group))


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
    """The package's own dataset folder ``kcpo_gym/_datasets`` when it exists (else ``[]``; the
    repository's ``datasets`` links to it)."""
    folder = _PACKAGE_DIR / "_datasets"
    return [folder] if folder.is_dir() else []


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
    """The dataset ids in the manifest, sorted (shipped or not: see :func:`shipped_datasets`)."""
    return get_manifest(manifest).ids()


def shipped_datasets(manifest: Manifest | str | os.PathLike[str] | None = None) -> list[str]:
    """The ids of the manifest whose file ships with the package (``kcpo_gym/_datasets``), sorted.
    The rest are published (the manifest holds their sha256) but come from a remote or the
    generator: the T=20 sets, kept out of the package so that it stays small (the Hugging Face
    Hub holds their published files: :func:`hub_location`)."""
    m = get_manifest(manifest)
    return [i for i in m.ids() if any((d / m.get(i).file).is_file() for d in shipped_dirs())]


def default_dataset_ids(horizons: Sequence[int] = DEFAULT_HORIZONS) -> list[str]:
    """The ids of the default protocol (seed 0, the Box-DDP expert): every analytic env
    (``system.differentiable``; the physics-engine variants are left out) at each horizon, e.g.
    ``pendulum/boxddp-T10-v0``."""
    from kcpo_gym.envs import env_ids, system  # the env layer sits below data

    return [format_dataset_id(system(e).short_name, h, expert=DEFAULT_EXPERT)
            for h in horizons for e in env_ids() if system(e).differentiable]


#: The data families a policy can learn from (``--data``): ``boxddp``, the paper's T-step
#: Box-DDP plans of T-step problems at random states; ``mpc``, the H-step MPC's plans at the
#: states its closed loop visits (``<env>/mpc-H<H>-T<T>-v0``, H per env as published, every
#: tenth step); ``mpc-dense``, the same episodes with every step kept (``-v1``).
DATA_FAMILIES = ("boxddp", "mpc", "mpc-dense", "mpc-boxes")
#: family -> the end of its published mpc ids after ``-T<T>``.
_MPC_FAMILY_SUFFIXES = {"mpc": "-v0", "mpc-dense": "-v1", "mpc-boxes": "-boxes-v0"}


def family_dataset_id(env_id: str, horizon: int = 10, family: str = "boxddp",
                      manifest: Manifest | str | os.PathLike[str] | None = None) -> str:
    """The dataset of ``family`` that trains policies for ``env_id`` at horizon T: for
    ``boxddp`` ``<env>/boxddp-T<T>-v0``; for ``mpc`` the published ``<env>/mpc-H<H>-T<T>-v0``,
    for ``mpc-dense`` its ``-v1``, for ``mpc-boxes`` the box-randomized
    ``<env>/mpc-H<H>-T<T>-boxes-v0`` (``ValueError`` when none, or several, is published)."""
    from kcpo_gym.envs import system

    if family not in DATA_FAMILIES:
        raise ValueError(f"data family {family!r}: expected one of {', '.join(DATA_FAMILIES)}")
    short = system(env_id).short_name
    if family == "boxddp":
        return format_dataset_id(short, horizon, expert=DEFAULT_EXPERT)
    suffix = f"-T{horizon}{_MPC_FAMILY_SUFFIXES[family]}"
    found = [i for i in list_datasets(manifest)
             if i.startswith(f"{short}/mpc-H") and i.endswith(suffix)]
    if len(found) != 1:
        raise ValueError(f"data family {family}: {len(found) or 'no'} published dataset(s) "
                         f"{short}/mpc-H<H>{suffix} for {system(env_id).env_id}"
                         + (f" ({', '.join(found)})" if found else ""))
    return found[0]


def dataset_file(
    dataset_id: str, manifest: Manifest | str | os.PathLike[str] | None = None
) -> tuple[str, DatasetEntry | None]:
    """``(file name, manifest entry or None)`` of ``dataset_id``: a manifest id, or an id of the
    expert-dataset grammar that no manifest lists. ``ValueError`` listing the known ids for
    anything else."""
    m = get_manifest(manifest)
    if dataset_id in m:
        entry = m.entries[dataset_id]
        return entry.file, entry
    try:
        parse_dataset_id(dataset_id)
    except ValueError:
        known = ", ".join(m.ids()) or "none"
        where = f" (manifest {m.path})" if m.path else ""
        raise ValueError(
            f"unknown dataset id {dataset_id!r}; known ids: {known}{where}; ids outside the "
            "manifest must follow '<env>/boxddp-T<horizon>-v0' or "
            "'<env>/boxddp-T<horizon>-seed<seed>-v0'"
        ) from None
    return dataset_file_name(dataset_id), None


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


def check_copy(path: Path, dataset_id: str, entry: DatasetEntry | None = None) -> str | None:
    """Why the local file ``path`` is not a good copy of ``dataset_id`` (``None`` when it is).

    Checks size and sha256 against ``entry`` (when given and published), then that the file opens
    as a dataset whose ``dataset_id`` is ``dataset_id``.
    """
    try:
        if entry is not None and entry.sha256 is not None:
            size = path.stat().st_size
            if entry.size is not None and size != entry.size:
                return f"size {size} bytes, the manifest says {entry.size}"
            digest = _sha256_cached(path)
            if digest != entry.sha256:
                return f"sha256 {digest} does not match the manifest ({entry.sha256})"
        ds = open_dataset(path)
    except (OSError, DatasetFormatError) as exc:
        return str(exc)
    if ds.dataset_id != dataset_id:
        return f"holds dataset {ds.dataset_id!r}, not {dataset_id!r}"
    return None


def local_copies(
    dataset_id: str, manifest: Manifest | str | os.PathLike[str] | None = None
) -> list[tuple[str, Path]]:
    """``(source, path)`` of every place a copy of ``dataset_id`` may be, in resolution order
    (``cache``, ``shipped`` per directory, ``generated``), whether present or not."""
    file, _ = dataset_file(dataset_id, manifest)
    out = [("cache", cache_dir() / file)]
    out += [("shipped", d / file) for d in shipped_dirs()]
    out.append(("generated", generated_dir() / file))
    return out


# --------------------------------------------------------------------------------------------------
# generator hook


def set_generator(fn: Generator | None) -> Generator | None:
    """Register the dataset generator (``fn(dataset_id, path, *, progress) -> path``) for every
    id; ``None`` restores the entry points of :data:`GENERATOR_GROUP`. Returns the previous
    registration."""
    global _generator
    if fn is not None and not callable(fn):
        raise TypeError(f"set_generator: expected a callable or None, got {type(fn).__name__}")
    previous, _generator = _generator, fn
    return previous


def _load_entry_point(group: str, name: str, what: str) -> Callable[..., Any]:
    found = [ep for ep in _entry_points(group) if ep.name == name]
    if not found:
        raise GeneratorUnavailableError(
            f"no {what} for {name!r}: no entry point {name!r} in the group {group!r} (is kcpo-gym "
            "installed? pip install -e . declares it)"
            + (" and none registered with kcpo_gym.data.set_generator()"
               if group == GENERATOR_GROUP else "")
        )
    fn = found[0].load()  # an import error inside the plugin is not masked
    if not callable(fn):
        raise GeneratorUnavailableError(
            f"no {what} for {name!r}: the entry point {found[0].value!r} is not callable"
        )
    return fn


def get_generator(dataset_id: str | None = None) -> Generator:
    """The generator for ``dataset_id``: the one registered with :func:`set_generator`, else the
    :data:`GENERATOR_GROUP` entry point named after the id's expert (:data:`DEFAULT_EXPERT` when
    ``dataset_id`` is ``None``). :class:`GeneratorUnavailableError` when there is none."""
    if _generator is not None:
        return _generator
    if dataset_id is None:
        name = DEFAULT_EXPERT
    else:
        try:
            name = parse_dataset_id(dataset_id).expert
        except ValueError:
            raise GeneratorUnavailableError(
                f"no dataset generator for {dataset_id!r}: generators produce ids like "
                "'<env>/boxddp-T<horizon>-v0', and none was registered with "
                "kcpo_gym.data.set_generator()"
            ) from None
    return _load_entry_point(GENERATOR_GROUP, name, "dataset generator")


def expert_policy(dataset: Dataset) -> Any:
    """A fresh closed-loop policy (a ``kcpo_gym.policies.BasePolicy``) acting like the expert
    that labelled ``dataset``, from the :data:`POLICY_GROUP` entry point named after
    ``metadata["expert"]["name"]``. :class:`GeneratorUnavailableError` when there is none."""
    name = dataset.metadata["expert"]["name"]
    return _load_entry_point(POLICY_GROUP, name, "closed-loop expert policy")(dataset.metadata)


def generate(
    dataset_id: str,
    path: str | os.PathLike[str] | None = None,
    *,
    progress: bool | None = None,
    manifest: Manifest | str | os.PathLike[str] | None = None,
) -> Path:
    """Run the generator for ``dataset_id`` and verify what it wrote; returns the file's path.

    ``dataset_id``: a manifest id or any id of the expert-dataset grammar. ``path`` defaults to
    ``<cache>/generated/<file>``. An existing file there is regenerated.
    """
    file, _ = dataset_file(dataset_id, manifest)
    target = Path(os.fspath(path)) if path is not None else generated_dir() / file
    return _run_generator(dataset_id, target, progress=progress, reuse=False)


def _run_generator(dataset_id: str, target: Path, *, progress: bool | None,
                   reuse: bool) -> Path:
    """Generate under the target's lock; with ``reuse``, a good file that another process wrote
    meanwhile is taken instead."""
    fn = get_generator(dataset_id)
    try:
        entry: DatasetEntry | None = get_entry(dataset_id)
    except ValueError:
        entry = None
    stamp = {}
    if entry is not None and entry.created is not None and not os.environ.get(
            "SOURCE_DATE_EPOCH") and _takes_created(fn):
        stamp = {"created": entry.created}
    with file_lock(target):
        if reuse and target.is_file() and check_copy(target, dataset_id) is None:
            return target
        result = fn(dataset_id, target, progress=progress, **stamp)
    written = Path(os.fspath(result)) if result is not None else target
    ds = open_dataset(written)
    if ds.dataset_id != dataset_id:
        raise DatasetFormatError(
            f"{written}: the generator wrote dataset {ds.dataset_id!r}, not {dataset_id!r}"
        )
    if stamp and entry is not None and entry.sha256 is not None:
        problem = check_copy(written, dataset_id, entry)
        if problem is not None:
            warnings.warn(
                f"generated {dataset_id!r} is not the published file ({problem}): floats from "
                "another CPU or library can differ in the last bits; this copy is used",
                stacklevel=3)
    return written


def _takes_created(fn: Callable[..., Any]) -> bool:
    """Whether the generator accepts ``created=`` (a keyword, or ``**kwargs``)."""
    import inspect

    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == "created" or p.kind is p.VAR_KEYWORD for p in params)


# --------------------------------------------------------------------------------------------------
# download and load


def hub_location(dataset_id: str, entry: DatasetEntry) -> hub.HubLocation:
    """Where the published file of ``entry`` lives on the Hub: its manifest ``hub`` block, else
    :data:`kcpo_gym.data.hub.DATASET_REPO` at ``<family>/<file>`` (e.g.
    ``boxddp/pendulum_boxddp-T20-v0.h5``), unpinned."""
    if entry.hub is not None:
        return entry.hub
    family = dataset_id.split("/", 1)[1].split("-", 1)[0]
    return hub.HubLocation(hub.DATASET_REPO, f"{family}/{entry.file}", None)


def three_ways(dataset_id: str) -> str:
    """The three ways to get a dataset that is not here, in one line."""
    return (f"get {dataset_id!r} from the Hub (kcpo-gym datasets download {dataset_id}, once the "
            "manifest pins its commit), from a remote (--remote or $KCPO_GYM_REMOTE: "
            "hf://<org>/<repo>@<commit>, https://, file://), or generate it "
            f"(load({dataset_id!r}, generate=True), kcpo-gym datasets generate {dataset_id})")


def _remote_for(entry: DatasetEntry, remote: str | None) -> str | None:
    """The remote to use for ``entry``: ``remote``, ``$KCPO_GYM_REMOTE``, else the Hub when the
    entry's commit is pinned (``hf://``: its location), else ``None``."""
    remote = remote if remote is not None else default_remote()
    if remote:
        return remote
    if entry.hub is not None and entry.hub.commit is not None:
        return f"{hub.SCHEME}datasets/{entry.hub.repo}@{entry.hub.commit}"
    return None


def _hub_download(dataset_id: str, entry: DatasetEntry, remote: str, force: bool) -> Path:
    where = hub.parse_remote(remote)
    loc = hub_location(dataset_id, entry)
    if not where.applies_to("dataset"):
        raise ValueError(f"remote {remote!r}: a {where.repo_type} repo; datasets come from a "
                         "dataset repo (hf://datasets/<org>/<repo>@<commit>)")
    commit = where.revision
    if commit is None:
        if loc.commit is None or where.repo != loc.repo:
            raise ValueError(f"remote {remote!r}: no commit for {dataset_id!r} (the manifest "
                             f"pins none in {where.repo}); name one: "
                             f"hf://{where.repo}@<40-hex commit>")
        commit = loc.commit
    return hub.hub_fetch(where.repo, loc.path, commit, cache_dir() / entry.file,
                         sha256=entry.sha256 or "", size=entry.size, repo_type="dataset",
                         force=force, label=dataset_id)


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

    ``remote`` defaults to ``$KCPO_GYM_REMOTE``, then to the entry's pinned Hub location. An
    ``http(s)://`` or ``file://`` remote serves ``<remote>/<file>``; an ``hf://`` remote the
    entry's Hub path at the remote's (or the pinned) commit. A cached copy with the right
    checksum is reused unless ``force``. Raises ``ValueError`` for an unknown id, a missing
    remote, a branch or tag as a Hub revision or an unpublished dataset (no sha256 in the
    manifest), :class:`ChecksumError` on a mismatch (nothing left under the final name),
    :class:`DownloadError` when the transfer fails (:class:`~kcpo_gym.data.hub.HubUnavailableError`
    offline or without network).
    """
    entry = get_entry(dataset_id, manifest)
    if entry.sha256 is None:
        raise ValueError(
            f"dataset {dataset_id!r} is not published (the manifest has no sha256 for it), so it "
            "cannot be downloaded and verified; generate it instead (generate=True)"
        )
    remote = _remote_for(entry, remote)
    if not remote:
        raise ValueError(
            f"no remote to download {dataset_id!r} from (the manifest pins no Hub commit for it): "
            f"pass remote= (or --remote) or set ${ENV_REMOTE}, e.g. hf://<org>/<repo>@<commit>"
        )
    if hub.is_hub_remote(remote):
        return _hub_download(dataset_id, entry, remote, force)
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

    ``dataset_id``: a manifest id, or any id of the expert-dataset grammar (e.g.
    ``pendulum/boxddp-T7-v0``, ``pendulum/boxddp-T10-seed3-v0``; with ``generate=True`` the
    expert writes it when no copy exists). Returns a :class:`Dataset` whose ``source`` says where
    it came from. Raises ``ValueError`` listing the known ids for an unknown id,
    :class:`ChecksumError` when a download does not match (and ``generate`` is false),
    :class:`DatasetNotFoundError` listing what was tried when no source has it.
    """
    file, entry = dataset_file(dataset_id, manifest)
    tried: list[str] = []

    for source, path in local_copies(dataset_id, manifest)[:-1]:
        if not path.is_file():
            tried.append(f"{source} {path}: not present")
            continue
        problem = check_copy(path, dataset_id, entry)
        if problem is None:
            return open_dataset(path, source=source)
        tried.append(f"{source} {path}: {problem}")
        warnings.warn(f"skipping {source} copy of {dataset_id!r}: {path}: {problem}", stacklevel=2)

    url_base = None if entry is None else _remote_for(entry, remote)
    offline_problem = None
    if entry is None:
        tried.append("remote: not in the manifest (only published ids download)")
    elif url_base and entry.sha256 is None:
        tried.append("remote: not published (no sha256 in the manifest)")
    elif url_base:
        try:
            path = download(dataset_id, url_base, progress=progress, manifest=manifest)
            return open_dataset(path, source="remote")
        except hub.HubUnavailableError as exc:
            offline_problem = str(exc)
            tried.append(f"remote {url_base}: {exc}")
        except (ChecksumError, DownloadError, DatasetFormatError) as exc:
            if not generate:
                raise
            tried.append(f"remote {url_base}: {exc}")
            warnings.warn(f"download of {dataset_id!r} failed, generating it: {exc}", stacklevel=2)
    else:
        tried.append(f"remote: none (pass remote= or set ${ENV_REMOTE}; the manifest pins no Hub "
                     "commit)")

    gen_path = generated_dir() / file
    if gen_path.is_file():
        problem = check_copy(gen_path, dataset_id)
        if problem is None:
            return open_dataset(gen_path, source="generated")
        tried.append(f"generated {gen_path}: {problem}")
        warnings.warn(f"skipping generated copy of {dataset_id!r}: {problem}", stacklevel=2)
    if generate:
        written = _run_generator(dataset_id, gen_path, progress=progress, reuse=True)
        return open_dataset(written, source="generated")
    if offline_problem is not None:
        why = offline_problem.split(": ", 1)[-1]
        raise DatasetNotFoundError(f"dataset {dataset_id!r} is not in the cache and {why}: "
                                   f"{three_ways(dataset_id)}")
    tried.append("generate: not requested (pass generate=True to run the expert locally)")
    raise DatasetNotFoundError(
        f"dataset {dataset_id!r} ({file}) is not available: " + "; ".join(tried)
        + (f"; {three_ways(dataset_id)}" if entry is not None and entry.published else "")
    )
