"""The OOD-curve datasets: expert labels on a sweep of boxes, for the leaderboard's OOD curve.

``<env>/oodcurve-T<T>-v0`` (e.g. ``pendulum/oodcurve-T10-v0``) holds one split, ``test``: the
test initial states (and goals) of the default protocol (the ``test`` split of
``<env>/boxddp-T<T>-v0``: same seed, same draws), each planned by the Box-DDP expert under every
box of :func:`ood_curve_boxes` — ``s × (in-dist box)`` for ``s ∈ {1.0, 0.8, 0.6, 0.5, 0.4,
0.3}``, then the in-dist box with its lower bound shrunk to 25%, then with its upper bound shrunk
to 25%. The bounds are stored per sample (the schema needs nothing new); samples come box by
box, in that order. The file is written by :func:`generate_ood_curve_dataset`, the
``oodcurve`` entry point of the ``kcpo_gym.dataset_generators`` group, so
``kcpo_gym.data.load(id, generate=True)`` builds (or finds the published copy of) it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from kcpo_gym.data.schema import format_dataset_id, parse_dataset_id
from kcpo_gym.envs import canonical_env_id, system
from kcpo_gym.experts.box_ddp_expert import BoxDDPExpert
from kcpo_gym.experts.generation import DEFAULT_COUNTS, draw_initial_states

__all__ = ["CURVE_SCALES", "EXPERT_NAME", "generate_ood_curve_dataset", "ood_curve_boxes",
           "ood_curve_dataset_id"]

EXPERT_NAME = "oodcurve"
CURVE_SCALES = (1.0, 0.8, 0.6, 0.5, 0.4, 0.3)
ASYMMETRIC_SHRINK = 0.25


def ood_curve_boxes(env_id: str) -> list[dict[str, Any]]:
    """The swept boxes of ``env_id``: ``{"label", "scale", "lower" [m], "upper" [m]}``, the
    scaled in-dist boxes first, then the two asymmetric ones (``scale`` None)."""
    lo, hi = system(env_id).bounds_in_dist
    boxes = [{"label": f"{s:g}x", "scale": s, "lower": (s * lo).tolist(),
              "upper": (s * hi).tolist()} for s in CURVE_SCALES]
    shrink = ASYMMETRIC_SHRINK
    boxes.append({"label": f"lower {shrink:.0%}", "scale": None,
                  "lower": (shrink * lo).tolist(), "upper": hi.tolist()})
    boxes.append({"label": f"upper {shrink:.0%}", "scale": None,
                  "lower": lo.tolist(), "upper": (shrink * hi).tolist()})
    return boxes


def ood_curve_dataset_id(env_id: str, horizon: int = 10) -> str:
    """``"KCPO/Pendulum-v0", 10`` -> ``"pendulum/oodcurve-T10-v0"``."""
    return format_dataset_id(system(env_id).short_name, horizon, expert=EXPERT_NAME)


def generate_ood_curve_dataset(dataset_id: str, path: str | os.PathLike, *,
                               progress: bool | None = True, created: str | None = None
                               ) -> Path:
    """Write the OOD-curve dataset ``dataset_id`` at ``path`` (``progress`` is accepted for the
    generator interface; one batched plan has nothing to show). Atomic: concurrent writers
    each write the same complete file; :func:`kcpo_gym.data.load` also serialises them under
    its lock on the target); returns ``path``."""
    from kcpo_gym.data import open_dataset, write_dataset

    name = parse_dataset_id(dataset_id)
    if name.expert != EXPERT_NAME:
        raise ValueError(f"dataset_id {dataset_id!r} is not an OOD-curve dataset id "
                         f"('<env>/{EXPERT_NAME}-T<T>-v0')")
    env_id = canonical_env_id(name.env)
    x0, goal = draw_initial_states(env_id, name.seed, DEFAULT_COUNTS)["test"]
    boxes = ood_curve_boxes(env_id)
    N = x0.shape[0]
    lo = np.concatenate([np.tile(b["lower"], (N, 1)) for b in boxes])
    hi = np.concatenate([np.tile(b["upper"], (N, 1)) for b in boxes])
    xs = np.tile(x0, (len(boxes), 1))
    goals = None if goal is None else np.tile(goal, (len(boxes), 1))
    expert = BoxDDPExpert(env_id, horizon=name.horizon)
    path = Path(path)
    sol = expert.plan(xs, lo, hi, goals)
    split = {"x_init": xs, "u_lower": lo, "u_upper": hi,
             "x": sol.x.numpy(), "u": np.clip(sol.u.numpy(), lo[:, None], hi[:, None]),
             "cost": sol.cost.numpy(), "converged": sol.converged.numpy(),
             "iterations": sol.iterations.numpy()}
    if goals is not None:
        split["goal"] = goals
    source = format_dataset_id(name.env, name.horizon, name.seed)
    params = dict(expert.parameters, boxes=[b["label"] for b in boxes],
                  states=f"the test split of {source}")
    meta = {"dataset_id": dataset_id, "env_id": env_id, "horizon": name.horizon,
            "seed": name.seed, "expert": {"name": expert.name, "parameters": params}}
    if created is not None:
        meta["created"] = created
    write_dataset(path, {"test": split}, meta)
    open_dataset(path).load_all().close()
    return path
