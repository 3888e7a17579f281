"""Expert-dataset generation by the default protocol, resumable, deterministic for its seed.

Protocol (per env, seed 0, horizon T=10 by default): one ``numpy.random.default_rng(seed)``
draws 1000 train, then 100 val, then 100 test initial states (Reacher: and goals) from the env's
sampler; the Box-DDP expert plans all three with the in-dist bounds; ``val_ood``/``test_ood`` reuse
the val/test initial states with the OOD bounds. Horizon, seed, counts and bounds are parameters.

Dataset ids follow the one grammar of :mod:`kcpo_gym.data.schema`: ``<env>/boxddp-T<T>-v0`` for
seed 0 (``pendulum/boxddp-T10-v0``, the published ids), ``<env>/boxddp-T<T>-seed<k>-v0`` for seed
k (file ``pendulum_boxddp-T10-seed3-v0.h5``). The id is the whole request: :func:`generate_dataset`
reads the env, horizon and seed from it.

Plugging in: the kcpo-gym distribution declares :func:`generate_dataset` as the entry point
``boxddp`` of the group ``kcpo_gym.dataset_generators`` (and
:meth:`kcpo_gym.policies.ExpertPolicy.from_dataset_metadata` as ``BoxDDPExpert`` of
``kcpo_gym.dataset_policies``); :mod:`kcpo_gym.data.registry` finds them there, so the data layer
never imports this package.

Recipe: a file records it in its ``expert`` parameters (the solver, the certificate's ``tol``,
``max_iter`` and ``decrease_tol``, the split counts), and :func:`generate_dataset` reads it from
there (:func:`expert_from_parameters`): a published id is generated from its manifest entry's
parameters (:func:`published_parameters`), written back unchanged, so that it regenerates as it
was made. A key that an older file lacks means the version that wrote it
(:data:`ABSENT_PARAMETERS`); new files record every key. A recipe of the retired torch solver
(:data:`RETIRED_SOLVER`: every published file of this generator) is not run again
(:func:`check_regenerable`: download the published file; ``verify`` re-certifies it).

Resuming and concurrency: plans are solved in chunks (elements are independent, so chunking does
not change any number) and each finished chunk is written atomically (fsynced, renamed; see
:mod:`kcpo_gym.core.files`) under ``<path>.parts/<key>/``, keyed by a hash of the generation
parameters. A run holds :func:`kcpo_gym.core.files.file_lock` on ``<path>.parts`` (the lock file
``.<name>.parts.lock`` stays beside the dataset), so two processes generating the same file take
turns instead of sharing the parts folder. A killed run started again reuses the finished chunks
(a chunk that cannot be read is solved again); the parts folder is removed once the dataset file
has been written (atomically) and verified.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import warnings
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from kcpo_gym.core.files import atomic_path, file_lock
from kcpo_gym.data.registry import default_dataset_ids as _registry_default_ids
from kcpo_gym.data.schema import SPLITS, format_dataset_id, parse_dataset_id
from kcpo_gym.envs import canonical_env_id, system
from kcpo_gym.experts.box_ddp_expert import BoxDDPExpert

__all__ = ["ABSENT_PARAMETERS", "DATASET_VERSION", "DEFAULT_COUNTS", "EXPERT_NAME",
           "RETIRED_SOLVER", "SOLVER", "SOLVERS", "certify_labels", "check_regenerable",
           "dataset_id_for", "default_dataset_ids", "draw_initial_states",
           "expert_from_parameters", "generate_dataset", "generate_splits",
           "generation_metadata", "published_parameters", "resolve_dataset_id",
           "write_verified"]

#: The ``-v<k>`` of the ids this generator writes, and the expert part of their name.
DATASET_VERSION = 0
EXPERT_NAME = "boxddp"
DEFAULT_COUNTS = {"train": 1000, "val": 100, "test": 100}
_CHUNK_FIELDS = ("x", "u", "cost", "converged", "iterations")
#: The package's one Box-DDP as a recipe names it (:func:`kcpo_gym.control.compiled_box_ddp`,
#: the same function as :func:`kcpo_gym.control.box_ddp`): what every new file records.
SOLVER = "kcpo_gym.control.compiled_box_ddp"
#: The retired torch Box-DDP as the recipes of the files it made name it (or by recording no
#: ``solver``): every published boxddp, oodcurve and mpc v0/v1 file and the shipped boxddp files.
#: It is no longer in the package (``tests/torch_box_ddp.py`` keeps it as the tests' oracle):
#: such files are checked by re-certifying their labels under the one solver's certificate
#: (``kcpo-gym datasets verify``), and their recipes are not run again
#: (:func:`check_regenerable`): the one solver would write other bits under their ids.
RETIRED_SOLVER = "kcpo_gym.control.box_ddp"
#: The solvers a recorded recipe may name.
SOLVERS: tuple[str, ...] = (RETIRED_SOLVER, SOLVER)
#: What a key that a recorded file's ``expert`` parameters lack means: the value of the version
#: that wrote it. ``decrease_tol`` absent: None, the residual-only certificate (every published
#: boxddp and oodcurve-T file); ``solver`` absent: :data:`RETIRED_SOLVER`. (``counts`` absent:
#: the protocol's :data:`DEFAULT_COUNTS`, 1000/100/100 in every published file.)
ABSENT_PARAMETERS: dict[str, Any] = {"decrease_tol": None, "solver": RETIRED_SOLVER}


def check_regenerable(dataset_id: str, solver: str) -> None:
    """:class:`~kcpo_gym.data.GeneratorUnavailableError` (one line, naming the command that
    fetches the published file) when a recipe's ``solver`` is :data:`RETIRED_SOLVER`: the
    generators run only the one solver, and running an old recipe with it would give other
    bits under the same id."""
    if solver == RETIRED_SOLVER:
        from kcpo_gym.data import GeneratorUnavailableError

        raise GeneratorUnavailableError(
            f"{dataset_id}: its recipe names the retired torch Box-DDP ({RETIRED_SOLVER}), "
            "whose bits the one solver does not reproduce, so it is not generated again; "
            f"fetch the published file: kcpo-gym datasets download {dataset_id} "
            "(kcpo-gym datasets verify re-certifies its labels)")


def published_parameters(dataset_id: str) -> dict[str, Any] | None:
    """The ``expert`` parameters of ``dataset_id``'s published file (its manifest entry has a
    sha256), or None: the generators make a published id from its own recorded recipe."""
    from kcpo_gym.data import get_entry

    try:
        entry = get_entry(dataset_id)
    except (ValueError, OSError):
        return None
    if not entry.published or "parameters" not in entry.expert:
        return None
    return dict(entry.expert["parameters"])


def _protocol_order(counts: dict[str, int]) -> dict[str, int]:
    """``counts`` in the protocol's draw order (train, val, test; a recorded JSON sorts them)."""
    return {k: int(counts[k]) for k in SPLITS if k in counts}


