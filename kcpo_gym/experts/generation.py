"""Expert-dataset generation by the SPEC §4 protocol, resumable, deterministic for its seed.

Protocol (per env, ``seed`` 0, horizon T=10 by default): one ``numpy.random.default_rng(seed)``
draws 1000 train, then 100 val, then 100 test initial states (Reacher: and goals) from the env's
sampler; the Box-DDP expert plans all three with the in-dist bounds; ``val_ood``/``test_ood`` reuse
the val/test initial states with the OOD bounds. Horizon, counts and bounds are parameters.

Dataset ids: ``<short name>/boxddp-T<T>-v0``, e.g. ``pendulum/boxddp-T10-v0``.

Resuming: plans are solved in chunks (elements are independent, so chunking does not change any
number) and each finished chunk is saved atomically under ``<path>.parts/``, keyed by a hash of
the generation parameters. A killed run started again reuses the finished chunks; the parts folder
is removed once the dataset file has been written (atomically) and verified.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from kcpo_gym.envs import env_ids, system
from kcpo_gym.experts.box_ddp_expert import BoxDDPExpert

DATASET_VERSION = 0
DEFAULT_COUNTS = {"train": 1000, "val": 100, "test": 100}
_ID_RE = re.compile(r"^(?P<env>[a-z0-9-]+)/boxddp-T(?P<T>[1-9][0-9]*)-v(?P<v>[0-9]+)$")


def dataset_id_for(env_id: str, horizon: int = 10) -> str:
    """``"KCPO/Pendulum-v0", 10`` -> ``"pendulum/boxddp-T10-v0"``."""
    return f"{system(env_id).short_name}/boxddp-T{horizon}-v{DATASET_VERSION}"


def parse_dataset_id(dataset_id: str) -> tuple[str, int]:
    """``"pendulum/boxddp-T10-v0"`` -> (env id, horizon). ValueError for other ids."""
    m = _ID_RE.match(dataset_id) if isinstance(dataset_id, str) else None
    if m is None or int(m["v"]) != DATASET_VERSION:
        raise ValueError(f"dataset_id {dataset_id!r} is not a Box-DDP expert dataset id "
                         f"('<env>/boxddp-T<horizon>-v{DATASET_VERSION}')")
    for env_id in env_ids():
        if system(env_id).short_name == m["env"]:
            return env_id, int(m["T"])
    raise ValueError(f"dataset_id {dataset_id!r}: unknown env {m['env']!r}")


def default_dataset_ids(horizons: Sequence[int] = (10, 20)) -> list[str]:
    """The published ids: every env at T=10 and T=20."""
    return [dataset_id_for(e, h) for h in horizons for e in env_ids()]


def draw_initial_states(env_id: str, seed: int = 0, counts: dict[str, int] | None = None
                        ) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """split -> (x_init [N, n], goal [N, n] or None), drawn train, val, test in that order."""
    sys = system(env_id)
    rng = np.random.default_rng(seed)
    out = {}
    for split, n in (counts or DEFAULT_COUNTS).items():
        drawn = sys.sample_initial_states(n, rng)
        out[split] = (drawn[0], drawn[1]) if sys.goal_conditioned else (drawn, None)
    return out


def _plan_requests(env_id: str, seed: int, counts: dict[str, int], bounds_in_dist, bounds_ood):
    """The (split, x_init, goal, lo, hi) to plan: in-dist splits, then their OOD twins."""
    sys = system(env_id)
    m = sys.n_ctrl
    states = draw_initial_states(env_id, seed, counts)
    boxes = {"in": bounds_in_dist or sys.bounds_in_dist, "ood": bounds_ood or sys.bounds_ood}
    requests = []
    for split, (x0, goal) in states.items():
        requests.append((split, x0, goal, boxes["in"]))
        if split in ("val", "test"):
            requests.append((f"{split}_ood", x0, goal, boxes["ood"]))
    out = []
    for split, x0, goal, (lo, hi) in requests:
        N = x0.shape[0]
        lo = np.broadcast_to(np.asarray(lo, np.float64), (m,))
        hi = np.broadcast_to(np.asarray(hi, np.float64), (m,))
        out.append((split, x0, goal, np.tile(lo, (N, 1)), np.tile(hi, (N, 1))))
    return out


def _save_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def generate_splits(env_id: str, horizon: int = 10, seed: int = 0,
                    counts: dict[str, int] | None = None, bounds_in_dist=None, bounds_ood=None,
                    expert: BoxDDPExpert | None = None, chunk_size: int = 400,
                    parts_dir: str | os.PathLike | None = None, progress: bool = True
                    ) -> dict[str, dict[str, np.ndarray]]:
    """Plan every split of the protocol; returns {split: {field: array}} in the schema's fields.

    ``parts_dir``: where finished chunks are checkpointed (resume); None keeps nothing.
    """
    counts = dict(DEFAULT_COUNTS if counts is None else counts)
    expert = expert or BoxDDPExpert(env_id, horizon=horizon)
    if expert.horizon != horizon or expert.env_id != system(env_id).env_id:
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
    with tqdm(total=total, desc=f"{system(env_id).short_name} T={horizon}", unit="plan",
              disable=not progress, leave=False) as bar:
        for split, x0, goal, lo, hi in requests:
            chunks = []
            for k, start in enumerate(range(0, x0.shape[0], chunk_size)):
                sl = slice(start, start + chunk_size)
                part = None if parts is None else parts / f"{split}-{k:04d}.npz"
                if part is not None and part.exists():
                    with np.load(part) as z:
                        chunks.append({f: z[f] for f in z.files})
                else:
                    sol = expert.plan(x0[sl], lo[sl], hi[sl], None if goal is None else goal[sl])
                    chunk = {"x": sol.x.detach().numpy(), "u": sol.u.detach().numpy(),
                             "cost": sol.cost.detach().numpy(),
                             "converged": sol.converged.numpy().astype(bool),
                             "iterations": sol.iterations.numpy().astype(np.int64)}
                    if part is not None:
                        _save_npz_atomic(part, chunk)
                    chunks.append(chunk)
                bar.update(x0[sl].shape[0])
            arrays = {f: np.concatenate([c[f] for c in chunks]) for f in chunks[0]}
            # the plan's controls lie in the box by construction; remove float round-off
            arrays["u"] = np.clip(arrays["u"], lo[:, None], hi[:, None])
            fields = {"x_init": x0, "u_lower": lo, "u_upper": hi}
            if goal is not None:
                fields["goal"] = goal
            out[split] = {**fields, **arrays}
    return out


def generation_metadata(dataset_id: str, expert: BoxDDPExpert, seed: int) -> dict[str, Any]:
    return {"dataset_id": dataset_id, "env_id": expert.env_id, "horizon": expert.horizon,
            "seed": seed, "expert": {"name": expert.name, "parameters": expert.parameters}}


def generate_dataset(dataset_id: str, path: str | os.PathLike, *, seed: int = 0,
                     counts: dict[str, int] | None = None, progress: bool = True,
                     created: str | None = None) -> Path:
    """The generator hook of :mod:`kcpo_gym.data.registry`: write ``dataset_id`` at ``path``.

    Atomic (written to a temporary name, renamed) and resumable (see the module docstring).
    """
    from kcpo_gym.data import open_dataset, write_dataset

    env_id, horizon = parse_dataset_id(dataset_id)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    parts_dir = path.with_name(path.name + ".parts")
    expert = BoxDDPExpert(env_id, horizon=horizon)
    splits = generate_splits(env_id, horizon, seed, counts, expert=expert, parts_dir=parts_dir,
                             progress=progress)
    meta = generation_metadata(dataset_id, expert, seed)
    if created is not None:
        meta["created"] = created
    write_dataset(path, splits, meta)
    with open_dataset(path):
        pass  # verifies what was written
    shutil.rmtree(parts_dir, ignore_errors=True)
    return path
