"""The leaderboard's results layout: the one definition of the run and leaderboard files.

Under an output directory::

    runs/<env-short>__<policy>__T<T>__seed<k>.json      one file per run (below)
    checkpoints/<env-short>__<policy>__T<T>__seed<k>.safetensors
    leaderboard.json, leaderboard.csv, leaderboard.md    the aggregate (kcpo_gym.leaderboard.report)
    figures/*.png

A run file (``format`` ``"kcpo-gym-run"``, ``format_version`` 1)::

    {"format", "format_version", "env_id", "policy", "horizon", "seed", "epochs", "dataset_id",
     "config", "versions": {"kcpo_gym", "torch", "numpy"}, "tracks": [track names],
     "metrics": {name: number or null, ..., "ood_curve": [{"box", "label", "scale", "mse"}]},
     "curves": {"epoch": [...], "train_loss": [...], "val_mse": [...], "val_ood_mse": [...]},
     "checkpoint": "checkpoints/<name>.safetensors"}   (relative to the output directory)

``leaderboard.json`` (``format`` ``"kcpo-gym-leaderboard"``, ``format_version`` 1)::

    {"format", "format_version", "protocol": {...}, "rows": [{"env_id", "policy", "horizon",
     "n_seeds", "metrics": {name: {"mean", "std", "median", "ci95": [lo, hi]}},
     "ood_curve": [{"label", "scale", "box", "mse": {"mean", "std", "median", "ci95"}}]}],
     "reference": [the paper's published rows]}

Every file is written atomically (:mod:`kcpo_gym.core.files`); :func:`read_run` returns a run
only if it validates (so a resumed sweep redoes exactly the runs that are missing or broken).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from kcpo_gym.core.files import write_json
from kcpo_gym.envs import system

__all__ = ["BOARD_FORMAT", "BOARD_VERSION", "RUN_FORMAT", "RUN_VERSION", "SCALAR_METRICS",
           "checkpoint_relpath", "read_run", "run_name", "run_path", "validate_run",
           "write_run"]

RUN_FORMAT, RUN_VERSION = "kcpo-gym-run", 1
BOARD_FORMAT, BOARD_VERSION = "kcpo-gym-leaderboard", 1

#: The per-run scalar metrics the leaderboard aggregates, in table order (a track may leave
#: some out; ``null`` values, e.g. a score with no reference spread, are skipped).
SCALAR_METRICS: tuple[str, ...] = (
    "mse_test", "mse_test_ood", "max_violation",
    "closed_loop_cost_test", "closed_loop_cost_ood",
    "closed_loop_score_test", "closed_loop_score_ood",
    "closed_loop_vs_expert_test", "closed_loop_vs_expert_ood",
    "success_test", "success_ood",
    "mismatch_closed_loop_cost_test", "mismatch_closed_loop_cost_ood",
    "mismatch_closed_loop_score_test", "mismatch_closed_loop_score_ood",
    "inference_ms", "train_s",
)
_CURVE_KEYS = ("epoch", "train_loss", "val_mse", "val_ood_mse")
_REQUIRED = ("format", "format_version", "env_id", "policy", "horizon", "seed", "epochs",
             "dataset_id", "config", "versions", "tracks", "metrics", "curves", "checkpoint")


def run_name(env_id: str, policy: str, horizon: int, seed: int) -> str:
    """``<env-short>__<policy>__T<T>__seed<k>``, e.g. ``pendulum__kcpo__T10__seed0``."""
    return f"{system(env_id).short_name}__{policy}__T{horizon}__seed{seed}"


def run_path(out_dir: str | os.PathLike[str], name: str) -> Path:
    return Path(out_dir) / "runs" / f"{name}.json"


def checkpoint_relpath(name: str) -> str:
    return f"checkpoints/{name}.safetensors"


def _finite_or_null(value: Any, where: str) -> None:
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where}: expected a number or null, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{where}: not finite ({value!r}); store null with a reason instead")


def validate_run(run: Any, expect: dict[str, Any] | None = None) -> dict[str, Any]:
    """Check a run object against the layout above (and, when given, that ``env_id``,
    ``policy``, ``horizon``, ``seed``, ``epochs``, ``dataset_id``, ``config`` and ``tracks``
    equal ``expect``'s). Returns it; ``ValueError`` naming the field otherwise."""
    if not isinstance(run, dict):
        raise ValueError("run: expected a JSON object")
    missing = [k for k in _REQUIRED if k not in run]
    if missing:
        raise ValueError(f"run: missing field(s) {', '.join(missing)}")
    if run["format"] != RUN_FORMAT:
        raise ValueError(f"format: expected {RUN_FORMAT!r}, got {run['format']!r}")
    if not isinstance(run["format_version"], int) or run["format_version"] > RUN_VERSION:
        raise ValueError(f"format_version {run['format_version']!r} is not supported "
                         f"(this reader reads {RUN_VERSION})")
    metrics = run["metrics"]
    if not isinstance(metrics, dict):
        raise ValueError("metrics: expected an object")
    for key, value in metrics.items():
        if key == "ood_curve":
            if not isinstance(value, list):
                raise ValueError("metrics.ood_curve: expected a list")
            for i, point in enumerate(value):
                if not isinstance(point, dict) or {"box", "label", "mse"} - set(point):
                    raise ValueError(f"metrics.ood_curve[{i}]: expected box, label and mse")
                _finite_or_null(point["mse"], f"metrics.ood_curve[{i}].mse")
        elif key.endswith("_reason"):
            if not isinstance(value, str):
                raise ValueError(f"metrics.{key}: expected a string")
        else:
            _finite_or_null(value, f"metrics.{key}")
    curves = run["curves"]
    if not isinstance(curves, dict) or set(_CURVE_KEYS) - set(curves):
        raise ValueError(f"curves: expected the keys {', '.join(_CURVE_KEYS)}")
    lengths = {len(curves[k]) for k in _CURVE_KEYS}
    if len(lengths) != 1 or lengths != {run["epochs"]}:
        raise ValueError(f"curves: expected {run['epochs']} entries per curve, got {lengths}")
    if expect is not None:
        for key, value in expect.items():
            if run.get(key) != value:
                raise ValueError(f"{key}: the run has {run.get(key)!r}, the sweep wants {value!r}")
    return run


def write_run(path: str | os.PathLike[str], run: dict[str, Any]) -> Path:
    """Validate and atomically write a run file."""
    validate_run(run)
    return write_json(path, run)


def read_run(path: str | os.PathLike[str], expect: dict[str, Any] | None = None
             ) -> dict[str, Any] | None:
    """The run stored at ``path`` if it exists and validates (against ``expect``), else None."""
    try:
        with open(path, encoding="utf-8") as fh:
            run = json.load(fh)
        return validate_run(run, expect)
    except (OSError, ValueError):
        return None