def expert_from_parameters(env_id: str, horizon: int, parameters: dict[str, Any]
                           ) -> BoxDDPExpert:
    """The Box-DDP expert that a file's recorded ``expert`` parameters describe (``tol``,
    ``max_iter``, ``decrease_tol``; absent keys by :data:`ABSENT_PARAMETERS`), planning with
    the one solver whichever of :data:`SOLVERS` the recipe names (the certificate is the same).
    ``ValueError`` naming ``parameters`` for another solver, horizon or a missing key."""
    if not isinstance(parameters, dict):
        raise TypeError(f"parameters must be a dict, got {type(parameters).__name__}")
    missing = [k for k in ("tol", "max_iter") if k not in parameters]
    if missing:
        raise ValueError(f"parameters: the Box-DDP recipe needs {missing}")
    solver = parameters.get("solver", ABSENT_PARAMETERS["solver"])
    if solver not in SOLVERS:
        raise ValueError(f"parameters: solver {solver!r} is not one this generator knows "
                         f"({', '.join(map(repr, SOLVERS))})")
    if parameters.get("horizon", horizon) != horizon:
        raise ValueError(f"parameters: horizon {parameters['horizon']!r} is not {horizon}")
    dec = parameters.get("decrease_tol", ABSENT_PARAMETERS["decrease_tol"])
    return BoxDDPExpert(env_id, horizon=horizon, tol=parameters["tol"],
                        max_iter=parameters["max_iter"], decrease_tol=dec)


