"""``evaluate``: the metrics of one checkpoint, by the leaderboard's definitions.

Imitation MSE on the checkpoint's dataset (``test`` and ``test_ood``), the largest bound
violation, and the closed loop (:func:`~kcpo_gym.leaderboard.metrics.closed_loop_metrics`) in its
own env or a declared twin (``kcpo-gym evaluate CHECKPOINT --env ENV``).
"""

from __future__ import annotations

import math
import os
from typing import Any

__all__ = ["evaluate", "json_safe"]


def evaluate(checkpoint: str | os.PathLike[str], env_id: str | None = None,
             closed_loop: bool = True, data: str | None = None) -> dict:
    """The metrics of a checkpoint: imitation MSE on the ``test`` and ``test_ood`` splits of
    its dataset (or of the ``data`` family's dataset for its env), the largest bound
    violation, and (``closed_loop``) the closed-loop track — costs, scores, success, the
    diverged episodes — in ``env_id``: the policy's own env (default) or a declared twin."""
    from kcpo_gym.data import load
    from kcpo_gym.data.registry import family_dataset_id
    from kcpo_gym.leaderboard.metrics import imitation_metrics
    from kcpo_gym.leaderboard.tracks import closed_loop_scores
    from kcpo_gym.policies.checkpoint import load as load_policy

    policy = load_policy(checkpoint)
    target = policy.env_id if env_id is None else policy.check_env(env_id)
    if data is not None:
        dataset_id = family_dataset_id(policy.env_id, policy.horizon, data)
    else:
        dataset_id = policy.dataset_id or family_dataset_id(policy.env_id, policy.horizon)
    dataset = load(dataset_id)
    result = {"checkpoint": str(checkpoint), "policy": policy.name, "trained_env_id":
              policy.env_id, "env_id": target, "horizon": policy.horizon,
              "dataset_id": dataset_id, "metrics": imitation_metrics(policy, dataset)}
    if closed_loop:
        result["metrics"].update(closed_loop_scores(policy, target, dataset))
    return result


def json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as None (JSON has no inf)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    return value
