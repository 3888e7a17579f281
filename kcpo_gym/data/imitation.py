"""Imitation metrics: how closely a policy's plans match a dataset's expert labels.

Defined here, below :mod:`kcpo_gym.policies` (whose training reports the val MSE) and
:mod:`kcpo_gym.leaderboard` (whose imitation track scores them), so that neither imports the other.

* ``mse_<split>`` = mean of ``(u_policy − u_expert)²`` over all ``N·T·m`` elements of the split,
  ``u_policy = policy.plan(x_init, u_lower, u_upper, goal)`` (:func:`imitation_mse`);
* ``max_violation`` = the largest amount by which any planned control leaves its box, over the
  splits scored (:func:`max_violation`; 0.0 for every kcpo-gym policy).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

__all__ = ["as_numpy", "imitation_metrics", "imitation_mse", "max_violation", "plan_split"]


def as_numpy(a: Any) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        return a.detach().cpu().double().numpy()
    return np.asarray(a, dtype=np.float64)


def plan_split(policy: Any, split: Mapping[str, Any]) -> np.ndarray:
    """``policy.plan`` on a whole split (no gradient): ``u [N, T, m]`` float64 numpy."""
    goal = split["goal"] if "goal" in split else None
    args = [torch.from_numpy(np.array(split[k], dtype=np.float64))  # a copy: may be read-only
            for k in ("x_init", "u_lower", "u_upper")]
    with torch.no_grad():
        u = policy.plan(*args, None if goal is None else
                        torch.from_numpy(np.array(goal, dtype=np.float64)))
    return as_numpy(u)


def imitation_mse(u_policy: Any, u_expert: Any) -> float:
    """Mean of ``(u_policy − u_expert)²`` over all elements (``[N, T, m]`` each)."""
    a, b = as_numpy(u_policy), as_numpy(u_expert)
    if a.shape != b.shape:
        raise ValueError(f"u_policy {list(a.shape)} and u_expert {list(b.shape)} differ in shape")
    return float(np.mean((a - b) ** 2))


def max_violation(u: Any, u_lower: Any, u_upper: Any) -> float:
    """The largest ``max(lo − u, u − hi, 0)`` over all elements: ``u [N, T, m]``, bounds
    ``[N, m]`` (or ``[N, T, m]``), compared in float64."""
    u = as_numpy(u)
    lo, hi = as_numpy(u_lower), as_numpy(u_upper)
    if lo.ndim == u.ndim - 1:
        lo, hi = lo[:, None], hi[:, None]
    return float(max(0.0, float(np.max(lo - u)), float(np.max(u - hi))))


def imitation_metrics(policy: Any, dataset: Mapping[str, Mapping[str, Any]],
                      splits: tuple[str, ...] = ("test", "test_ood")) -> dict[str, float]:
    """``mse_<split>`` for each split and ``max_violation`` over them all."""
    out: dict[str, float] = {}
    worst = 0.0
    for name in splits:
        s = dataset[name]
        u = plan_split(policy, s)
        out[f"mse_{name}"] = imitation_mse(u, s["u"])
        worst = max(worst, max_violation(u, s["u_lower"], s["u_upper"]))
    out["max_violation"] = worst
    return out
