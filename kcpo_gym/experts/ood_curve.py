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

**The curve of a data family.** A run is scored on the curve of the expert that made its data
(:func:`family_ood_curve_id`): a ``boxddp`` run on ``<env>/oodcurve-T<T>-v0`` above; an ``mpc``
run (``<env>/mpc-H<H>-T<T>-v<k>``) on ``<env>/oodcurve-H<H>-T<T>-v<k>``: the states of the
``test`` split of that dataset (all of them: 200 of a v0 set, 2,000 of a dense v1 set; a sample
of them made the scale-1 MSE drift from ``mse_test`` by 2× either way, the policies' errors being
heavy-tailed), each labelled by that H-step MPC
(:func:`kcpo_gym.experts.mpc.mpc_settings`: its tolerance and iteration cap) under every box,
warm-started from the state's own certified plan clipped into the box, an uncertified plan
re-solved as the MPC re-solves its own (:func:`kcpo_gym.experts.mpc.certified_plans`). ``u`` holds
the plan's first T controls and ``u_plan`` the whole plan, so that at scale 1 the curve's labels
are the dataset's own (re-solved only where a v0 label fails today's certificate) and its MSE
is of the size of the run's ``mse_test``.

**Recipe.** A curve records its solver and certificate in its ``expert`` parameters, and
:func:`generate_ood_curve_dataset` reads them from there: a published id is made from its
manifest entry's parameters (written back unchanged); absent keys mean the version that wrote
the file (:data:`kcpo_gym.experts.generation.ABSENT_PARAMETERS`,
:data:`kcpo_gym.experts.mpc.ABSENT_CURVE_PARAMETERS`). A curve made by the retired torch solver
(every published one) is re-certified, not generated again
(:func:`kcpo_gym.experts.generation.check_regenerable`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from kcpo_gym.data.schema import format_dataset_id, parse_dataset_id
from kcpo_gym.envs import canonical_env_id, system
from kcpo_gym.experts.box_ddp_expert import BoxDDPExpert
from kcpo_gym.experts.generation import (
    ABSENT_PARAMETERS,
    DEFAULT_COUNTS,
    SOLVER,
    check_regenerable,
    draw_initial_states,
    expert_from_parameters,
    published_parameters,
)

__all__ = ["CURVE_SCALES", "EXPERT_NAME", "certify_labels", "closed_loop_curve_boxes",
           "family_ood_curve_id", "generate_ood_curve_dataset", "ood_curve_boxes",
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


def closed_loop_curve_boxes(env_id: str) -> list[dict[str, Any]]:
    """The boxes of the closed-loop OOD curve: the symmetric ``s × (in-dist box)`` of
    :func:`ood_curve_boxes`, ``s ∈`` :data:`CURVE_SCALES` (no asymmetric ones)."""
    return [b for b in ood_curve_boxes(env_id) if b["scale"] is not None]


def ood_curve_dataset_id(env_id: str, horizon: int = 10) -> str:
    """``"KCPO/Pendulum-v0", 10`` -> ``"pendulum/oodcurve-T10-v0"``."""
    return format_dataset_id(system(env_id).short_name, horizon, expert=EXPERT_NAME)


def family_ood_curve_id(dataset_id: str) -> str:
    """The OOD-curve dataset that scores a run trained on ``dataset_id``, labelled by the expert
    that made it: ``"pendulum/boxddp-T10-v0"`` -> ``"pendulum/oodcurve-T10-v0"``,
    ``"pendulum/mpc-H40-T10-v1"`` -> ``"pendulum/oodcurve-H40-T10-v1"``; the box-randomized
    ``"pendulum/mpc-H40-T10-boxes-v0"`` (the MPC, noise and starts of the dense set) -> the dense
    set's curve ``"pendulum/oodcurve-H40-T10-v1"``."""
    from kcpo_gym.experts.mpc import DENSE_VERSION
    from kcpo_gym.experts.mpc import EXPERT_NAME as MPC_NAME

    name = parse_dataset_id(dataset_id)
    if name.expert == MPC_NAME:
        version = DENSE_VERSION if name.variant is not None else name.version
        return format_dataset_id(name.env, name.horizon, name.seed, expert=EXPERT_NAME,
                                 version=version, plan_horizon=name.plan_horizon)
    if name.expert == EXPERT_NAME:
        raise ValueError(f"dataset_id {dataset_id!r} is itself an OOD-curve dataset")
    return format_dataset_id(name.env, name.horizon, expert=EXPERT_NAME)


def _boxed(boxes: list[dict[str, Any]], N: int) -> tuple[np.ndarray, np.ndarray]:
    """The per-sample bounds of ``N`` states under every box in turn: ``lo, hi [len·N, m]``."""
    lo = np.concatenate([np.tile(b["lower"], (N, 1)) for b in boxes])
    hi = np.concatenate([np.tile(b["upper"], (N, 1)) for b in boxes])
    return lo, hi


def _mpc_curve_split(env_id: str, plan_horizon: int, horizon: int, seed: int, version: int,
                     boxes: list[dict[str, Any]], progress: bool | None,
                     recorded: dict[str, Any] | None = None
                     ) -> tuple[dict[str, np.ndarray], dict[str, Any], str]:
    """The curve split of the mpc family (module docstring): ``(split, expert parameters,
    source dataset id)``; ``recorded``: the recipe's parameters (None: today's)."""
    from kcpo_gym.data import load
    from kcpo_gym.experts.mpc import (
        certified_plans,
        mpc_dataset_id,
        mpc_parameters,
        recipe_from_parameters,
    )

    source = mpc_dataset_id(env_id, plan_horizon, horizon, seed, version=version)
    test = load(source, generate=True, progress=progress)["test"]
    src = {k: np.asarray(test[k]) for k in test}
    N = src["x_init"].shape[0]
    lo, hi = _boxed(boxes, N)
    xs = np.tile(np.array(src["x_init"]), (len(boxes), 1))
    goals = np.tile(np.array(src["goal"]), (len(boxes), 1)) if "goal" in src else None
    warm = np.tile(np.array(src["u_plan"]), (len(boxes), 1, 1))
    warm = np.clip(warm, lo[:, None], hi[:, None])
    if recorded is None:
        mpc = mpc_parameters(env_id, plan_horizon, horizon, seed)
        recorded = {"horizon": plan_horizon, "label_horizon": horizon,
                    **{k: mpc[k] for k in ("tol", "max_iter", "decrease_tol", "certificate",
                                           "retry_max_iter", "retry_continuations", "solver")
                       if k in mpc},
                    "warm_start": "the state's certified plan in the source dataset, clipped "
                                  "into the box; uncertified plans re-solved as the MPC's own"}
    elif recorded.get("horizon", plan_horizon) != plan_horizon:
        raise ValueError(f"parameters: horizon {recorded['horizon']!r} is not {plan_horizon}")
    sol, _ = certified_plans(env_id, plan_horizon, xs, lo, hi, goals, warm,
                             # "states": a curve's absent keys (ABSENT_CURVE_PARAMETERS)
                             recipe=recipe_from_parameters({**recorded, "states": source}))
    u_plan = np.clip(sol["u"], lo[:, None], hi[:, None])
    split = {"x_init": xs, "u_lower": lo, "u_upper": hi, "x": sol["x"][:, :horizon + 1],
             "u": np.ascontiguousarray(u_plan[:, :horizon]), "u_plan": u_plan,
             "cost": sol["cost"], "converged": sol["converged"],
             "iterations": sol["iterations"],
             "episode": np.tile(np.array(src["episode"]), len(boxes)),
             "t": np.tile(np.array(src["t"]), len(boxes))}
    if goals is not None:
        split["goal"] = goals
    return split, dict(recorded), source


def generate_ood_curve_dataset(dataset_id: str, path: str | os.PathLike, *,
                               parameters: dict[str, Any] | None = None,
                               progress: bool | None = True, created: str | None = None
                               ) -> Path:
    """Write the OOD-curve dataset ``dataset_id`` at ``path`` (``progress`` is accepted for the
    generator interface; one batched plan has nothing to show). ``parameters``: the recipe as
    a curve records it (module docstring), written back unchanged; default the published
    file's, else today's. Atomic: concurrent writers each write the same complete file;
    :func:`kcpo_gym.data.load` also serialises them under its lock on the target); returns
    ``path``."""
    from kcpo_gym.data import open_dataset, write_dataset

    name = parse_dataset_id(dataset_id)
    if name.expert != EXPERT_NAME or name.variant is not None or \
            name.version not in ((0,) if name.plan_horizon is None else (0, 1)):
        raise ValueError(f"dataset_id {dataset_id!r} is not an OOD-curve dataset id "
                         f"('<env>/{EXPERT_NAME}-T<T>-v0', '<env>/{EXPERT_NAME}-H<H>-T<T>-v0' "
                         "or its dense -v1)")
    env_id = canonical_env_id(name.env)
    boxes = ood_curve_boxes(env_id)
    path = Path(path)
    meta: dict[str, Any] = {"dataset_id": dataset_id, "env_id": env_id,
                            "horizon": name.horizon, "seed": name.seed}
    recorded = parameters if parameters is not None else published_parameters(dataset_id)
    if recorded is not None:  # (a curve's absent solver: the retired one, as a dataset's)
        check_regenerable(dataset_id, recorded.get("solver", ABSENT_PARAMETERS["solver"]))
    if name.plan_horizon is not None:
        split, params, source = _mpc_curve_split(env_id, name.plan_horizon, name.horizon,
                                                 name.seed, name.version, boxes, progress,
                                                 recorded)
        meta["plan_horizon"] = name.plan_horizon
        expert_name = "mpc"
    else:
        x0, goal = draw_initial_states(env_id, name.seed, DEFAULT_COUNTS)["test"]
        lo, hi = _boxed(boxes, x0.shape[0])
        xs = np.tile(x0, (len(boxes), 1))
        goals = None if goal is None else np.tile(goal, (len(boxes), 1))
        expert = BoxDDPExpert(env_id, horizon=name.horizon) if recorded is None else \
            expert_from_parameters(env_id, name.horizon, recorded)
        sol = expert.plan(xs, lo, hi, goals)
        split = {"x_init": xs, "u_lower": lo, "u_upper": hi,
                 "x": sol.x.numpy(), "u": np.clip(sol.u.numpy(), lo[:, None], hi[:, None]),
                 "cost": sol.cost.numpy(), "converged": sol.converged.numpy(),
                 "iterations": sol.iterations.numpy()}
        if goals is not None:
            split["goal"] = goals
        source = format_dataset_id(name.env, name.horizon, name.seed)
        params = {**expert.parameters, "solver": SOLVER} if recorded is None else dict(recorded)
        expert_name = expert.name
    if recorded is None:
        params.update(boxes=[b["label"] for b in boxes], states=f"the test split of {source}")
    meta["expert"] = {"name": expert_name, "parameters": params}
    if created is not None:
        meta["created"] = created
    write_dataset(path, {"test": split}, meta)
    open_dataset(path).load_all().close()
    return path


def certify_labels(metadata: dict[str, Any], split: dict[str, np.ndarray]
                   ) -> dict[str, np.ndarray]:
    """The re-solve of a curve's stored labels (the ``certify`` hook of
    :mod:`kcpo_gym.data.verify`), by the expert that made them: the MPC's for an
    ``oodcurve-H<H>`` curve (:func:`kcpo_gym.experts.mpc.certify_labels`), else the Box-DDP
    expert's (:func:`kcpo_gym.experts.generation.certify_labels`)."""
    if metadata.get("plan_horizon") is not None:
        from kcpo_gym.experts.mpc import certify_labels as certify_mpc

        return certify_mpc(metadata, split)
    from kcpo_gym.experts.generation import certify_labels as certify_boxddp

    return certify_boxddp(metadata, split)


generate_ood_curve_dataset.certify = certify_labels  # type: ignore[attr-defined]