def dataset_id_for(env_id: str, horizon: int = 10, seed: int = 0) -> str:
    """``"KCPO/Pendulum-v0", 10`` -> ``"pendulum/boxddp-T10-v0"``; ``seed=3`` ->
    ``"pendulum/boxddp-T10-seed3-v0"``."""
    return format_dataset_id(system(env_id).short_name, horizon, seed, expert=EXPERT_NAME,
                             version=DATASET_VERSION)


def resolve_dataset_id(dataset_id: str) -> tuple[str, int, int]:
    """``"pendulum/boxddp-T10-seed3-v0"`` -> ``("KCPO/Pendulum-v0", 10, 3)`` (env id, horizon,
    seed). ``ValueError`` naming ``dataset_id`` for ids this generator does not write."""
    name = parse_dataset_id(dataset_id)
    if name.expert != EXPERT_NAME or name.version != DATASET_VERSION or name.variant:
        raise ValueError(f"dataset_id {dataset_id!r}: this generator writes "
                         f"'<env>/{EXPERT_NAME}-T<horizon>[-seed<k>]-v{DATASET_VERSION}' ids")
    try:
        env_id = canonical_env_id(name.env)
    except ValueError as exc:
        raise ValueError(f"dataset_id {dataset_id!r}: {exc}") from None
    return env_id, name.horizon, name.seed


def default_dataset_ids(horizons: Sequence[int] = (10, 20)) -> list[str]:
    """The published ids: every env at T=10 and T=20, seed 0 (see
    :func:`kcpo_gym.data.registry.default_dataset_ids`)."""
    return _registry_default_ids(horizons)


def draw_initial_states(env_id: str, seed: int = 0, counts: dict[str, int] | None = None
                        ) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """split -> (x_init [N, n], goal [N, n] or None), drawn train, val, test in that order."""
    env_system = system(env_id)
    rng = np.random.default_rng(seed)
    out = {}
    for split, n in (counts or DEFAULT_COUNTS).items():
        drawn = env_system.sample_initial_states(n, rng)
        out[split] = (drawn[0], drawn[1]) if env_system.goal_conditioned else (drawn, None)
    return out


def _plan_requests(env_id: str, seed: int, counts: dict[str, int], bounds_in_dist, bounds_ood):
    """The (split, x_init [N, n], goal or None, lo [N, m], hi [N, m]) to plan: in-dist splits,
    then their OOD twins."""
    env_system = system(env_id)
    states = draw_initial_states(env_id, seed, counts)
    boxes = {"in": bounds_in_dist or env_system.bounds_in_dist,
             "ood": bounds_ood or env_system.bounds_ood}
    out = []
    for split, (x0, goal) in states.items():
        twins = [(split, "in")] + ([(f"{split}_ood", "ood")] if split in ("val", "test") else [])
        for name, box in twins:
            lo, hi = env_system.check_box(*boxes[box], shape=(x0.shape[0],),
                                          name=f"bounds_{'in_dist' if box == 'in' else 'ood'}")
            out.append((name, x0, goal, lo, hi))
    return out


