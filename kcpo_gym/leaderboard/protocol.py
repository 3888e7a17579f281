"""The protocol of one leaderboard run (env, policy, seed), the same on every executor.

1. ``policies.make(policy, env, horizon, seed, **config)``;
2. ``policies.fit`` on the ``train`` split of ``<env>/boxddp-T<T>-v0`` with the in-dist box for
   ``epochs`` epochs (the val / val_ood curves are recorded; no model selection) — or, for a
   ``zoo`` run, the shipped checkpoint of (policy, env) as it is (seed 0, the zoo's epochs);
3. the sweep's tracks (:mod:`~kcpo_gym.leaderboard.tracks`) on the final model;
4. the run file (:mod:`~kcpo_gym.leaderboard.schema`) and the checkpoint, returned as
   ``(run, checkpoint bytes)`` so that any executor (a process pool, a Ray cluster whose workers
   have their own disks) hands them to the driver, which writes both atomically.

A run that raises (a plug-in's bug, a NaN in training) is a result too: :func:`execute_run`
returns a run with ``"status": "failed"`` and the error (:func:`failed_run`), and no checkpoint.

One torch thread per run: results do not depend on the executor or the machine's core count.
"""

from __future__ import annotations

import math
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from kcpo_gym.core.platform import platform_info, versions
from kcpo_gym.leaderboard.schema import (
    METRICS_VERSION,
    RUN_FORMAT,
    RUN_VERSION,
    checkpoint_relpath,
    run_name,
)

