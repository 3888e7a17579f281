"""The protocol of one leaderboard run (env, policy, seed), the same on every executor.

1. ``policies.make(policy, env, horizon, seed, **config)``;
2. ``policies.fit`` on the ``train`` split of ``<env>/boxddp-T<T>-v0`` with the in-dist box for
   ``epochs`` epochs (the val / val_ood curves are recorded; no model selection);
3. the sweep's tracks (:mod:`~kcpo_gym.leaderboard.tracks`) on the final model;
4. the run file (:mod:`~kcpo_gym.leaderboard.schema`) and the checkpoint, returned as
   ``(run, checkpoint bytes)`` so that any executor (a process pool, a Ray cluster whose workers
   have their own disks) hands them to the driver, which writes both atomically.

One torch thread per run: results do not depend on the executor or the machine's core count.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kcpo_gym.leaderboard.schema import RUN_FORMAT, RUN_VERSION, checkpoint_relpath, run_name

__all__ = ["RunSpec", "execute_run"]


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

    @property
    def name(self) -> str:
        """``<env-short>__<policy>__T<T>__seed<k>`` (the run file's stem)."""
        return run_name(self.env_id, self.policy, self.horizon, self.seed)

    def identity(self) -> dict[str, Any]:
        """The fields a stored run must match to be reused by a resumed sweep."""
        return {"env_id": self.env_id, "policy": self.policy, "horizon": self.horizon,
                "seed": self.seed, "epochs": self.epochs, "dataset_id": self.dataset_id,
                "tracks": list(self.tracks)}


def _versions() -> dict[str, str]:
    from kcpo_gym import __version__

    return {"kcpo_gym": __version__, "torch": torch.__version__, "numpy": np.__version__}


def execute_run(spec: RunSpec) -> tuple[dict[str, Any], bytes]:
    """Train and score one run (see the module docstring); returns ``(run, checkpoint)``."""
    from kcpo_gym import policies
    from kcpo_gym.data import load
    from kcpo_gym.leaderboard.tracks import TRACKS, EvalContext

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        dataset = load(spec.dataset_id)
        policy = policies.make(spec.policy, spec.env_id, horizon=spec.horizon, seed=spec.seed,
                               **spec.config)
        start = time.perf_counter()
        history = policies.fit(policy, dataset, epochs=spec.epochs, seed=spec.seed,
                               progress=False)
        train_s = time.perf_counter() - start
        context = EvalContext(spec.env_id, spec.horizon, dataset)
        metrics: dict[str, Any] = {}
        for name in spec.tracks:
            track = TRACKS[name]
            if track.applies_to(spec.env_id):
                metrics.update(track.evaluate(policy, context))
        metrics["train_s"] = train_s
        if "imitation" in spec.tracks and "ood_curve_max_violation" in metrics:
            metrics["max_violation"] = max(metrics["max_violation"],
                                           metrics.pop("ood_curve_max_violation"))
        with tempfile.TemporaryDirectory(prefix="kcpo-gym-run-") as tmp:
            path = policy.save(Path(tmp) / "checkpoint.safetensors")
            checkpoint = path.read_bytes()
    finally:
        torch.set_num_threads(threads)
    run = {
        "format": RUN_FORMAT, "format_version": RUN_VERSION,
        **spec.identity(),
        "config": policy.config,
        "versions": _versions(),
        "metrics": metrics,
        "curves": {key: [row[key] for row in history]
                   for key in ("epoch", "train_loss", "val_mse", "val_ood_mse")},
        "checkpoint": checkpoint_relpath(spec.name),
    }
    return run, checkpoint