def _save_chunk(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with atomic_path(path, suffix=".npz") as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def _load_chunk(path: Path, n: int, horizon: int, n_state: int, n_ctrl: int
                ) -> dict[str, np.ndarray] | None:
    """A finished chunk of ``n`` plans, or None when it is missing or unreadable."""
    want = {"x": (n, horizon + 1, n_state), "u": (n, horizon, n_ctrl), "cost": (n,),
            "converged": (n,), "iterations": (n,)}
    try:
        with np.load(path) as z:
            chunk = {f: z[f] for f in _CHUNK_FIELDS}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    if any(chunk[f].shape != shape for f, shape in want.items()):
        return None
    return chunk


def generate_splits(env_id: str, horizon: int = 10, seed: int = 0,
                    counts: dict[str, int] | None = None, bounds_in_dist=None, bounds_ood=None,
                    expert: BoxDDPExpert | None = None, chunk_size: int = 400,
                    parts_dir: str | os.PathLike | None = None, progress: bool | None = True
                    ) -> dict[str, dict[str, np.ndarray]]:
    """Plan every split of the protocol; returns {split: {field: array}} in the schema's fields.

    ``parts_dir``: where finished chunks are checkpointed (resume); None keeps nothing. The
    caller serialises processes that share a ``parts_dir`` (:func:`generate_dataset` locks it).
    ``progress``: a bar (None: on a terminal).
    """
    counts = dict(DEFAULT_COUNTS if counts is None else counts)
    env_system = system(env_id)
    expert = expert or BoxDDPExpert(env_id, horizon=horizon)
    if expert.horizon != horizon or expert.env_id != env_system.env_id:
        raise ValueError("expert's env or horizon differs from the requested one")
    requests = _plan_requests(env_id, seed, counts, bounds_in_dist, bounds_ood)
    key = hashlib.sha256(json.dumps({
        "env": expert.env_id, "seed": seed, "counts": counts, "expert": expert.parameters,
        "bounds": [[r[3][:1].tolist(), r[4][:1].tolist()] for r in requests],
        "chunk": chunk_size}, sort_keys=True).encode()).hexdigest()[:16]
    parts = None
    if parts_dir is not None:
        parts = Path(parts_dir) / key
        parts.mkdir(parents=True, exist_ok=True)
    total = sum(r[1].shape[0] for r in requests)
    out: dict[str, dict[str, np.ndarray]] = {}
    with tqdm(total=total, desc=f"{env_system.short_name} T={horizon}", unit="plan",
              disable=None if progress is None else not progress, leave=False) as bar:
        for split, x0, goal, lo, hi in requests:
            chunks = []
            for k, start in enumerate(range(0, x0.shape[0], chunk_size)):
                sl = slice(start, start + chunk_size)
                n = x0[sl].shape[0]
                part = None if parts is None else parts / f"{split}-{k:04d}.npz"
                chunk = None if part is None or not part.exists() else _load_chunk(
                    part, n, horizon, env_system.n_state, env_system.n_ctrl)
                if chunk is None:
                    sol = expert.plan(x0[sl], lo[sl], hi[sl], None if goal is None else goal[sl])
                    chunk = {"x": sol.x.detach().numpy(), "u": sol.u.detach().numpy(),
                             "cost": sol.cost.detach().numpy(),
                             "converged": sol.converged.numpy().astype(bool),
                             "iterations": sol.iterations.numpy().astype(np.int64)}
                    if part is not None:
                        _save_chunk(part, chunk)
                chunks.append(chunk)
                bar.update(n)
            arrays = {f: np.concatenate([c[f] for c in chunks]) for f in _CHUNK_FIELDS}
            # the plan's controls lie in the box by construction; remove float round-off
            arrays["u"] = np.clip(arrays["u"], lo[:, None], hi[:, None])
            fields = {"x_init": x0, "u_lower": lo, "u_upper": hi}
            if goal is not None:
                fields["goal"] = goal
            out[split] = {**fields, **arrays}
    return out


def generation_metadata(dataset_id: str, expert: BoxDDPExpert, seed: int) -> dict[str, Any]:
    """The root attributes of a generated dataset (``created`` and the version are added by the
    writer)."""
    return {"dataset_id": dataset_id, "env_id": expert.env_id, "horizon": expert.horizon,
            "seed": seed, "expert": {"name": expert.name, "parameters": expert.parameters}}


def generate_dataset(dataset_id: str, path: str | os.PathLike, *,
                     counts: dict[str, int] | None = None,
                     parameters: dict[str, Any] | None = None, progress: bool | None = True,
                     created: str | None = None) -> Path:
    """The registry's generator: write ``dataset_id`` (env, horizon and seed from the id) at
    ``path``; returns ``path``.

    Atomic (the file appears complete or not at all), resumable and safe for concurrent calls
    on one path (see the module docstring). ``parameters``: the recipe as a file records it
    (module docstring), written back unchanged; default the published file's, else today's
    (the env's expert, :data:`DEFAULT_COUNTS`). ``counts``: the in-dist split sizes (default
    the recipe's; other ones are recorded); ``created``: the time stamp to record (default now,
    or ``$SOURCE_DATE_EPOCH``); ``progress``: a bar (None: on a terminal).
    """
    env_id, horizon, seed = resolve_dataset_id(dataset_id)
    path = Path(path)
    parts_dir = path.with_name(path.name + ".parts")
    params = parameters if parameters is not None else published_parameters(dataset_id)
    if params is None:
        expert = BoxDDPExpert(env_id, horizon=horizon)
        params = {**expert.parameters, "solver": SOLVER,
                  "counts": dict(DEFAULT_COUNTS if counts is None else counts)}
    else:
        expert = expert_from_parameters(env_id, horizon, params)
        check_regenerable(dataset_id, params.get("solver", ABSENT_PARAMETERS["solver"]))
        params = dict(params)
    recorded = _protocol_order(params.get("counts", DEFAULT_COUNTS))
    if counts is not None and _protocol_order(counts) != recorded:
        params["counts"] = recorded = _protocol_order(counts)
    meta = {**generation_metadata(dataset_id, expert, seed),
            "expert": {"name": expert.name, "parameters": params}}
    with file_lock(parts_dir):
        splits = generate_splits(env_id, horizon, seed, dict(recorded), expert=expert,
                                 parts_dir=parts_dir, progress=progress)
        write_verified(path, splits, meta, parts_dir, created)
    return path


def write_verified(path: Path, splits: dict[str, dict[str, np.ndarray]], meta: dict[str, Any],
                   parts_dir: Path, created: str | None = None) -> None:
    """The end of a generation (called under the lock of ``parts_dir``): write ``splits``
    ({split: {field: array}}) and the root attributes ``meta`` (with ``created`` when given)
    at ``path`` atomically, read the file back through the verifying reader, then remove the
    resume checkpoints in ``parts_dir``."""
    from kcpo_gym.data import open_dataset, write_dataset

    if created is not None:
        meta = {**meta, "created": created}
    write_dataset(path, splits, meta)
    open_dataset(path).load_all().close()  # verifies what was written
    shutil.rmtree(parts_dir, ignore_errors=True)


def certify_labels(metadata: dict[str, Any], split: dict[str, np.ndarray]
                   ) -> dict[str, np.ndarray]:
    """The re-solve of a Box-DDP file's stored labels (the ``certify`` hook of
    :mod:`kcpo_gym.data.verify`): each plan ``u [N, T, m]`` of ``split`` (x_init, u_lower,
    u_upper, goal) warm-started from itself, by the expert its recorded parameters describe
    (:func:`expert_from_parameters`); ``{"cost", "converged", "iterations"}`` ([N] each; zero
    iterations where the certificate holds at the stored plan)."""
    expert = expert_from_parameters(metadata["env_id"], int(metadata["horizon"]),
                                    metadata["expert"]["parameters"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # counted by the caller
        sol = expert.plan(split["x_init"], split["u_lower"], split["u_upper"], split.get("goal"),
                          u_init=split["u"])
    return {"cost": sol.cost.detach().numpy(), "converged": sol.converged.numpy().astype(bool),
            "iterations": sol.iterations.numpy()}


generate_dataset.certify = certify_labels  # type: ignore[attr-defined]