__all__ = ["RunSpec", "execute_run", "failed_run"]


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep."""

    env_id: str
    policy: str
    seed: int
    epochs: int
    horizon: int
    dataset_id: str
    tracks: tuple[str, ...]
    config: dict[str, Any] = field(default_factory=dict)
    #: the dataset file's sha256 and the policy's full config (constructor defaults resolved);
    #: set by the driver (:func:`kcpo_gym.leaderboard.run`) and part of the identity
    dataset_sha256: str | None = None
    resolved_config: dict[str, Any] | None = None
    #: ``trained`` (make + fit) or ``zoo`` (the shipped checkpoint of (policy, env), no training)
    source: str = "trained"
    #: the data budget: train on the first K train episodes of a receding-horizon dataset
    #: (None: the whole train split)
    train_episodes: int | None = None
    #: the minibatch size of ``fit`` (100: the paper's; the dense preset's is larger)
    batch_size: int = 100
    #: the OOD-curve dataset of the ``ood_curve`` track (the family's curve,
    #: :func:`~kcpo_gym.experts.ood_curve.family_ood_curve_id`) and its sha256; set by the
    #: driver, None when the sweep runs no ``ood_curve`` track
    ood_curve_dataset_id: str | None = None
    ood_curve_sha256: str | None = None

    @property
    def name(self) -> str:
        """``<env-short>__<policy>__T<T>__seed<k>`` (the run file's stem)."""
        return run_name(self.env_id, self.policy, self.horizon, self.seed)

    def identity(self) -> dict[str, Any]:
        """The run identity (:data:`~kcpo_gym.leaderboard.schema.IDENTITY_FIELDS`): what a
        stored run must match to be reused by a resumed sweep or a ``--baseline``."""
        return {"env_id": self.env_id, "policy": self.policy,
                "config": self.config if self.resolved_config is None else self.resolved_config,
                "horizon": self.horizon, "epochs": self.epochs, "seed": self.seed,
                "dataset_id": self.dataset_id, "dataset_sha256": self.dataset_sha256,
                "train_episodes": self.train_episodes, "batch_size": self.batch_size,
                "ood_curve_dataset_id": self.ood_curve_dataset_id,
                "ood_curve_sha256": self.ood_curve_sha256,
                "tracks": list(self.tracks), "metrics_version": METRICS_VERSION,
                "source": self.source}


def _run_record(spec: RunSpec, status: str) -> dict[str, Any]:
    return {"format": RUN_FORMAT, "format_version": RUN_VERSION, "status": status,
            **spec.identity(), "versions": versions(), "platform": platform_info()}


def failed_run(spec: RunSpec, error: BaseException | str,
               curves: dict[str, list[Any]] | None = None) -> dict[str, Any]:
    """The run file of a run that raised: ``status`` ``"failed"``, ``error`` (type and message,
    and the last lines of the traceback), no metrics, no checkpoint."""
    if isinstance(error, BaseException):
        tail = "".join(traceback.format_exception(error)[-3:]).strip()
        error = f"{type(error).__name__}: {error}\n{tail}"
    empty = {k: [] for k in ("epoch", "train_loss", "val_mse", "val_ood_mse")}
    return {**_run_record(spec, "failed"), "error": str(error), "metrics": {},
            "curves": curves or empty, "checkpoint": None}


def execute_run(spec: RunSpec) -> tuple[dict[str, Any], bytes | None]:
    """Train and score one run (see the module docstring); returns ``(run, checkpoint)``, or
    ``(failed run, None)`` when it raises."""
    try:
        return _execute(spec)
    except Exception as exc:  # noqa: BLE001 - a run's failure is its result
        return failed_run(spec, exc), None


def _finite(metrics: dict[str, Any]) -> dict[str, Any]:
    """Non-finite scalar metrics as null with a reason (a run file holds no NaN or inf)."""
    out = dict(metrics)
    for key, value in metrics.items():
        if isinstance(value, float) and not math.isfinite(value):
            out[key] = None
            out.setdefault(f"{key}_reason", f"not finite ({value})")
    return out


def _execute(spec: RunSpec) -> tuple[dict[str, Any], bytes]:
    from kcpo_gym import policies
    from kcpo_gym.data import load
    from kcpo_gym.leaderboard.tracks import TRACKS, EvalContext

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        record = _run_record(spec, "ok")  # the platform as the run sees it (one torch thread)
        dataset = load(spec.dataset_id)
        start = time.perf_counter()
        if spec.source == "zoo":
            policy = policies.load_pretrained(spec.policy, spec.env_id, horizon=spec.horizon)
            history: list[dict[str, Any]] = []
        else:
            policy = policies.make(spec.policy, spec.env_id, horizon=spec.horizon,
                                   seed=spec.seed, **spec.config)
            history = policies.fit(policy, dataset, epochs=spec.epochs, seed=spec.seed,
                                   progress=False, train_episodes=spec.train_episodes,
                                   batch_size=spec.batch_size)
        train_s = time.perf_counter() - start
        context = EvalContext(spec.env_id, spec.horizon, dataset)
        metrics: dict[str, Any] = {}
        for name in spec.tracks:
            track = TRACKS[name]
            if track.applies_to(spec.env_id):
                metrics.update(track.evaluate(policy, context))
        if spec.source == "trained":
            metrics["train_s"] = train_s
        if "imitation" in spec.tracks and "ood_curve_max_violation" in metrics:
            metrics["max_violation"] = max(metrics["max_violation"],
                                           metrics.pop("ood_curve_max_violation"))
        if "closed_loop_max_violation" in metrics and "closed_loop_curve_max_violation" in metrics:
            metrics["closed_loop_max_violation"] = max(
                metrics["closed_loop_max_violation"],
                metrics.pop("closed_loop_curve_max_violation"))
        with tempfile.TemporaryDirectory(prefix="kcpo-gym-run-") as tmp:
            path = policy.save(Path(tmp) / "checkpoint.safetensors")
            checkpoint = path.read_bytes()
    finally:
        torch.set_num_threads(threads)
    run = {
        **record,
        "config": policy.config,
        "metrics": _finite(metrics),
        "curves": {key: [row[key] for row in history]
                   for key in ("epoch", "train_loss", "val_mse", "val_ood_mse")},
        "checkpoint": checkpoint_relpath(spec.name),
    }
    return run, checkpoint
