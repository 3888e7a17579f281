"""Receding-horizon (MPC) expert datasets: ``<env>/mpc-H<H>-T<T>[-seed<k>]-v0``, the dense
``-v1`` and the box-randomized ``-boxes-v0``.

The default protocol (:mod:`kcpo_gym.experts.generation`) labels each initial state with the
T-step plan of a T-step problem, a myopic planner. This family labels the states that a
long-horizon controller visits with what that controller does: the H-step Box-DDP MPC
(:class:`kcpo_gym.policies.ExpertPolicy` with ``horizon=H``; rebuilt from a file by
``ExpertPolicy.from_dataset_metadata``). The id is the whole request: env, H, T and seed come from
it (``H >= 2T``, checked by the id grammar of :mod:`kcpo_gym.data.schema`); every other number is
a module constant recorded in the file's ``expert`` parameters.

Protocol
--------
* **Episodes** (:data:`EPISODES`): train 100, val 20, test 20 under the env's in-dist box, val_ood
  20, test_ood 20 under its OOD box; each split runs its own episodes.
* **Starts**: split ``k`` (its index in :data:`kcpo_gym.data.schema.SPLITS`: train 0, val 1, test
  2, val_ood 3, test_ood 4) draws its episodes' initial states (Reacher: and goals) from the env's
  sampler with ``numpy.random.default_rng([seed, k, 0])``.
* **Controller**: at every step the H-step Box-DDP expert (:class:`BoxDDPExpert`, tolerance,
  iteration cap and decrease bound :func:`mpc_settings`) plans from the true float64 state,
  warm-started from the
  previous plan shifted by one step (its last control repeated; step 0 starts from zeros). A
  plan that is not certified is solved again from zeros with :data:`RETRY_MAX_ITER` iterations,
  then, while still uncertified, continued from its best plan so far (up to
  :data:`RETRY_CONTINUATIONS` times, each :data:`RETRY_MAX_ITER` iterations); the certified
  (else the cheapest) plan is kept and ``iterations`` counts every attempt.
* **Certificate**: a plan is certified when its scaled projected-gradient residual is at most
  ``tol`` *and* one more full Box-DDP step predicts a decrease of at most :data:`DECREASE_TOL`
  (cost units, hence at most ``DECREASE_TOL·max(1, |J|)``; ``decrease_tol`` of
  :func:`kcpo_gym.control.box_ddp`). The residual alone does not bound the decrease where the
  controls of a long horizon are strongly coupled: a published v0 label (pendulum test_ood
  sample 19, t = 0, J = 0.0326, residual 2.8e-6 ≤ tol) is lowered by 1.1e-3 by one more step. So
  no bounded descent from a label lowers its H-step cost by more than 1e-4·max(1, |J|)
  (``tests/test_mpc_certificate.py`` checks every label of a small set with L-BFGS-B inside the
  box, ``benchmarks/mpc_label_check.py`` the published ones). The published v0 files were
  written before the decrease test (their ``expert`` parameters have no ``decrease_tol``);
  regenerating them now gives the better labels, not their bytes.
* **DART noise** on the executed control only: ``u_t = clip(u_plan[0] + σ ⊙ z_t, lo, hi)`` with
  ``σ = NOISE · (hi − lo)`` (10% of the box width) and ``z_t = default_rng([seed, k, 1,
  t]).standard_normal((B_k, m))`` for split ``k``'s ``B_k`` episodes at step ``t``; the next state
  is ``system.dynamics(x_t, u_t)``. The label is always the clean plan.
* **Kept steps**: ``t = 0, KEEP, 2·KEEP, … < steps`` (:data:`KEEP` = 10, ``steps`` the env's
  episode length, 100): ten samples per episode, the start always among them. The episodes are
  run up to their last kept step.
* **Batch**: all episodes of all splits are stepped together as one batch (the solver's elements
  are independent: each has its own box, scales and stopping test).

Solver
------
Every step is planned by the package's one Box-DDP (compiled) through
:func:`kcpo_gym.experts.label.label`; new files record it as :data:`COMPILED_SOLVER`. The
published v0 and v1 files were made by the retired torch Box-DDP (their recipes predate the
``solver`` key, and an absent ``solver`` means it,
:data:`~kcpo_gym.experts.generation.RETIRED_SOLVER`): the same algorithm, certificate and
re-solve rule, plans equal to round-off, not bit for bit. So their labels are re-certified under
their recorded certificate by the one solver (:func:`certify_labels`), and their recipes are not
run again (:func:`~kcpo_gym.experts.generation.check_regenerable`: download the published file).

Box-randomized variant (``-boxes-v0``, docs/datasets.md)
------------------------------------------------
The protocol above with :data:`BOXES_EPISODES` (train 200, the others 40 each), every step kept
and each episode under its own box (:func:`episode_boxes`): split ``k``'s boxes are
:func:`kcpo_gym.envs.box_families.draw_boxes` ``(env, BOX_FAMILIES[split], B_k,
seed=len(SPLITS)·seed + k)``, the ``train`` family (s ~ U[0.5, 1.0] per side and control) for
train, val and test, ``shrunk`` (s ~ U[0.3, 0.45]) for val_ood and test_ood. The starts: the
first :data:`EPISODES` of each split are the plain protocol's (``start_episodes``; the v1 sets'
starts), the rest drawn from ``default_rng([seed, k, 0, 1])`` (:func:`split_starts`). The DART σ
is a fraction of each episode's own box width; the solver the compiled one.

Labels (the schema of :mod:`kcpo_gym.data.schema` with the plan fields): ``x_init`` the visited
state, ``u_plan [N, H, m]`` the certified H-step plan, ``u = u_plan[:, :T]``, ``x [N, T+1, n]``
the states its first T controls predict, ``cost`` the H-step plan's cost (Σ_{t<H} c(x_t, u_t) +
the state part of c at x_H), ``converged``/``iterations`` of that H-step solve, ``episode`` the
episode's number in its split and ``t`` its step. The root attributes add ``plan_horizon`` = H,
``unconverged_plans`` and ``retried_plans`` (counted over every planned step, kept or not).

Recipe
------
A file records its whole recipe in its ``expert`` parameters (:func:`mpc_parameters`: the solver,
the certificate's ``tol``, ``max_iter`` and ``decrease_tol``, the re-solves, episodes, steps,
kept steps, noise, seed), and the generator reads it from there (:func:`recipe_from_parameters`
-> :class:`MPCRecipe`): a published id is generated from its manifest entry's parameters, so a v0
file regenerates as v0, whatever the module's constants are today. A key that an older file lacks
means the version that wrote it, mapped explicitly by :data:`ABSENT_PARAMETERS`. New files record
every key.

Generation is deterministic for its recipe (``kcpo-gym datasets verify --regenerate``
regenerates and compares) and resumable: the run checkpoints its batch state atomically under
``<path>.parts/<key>/`` after every kept step (under :func:`kcpo_gym.core.files.file_lock`, as
the default protocol), and a killed run started again continues from there bit for bit.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from kcpo_gym.core.files import atomic_path, file_lock
from kcpo_gym.data.schema import OOD_SPLITS, SPLITS, format_dataset_id, parse_dataset_id
from kcpo_gym.envs import canonical_env_id, system
from kcpo_gym.envs.box_families import draw_boxes
from kcpo_gym.experts.box_ddp_expert import BoxDDPExpert
from kcpo_gym.experts.generation import (
    RETIRED_SOLVER,
    SOLVER,
    SOLVERS,
    check_regenerable,
    published_parameters,
    write_verified,
)

__all__ = ["ABSENT_CURVE_PARAMETERS", "ABSENT_PARAMETERS", "BOXES_EPISODES", "BOXES_VARIANT",
           "BOX_FAMILIES", "COMPILED_SOLVER", "DATASET_VERSION", "DECREASE_TOL",
           "DENSE_VERSION", "EPISODES", "EXPERT_NAME", "KEEP", "MPCRecipe", "MPC_HORIZONS",
           "NOISE", "RETRY_CONTINUATIONS", "RETRY_MAX_ITER", "SOLVERS", "certified_plans",
           "certify_labels", "current_recipe", "episode_boxes", "executed_controls",
           "generate_mpc_dataset", "mpc_dataset_id", "mpc_dataset_ids", "mpc_experts",
           "mpc_parameters", "mpc_settings", "noise_draw", "recipe_from_parameters",
           "resolve_mpc_dataset_id", "run_mpc_episodes", "split_starts", "version_keep"]

EXPERT_NAME = "mpc"
DATASET_VERSION = 0
#: The dense version (``-v1``): every step of every episode kept (``keep`` 1), the protocol
#: otherwise the same (:func:`version_keep`).
DENSE_VERSION = 1
#: Episodes per split (each split its own).
EPISODES: dict[str, int] = {"train": 100, "val": 20, "test": 20, "val_ood": 20, "test_ood": 20}
#: The solver of the new files, as their recipes name it: the one Box-DDP
#: (:data:`kcpo_gym.experts.generation.SOLVER`; the published v0 and v1 files name the retired
#: :data:`~kcpo_gym.experts.generation.RETIRED_SOLVER`, :data:`SOLVERS` both).
COMPILED_SOLVER = SOLVER
#: The box-randomized variant (``<env>/mpc-H<H>-T<T>-boxes-v0``, docs/datasets.md): its id part.
BOXES_VARIANT = "boxes"
#: Its episodes per split; the first ``EPISODES[split]`` of each start as the v1 sets' do.
BOXES_EPISODES: dict[str, int] = {"train": 200, "val": 40, "test": 40, "val_ood": 40,
                                  "test_ood": 40}
#: Its box family per split (:func:`kcpo_gym.envs.box_families.draw_boxes`).
BOX_FAMILIES: dict[str, str] = {"train": "train", "val": "train", "test": "train",
                                "val_ood": "shrunk", "test_ood": "shrunk"}
#: Every KEEP-th step of an episode is kept (t = 0 always).
KEEP = 10
#: DART noise: σ as a fraction of the box width, per control.
NOISE = 0.1
#: Episode length (None: the env's ``max_episode_steps``).
STEPS: int | None = None
#: Iteration cap of the cold re-solve of a plan that the warm start left uncertified, and of
#: each of the :data:`RETRY_CONTINUATIONS` warm-started continuations that follow it if needed.
RETRY_MAX_ITER = 2000
RETRY_CONTINUATIONS = 3
#: The published H per env (short name), chosen so that the noiseless MPC succeeds in >= 95% of
#: 100 in-dist episodes (measured success in the manifest entries and the env docstrings).
MPC_HORIZONS: dict[str, int] = {"pendulum": 40, "cartpole-swingup": 40, "reacher": 60,
                                "differential-drive-v1": 20}
#: The MPC's certificate tolerance and iteration cap per env (short name); other envs get
#: :data:`_DEFAULT_SETTINGS`. Tighter than the T=10 expert's: an H=40 plan at the T=10 defaults
#: lies up to 8e-4·|J| above what a bounded descent reaches.
_SETTINGS: dict[str, tuple[float, int]] = {}
_DEFAULT_SETTINGS = (1e-5, 1000)
#: The certificate's second test: one more full Box-DDP step may predict a decrease of at most
#: this (cost units), a thousandth of the contract's 1e-4·max(1, |J|) (module docstring).
DECREASE_TOL = 1e-7
#: What a key that a recorded file's ``expert`` parameters lack means: the value of the version
#: that wrote it (:func:`recipe_from_parameters`).
#:
#: * ``decrease_tol`` absent: ``None``, the residual-only certificate (the published mpc v0 sets,
#:   written before the decrease test; ``pendulum/mpc-H40-T10-v0`` fails the newer one: a label at
#:   J = 0.0326 goes down by 1.1e-3 under it).
#: * ``retry_continuations`` absent in a dataset (``keep`` recorded): 0, the cold re-solve alone
#:   (the cartpole-swingup, reacher and differential-drive-v1 v0 sets, written before the warm
#:   continuations, say so in their ``warm_start``; they retried no plan). In an OOD curve
#:   (``states`` recorded): :data:`RETRY_CONTINUATIONS`, which :func:`certified_plans` had
#:   before the curves were written (they did not record it).
#: * ``solver`` absent: :data:`kcpo_gym.experts.generation.RETIRED_SOLVER`, the only one
#:   before it was recorded.
#: * ``box_families`` absent: None, the protocol's two boxes (in-dist, OOD); ``start_episodes``
#:   absent: None, each split's starts one draw of its episode count.
ABSENT_PARAMETERS: dict[str, Any] = {"decrease_tol": None, "retry_continuations": 0,
                                     "solver": RETIRED_SOLVER, "box_families": None,
                                     "start_episodes": None}
#: The same for an OOD curve of the family (its ``retry_continuations``: see above).
ABSENT_CURVE_PARAMETERS: dict[str, Any] = {**ABSENT_PARAMETERS,
                                           "retry_continuations": RETRY_CONTINUATIONS}


@dataclass(frozen=True)
class MPCRecipe:
    """How the family's files are made: the solver and its certificate (``tol``, ``max_iter``,
    ``decrease_tol``: None for the residual alone), the re-solve of uncertified plans
    (``retry_max_iter``, ``retry_continuations``) and the protocol (``episodes`` per split,
    ``steps`` per episode, ``keep``, ``noise``; None: the module's constants, read at call time;
    ``box_families``: split -> box family, each episode its own box, None: the protocol's
    in-dist and OOD boxes; ``start_episodes``: split -> how many of its starts are the plain
    protocol's draw, the rest drawn on their own stream, None: all of them, :func:`split_starts`).
    ``solver``: one of :data:`SOLVERS`.
    """

    tol: float
    max_iter: int
    decrease_tol: float | None
    retry_max_iter: int
    retry_continuations: int
    solver: str = COMPILED_SOLVER
    episodes: dict[str, int] | None = None
    steps: int | None = None
    keep: int | None = None
    noise: float | None = None
    box_families: dict[str, str] | None = None
    start_episodes: dict[str, int] | None = None


def mpc_settings(env_id: str) -> tuple[float, int]:
    """``(tol, max_iter)`` of the MPC that labels this family's datasets of ``env_id`` (its
    certificate also has :data:`DECREASE_TOL`)."""
    return _SETTINGS.get(system(env_id).short_name, _DEFAULT_SETTINGS)


def current_recipe(env_id: str, variant: str | None = None) -> MPCRecipe:
    """Today's recipe of ``env_id``'s new files (the module's constants, read now; the solver
    :data:`COMPILED_SOLVER`); ``variant`` :data:`BOXES_VARIANT`: the box-randomized one
    (:data:`BOXES_EPISODES`, every step kept, :data:`BOX_FAMILIES`, the first
    :data:`EPISODES` starts of each split the plain protocol's)."""
    tol, max_iter = mpc_settings(env_id)
    if variant not in (None, BOXES_VARIANT):
        raise ValueError(f"variant: expected None or {BOXES_VARIANT!r}, got {variant!r}")
    boxes = variant == BOXES_VARIANT
    return MPCRecipe(tol=tol, max_iter=max_iter, decrease_tol=DECREASE_TOL,
                     retry_max_iter=RETRY_MAX_ITER, retry_continuations=RETRY_CONTINUATIONS,
                     solver=COMPILED_SOLVER,
                     episodes=dict(BOXES_EPISODES if boxes else EPISODES), steps=STEPS,
                     keep=1 if boxes else KEEP, noise=NOISE,
                     box_families=dict(BOX_FAMILIES) if boxes else None,
                     start_episodes=dict(EPISODES) if boxes else None)


def recipe_from_parameters(parameters: dict[str, Any]) -> MPCRecipe:
    """The recipe recorded in a file's ``expert`` parameters (of a dataset of this family or of
    its OOD curve), absent keys mapped by :data:`ABSENT_PARAMETERS` (a curve's, recording
    ``states``, by :data:`ABSENT_CURVE_PARAMETERS`). ``ValueError`` naming
    ``parameters`` when a needed key is missing or the solver is not one of
    :data:`SOLVERS`."""
    if not isinstance(parameters, dict):
        raise TypeError(f"parameters must be a dict, got {type(parameters).__name__}")
    missing = [k for k in ("tol", "max_iter", "retry_max_iter") if k not in parameters]
    if missing:
        raise ValueError(f"parameters: the mpc recipe needs {missing}")
    absent = ABSENT_CURVE_PARAMETERS if "states" in parameters and "keep" not in parameters \
        else ABSENT_PARAMETERS
    solver = parameters.get("solver", absent["solver"])
    if solver not in SOLVERS:
        raise ValueError(f"parameters: solver {solver!r} is not one this generator runs "
                         f"({', '.join(map(repr, SOLVERS))})")
    cont = parameters.get("retry_continuations", absent["retry_continuations"])
    families = parameters.get("box_families", absent["box_families"])
    base = parameters.get("start_episodes", absent["start_episodes"])
    dec = parameters.get("decrease_tol", absent["decrease_tol"])
    episodes = parameters.get("episodes")
    return MPCRecipe(tol=float(parameters["tol"]), max_iter=int(parameters["max_iter"]),
                     decrease_tol=None if dec is None else float(dec),
                     retry_max_iter=int(parameters["retry_max_iter"]),
                     retry_continuations=int(cont), solver=solver,
                     # in the protocol's order (the batch's; a recorded JSON sorts them)
                     episodes=None if episodes is None else {
                         k: int(episodes[k]) for k in SPLITS if k in episodes},
                     steps=parameters.get("steps"), keep=parameters.get("keep"),
                     noise=parameters.get("noise"),
                     box_families=None if families is None else {
                         k: str(families[k]) for k in SPLITS if k in families},
                     start_episodes=None if base is None else {
                         k: int(base[k]) for k in SPLITS if k in base})


def mpc_experts(env_id: str, plan_horizon: int, recipe: MPCRecipe | None = None
                ) -> tuple[BoxDDPExpert, BoxDDPExpert]:
    """The family's H-step planners of ``env_id``: ``(expert, retry)``, the warm-started one
    (``recipe``'s ``tol``, ``max_iter``; default :func:`current_recipe`) and the one that
    re-solves its uncertified plans (iteration cap ``retry_max_iter``); both certify with the
    recipe's ``decrease_tol``. (The family plans through :func:`kcpo_gym.experts.label.label`,
    the same solver and rule: :func:`certified_plans`; these describe it in a recipe.)"""
    r = current_recipe(env_id) if recipe is None else recipe
    return (BoxDDPExpert(env_id, horizon=plan_horizon, tol=r.tol, max_iter=r.max_iter,
                         decrease_tol=r.decrease_tol),
            BoxDDPExpert(env_id, horizon=plan_horizon, tol=r.tol, max_iter=r.retry_max_iter,
                         decrease_tol=r.decrease_tol))


def version_keep(version: int) -> int:
    """The kept-step interval of a dataset version: :data:`KEEP` for v0 (every tenth step),
    1 for the dense :data:`DENSE_VERSION` (every step)."""
    if version not in (DATASET_VERSION, DENSE_VERSION):
        raise ValueError(f"version: this generator writes v{DATASET_VERSION} and "
                         f"v{DENSE_VERSION}, got v{version}")
    return KEEP if version == DATASET_VERSION else 1


def mpc_dataset_id(env_id: str, plan_horizon: int, horizon: int = 10, seed: int = 0,
                   version: int = DATASET_VERSION, variant: str | None = None) -> str:
    """``("KCPO/Pendulum-v0", 40)`` -> ``"pendulum/mpc-H40-T10-v0"`` (``version=1``: the dense
    ``"pendulum/mpc-H40-T10-v1"``; ``variant="boxes"``: the box-randomized
    ``"pendulum/mpc-H40-T10-boxes-v0"``, version 0 only)."""
    if variant is None:
        version_keep(version)
    elif variant != BOXES_VARIANT or version != 0:
        raise ValueError(f"variant: this generator writes {BOXES_VARIANT!r} v0, got "
                         f"{variant!r} v{version}")
    return format_dataset_id(system(env_id).short_name, horizon, seed, expert=EXPERT_NAME,
                             version=version, plan_horizon=plan_horizon, variant=variant)


def mpc_dataset_ids(horizon: int = 10, version: int = DATASET_VERSION,
                    variant: str | None = None) -> list[str]:
    """The published ids: each env of :data:`MPC_HORIZONS` at its H and ``horizon`` T (of
    ``version``: 0, or the dense 1; ``variant="boxes"``: the box-randomized v0)."""
    return [mpc_dataset_id(env, H, horizon, version=version, variant=variant)
            for env, H in MPC_HORIZONS.items()]


def resolve_mpc_dataset_id(dataset_id: str) -> tuple[str, int, int, int]:
    """``"pendulum/mpc-H40-T10-v0"`` -> ``("KCPO/Pendulum-v0", 40, 10, 0)`` (env id, H, T,
    seed; the version's kept steps: :func:`version_keep`). ``ValueError`` naming the id for ids
    this generator does not write (an H below 2T fails in the grammar)."""
    name = parse_dataset_id(dataset_id)
    versions = (DATASET_VERSION, DENSE_VERSION) if name.variant is None else (0,)
    if name.expert != EXPERT_NAME or name.version not in versions \
            or name.plan_horizon is None or name.variant not in (None, BOXES_VARIANT):
        raise ValueError(f"dataset_id {dataset_id!r}: this generator writes "
                         f"'<env>/{EXPERT_NAME}-H<H>-T<T>[-seed<k>]-v{DATASET_VERSION}' ids, "
                         f"their dense -v{DENSE_VERSION} and the box-randomized "
                         f"-{BOXES_VARIANT}-v0 (H >= 2T)")
    try:
        env_id = canonical_env_id(name.env)
    except ValueError as exc:
        raise ValueError(f"dataset_id {dataset_id!r}: {exc}") from None
    return env_id, name.plan_horizon, name.horizon, name.seed


def split_starts(env_id: str, seed: int, episodes: dict[str, int] | None = None,
                 base: dict[str, int] | None = None
                 ) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """split -> (x0 [B_k, n], goal [B_k, n] or None): split ``k`` of :data:`SPLITS` draws its
    episodes' starts with ``default_rng([seed, k, 0])``. ``base`` (split -> count): only the
    first ``base[split]`` starts come from that draw (so they are the plain protocol's with
    that many episodes: the samplers draw per coordinate, so a longer draw is not an
    extension), the rest from ``default_rng([seed, k, 0, 1])``."""
    env_system = system(env_id)
    out = {}
    for split, count in (EPISODES if episodes is None else episodes).items():
        k = SPLITS.index(split)
        first = count if base is None else min(count, base.get(split, count))
        parts = [env_system.sample_initial_states(first, np.random.default_rng([seed, k, 0]))]
        if count > first:
            parts.append(env_system.sample_initial_states(
                count - first, np.random.default_rng([seed, k, 0, 1])))
        if env_system.goal_conditioned:
            out[split] = (np.concatenate([p[0] for p in parts]),
                          np.concatenate([p[1] for p in parts]))
        else:
            out[split] = (np.concatenate(parts), None)
    return out


def episode_boxes(env_id: str, seed: int, episodes: dict[str, int],
                  families: dict[str, str] | None = None
                  ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """split -> ``(lo, hi)`` ``[B_k, m]``, each episode's box: ``families`` None, the protocol's
    (in-dist for train/val/test, OOD for val_ood/test_ood); else split ``k``'s ``B_k`` boxes
    are :func:`kcpo_gym.envs.box_families.draw_boxes` ``(env_id, families[split], B_k,
    seed=len(SPLITS)·seed + k)`` (each split its own draw)."""
    env_system = system(env_id)
    out = {}
    for split, count in episodes.items():
        if families is None:
            box = env_system.bounds_ood if split in OOD_SPLITS else env_system.bounds_in_dist
            out[split] = env_system.check_box(*box, shape=(count,))
        else:
            out[split] = draw_boxes(env_id, families[split], count,
                                    seed=len(SPLITS) * seed + SPLITS.index(split))
    return out


def noise_draw(seed: int, split: str, t: int, count: int, n_ctrl: int) -> np.ndarray:
    """The standard normals ``z_t [count, m]`` of split ``split`` at step ``t`` (the executed
    control is ``clip(u_plan[0] + NOISE·(hi − lo)·z_t, lo, hi)``)."""
    return np.random.default_rng([seed, SPLITS.index(split), 1, t]).standard_normal(
        (count, n_ctrl))


def mpc_parameters(env_id: str, plan_horizon: int, horizon: int, seed: int,
                   keep: int | None = None, variant: str | None = None) -> dict[str, Any]:
    """The ``expert`` parameters recorded in a new file of this family (JSON-serialisable;
    :func:`current_recipe` of ``variant``; ``keep`` default the recipe's, :data:`KEEP` for the
    plain v0; the solver :data:`COMPILED_SOLVER`)."""
    rc = current_recipe(env_id, variant)
    expert, _ = mpc_experts(env_id, plan_horizon, rc)
    steps = system(env_id).max_episode_steps if STEPS is None else STEPS
    boxes: dict[str, Any] = {}
    if rc.box_families is not None:
        boxes = {"box_families": dict(rc.box_families),
                 "boxes": "each episode its own box: kcpo_gym.envs.box_families.draw_boxes(env, "
                          "box_families[split], episodes[split], seed=5*seed + split index), "
                          "stored per sample",
                 "start_episodes": dict(rc.start_episodes or {}),
                 "starts": "env sampler: the first start_episodes[split] from numpy "
                           "default_rng([seed, split index, 0]) (the v1 sets' starts), the "
                           "rest from default_rng([seed, split index, 0, 1])"}
    return {**expert.parameters, "solver": COMPILED_SOLVER, "horizon": plan_horizon,
            "label_horizon": horizon,
            "seed": seed, "retry_max_iter": RETRY_MAX_ITER,
            "episodes": dict(rc.episodes or EPISODES), "steps": steps,
            "keep": rc.keep if keep is None else keep,
            "keep_rule": "steps t with t % keep == 0 (t = 0 always kept)",
            "noise": NOISE,
            "noise_model": "executed u = clip(u_plan[0] + noise*(hi - lo)*z, lo, hi), z ~ N(0, 1) "
                           "from numpy default_rng([seed, split index, 1, t]); the label is the "
                           "clean plan",
            "starts": "env sampler, numpy default_rng([seed, split index, 0])",
            "warm_start": "previous plan shifted by one step (last control repeated); a plan "
                          "left uncertified is re-solved from zeros with retry_max_iter, then "
                          "continued from its best plan up to retry_continuations times",
            "retry_continuations": RETRY_CONTINUATIONS,
            "boxes": "train, val, test: the in-dist box; val_ood, test_ood: the OOD box",
            **boxes}


def _planner(env_id: str, plan_horizon: int, recipe: MPCRecipe):
    """``plan(x, lo, hi, goal, warm) -> (sol, rows retried)``: the one Box-DDP with the recipe's
    certificate and re-solve rule, whichever of :data:`SOLVERS` it names (``sol``: ``{"x" [B,
    H+1, n], "u" [B, H, m], "cost", "converged", "iterations" [B]}``)."""
    from kcpo_gym.experts.label import label

    def plan_compiled(x, lo, hi, goal, warm):
        res = label(x, (lo, hi), goal, env_id=env_id, horizon=plan_horizon, warm_start=warm,
                    tol=recipe.tol, max_iter=recipe.max_iter,
                    decrease_tol=0.0 if recipe.decrease_tol is None else recipe.decrease_tol,
                    retry_max_iter=recipe.retry_max_iter,
                    retry_continuations=recipe.retry_continuations)
        return ({"x": res.x, "u": res.u, "cost": res.cost,
                 "converged": res.converged.astype(bool),
                 "iterations": res.iterations.astype(np.int64)}, res.retried)
    return plan_compiled


def _load_checkpoint(path: Path, B: int, n: int, m: int, H: int) -> dict[str, Any] | None:
    try:
        with np.load(path) as z:
            state = {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    want = {"x": (B, n), "warm": (B, H, m)}
    if any(k not in state or state[k].shape != s for k, s in want.items()) or "t" not in state:
        return None
    return state


def run_mpc_episodes(env_id: str, plan_horizon: int, horizon: int, seed: int = 0, *,
                     episodes: dict[str, int] | None = None, steps: int | None = None,
                     keep: int | None = None, noise: float | None = None,
                     checkpoint: str | os.PathLike | None = None, progress: bool | None = True,
                     recipe: MPCRecipe | None = None
                     ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, int]]:
    """Run the protocol's closed-loop episodes; returns ``({split: {field: array}}, counts)``.

    ``recipe``: the solver, certificate and protocol (default :func:`current_recipe`);
    ``episodes``, ``steps``, ``keep``, ``noise`` override it (its None ones: the module's
    :data:`EPISODES`, the env's episode length, :data:`KEEP`, :data:`NOISE`). Split arrays
    hold the schema's fields (``x_init [N, n]``, ``u_lower``/``u_upper [N, m]``, ``goal``,
    ``x [N, T+1, n]``, ``u [N, T, m]``, ``u_plan [N, H, m]``, ``cost``, ``converged``,
    ``iterations``, ``episode``, ``t [N]``), samples ordered by kept step, then episode.
    ``counts``: ``unconverged_plans`` and ``retried_plans`` over every planned step.
    ``checkpoint``: a file to resume from and save to after every kept step (None: none).
    """
    env_system = system(env_id)
    n, m, H, T = env_system.n_state, env_system.n_ctrl, plan_horizon, horizon
    if H < T:
        raise ValueError(f"plan_horizon H={H} must be at least the horizon T={T}")
    rc = current_recipe(env_id) if recipe is None else recipe
    episodes = dict(next(v for v in (episodes, rc.episodes, EPISODES) if v is not None))
    steps = next((v for v in (steps, rc.steps, STEPS) if v is not None),
                 env_system.max_episode_steps)
    keep = next(v for v in (keep, rc.keep, KEEP) if v is not None)
    noise = next(v for v in (noise, rc.noise, NOISE) if v is not None)
    planner = _planner(env_id, H, rc)

    starts = split_starts(env_id, seed, episodes, rc.start_episodes)
    names = list(starts)
    sizes = [starts[s][0].shape[0] for s in names]
    x = np.concatenate([starts[s][0] for s in names])
    goal = None if not env_system.goal_conditioned else \
        np.concatenate([starts[s][1] for s in names])
    boxes = episode_boxes(env_id, seed, episodes, rc.box_families)
    lo = np.concatenate([boxes[s][0] for s in names])
    hi = np.concatenate([boxes[s][1] for s in names])
    sigma = noise * (hi - lo)
    B = x.shape[0]
    kept_steps = list(range(0, steps, keep))
    last = kept_steps[-1] if kept_steps else -1

    records: dict[int, dict[str, np.ndarray]] = {}
    warm: np.ndarray | None = None
    counts = {"unconverged_plans": 0, "retried_plans": 0}
    t0 = 0
    ckpt = None if checkpoint is None else Path(checkpoint)
    if ckpt is not None and ckpt.exists():
        state = _load_checkpoint(ckpt, B, n, m, H)
        if state is not None:
            t0 = int(state["t"])
            x, warm = state["x"], state["warm"]
            counts = {k: int(state[k]) for k in counts}
            for tk in kept_steps:
                if tk < t0 and f"u_plan_{tk}" in state:
                    records[tk] = {f: state[f"{f}_{tk}"] for f in
                                   ("x_init", "x", "u_plan", "cost", "converged", "iterations")}
            if set(records) != {tk for tk in kept_steps if tk < t0}:
                t0, x, warm, records = 0, np.concatenate([starts[s][0] for s in names]), None, {}
                counts = {"unconverged_plans": 0, "retried_plans": 0}

    with tqdm(total=last + 1, initial=t0, desc=f"{env_system.short_name} mpc H={H}",
              unit="step", disable=None if progress is None else not progress,
              leave=False) as bar:
        for t in range(t0, last + 1):
            sol, retried = planner(x, lo, hi, goal, warm)
            counts["retried_plans"] += retried
            counts["unconverged_plans"] += int((~sol["converged"]).sum())
            u_plan = np.clip(sol["u"], lo[:, None], hi[:, None])  # remove float round-off
            if t % keep == 0:
                records[t] = {"x_init": x.copy(), "x": sol["x"][:, :T + 1], "u_plan": u_plan,
                              "cost": sol["cost"], "converged": sol["converged"],
                              "iterations": sol["iterations"]}
            z = np.concatenate([noise_draw(seed, s, t, b, m) for s, b in zip(names, sizes)])
            u_exec = np.clip(u_plan[:, 0] + sigma * z, lo, hi)
            x = np.asarray(env_system.dynamics(x, u_exec), dtype=np.float64)
            if not np.isfinite(x).all():
                raise RuntimeError(f"{env_system.env_id}: an MPC episode diverged at step {t}")
            warm = np.concatenate([u_plan[:, 1:], u_plan[:, -1:]], axis=1)
            bar.update(1)
            if ckpt is not None and t % keep == 0 and t < last:
                arrays = {"t": np.int64(t + 1), "x": x, "warm": warm,
                          **{k: np.int64(v) for k, v in counts.items()}}
                for tk, rec in records.items():
                    arrays.update({f"{f}_{tk}": a for f, a in rec.items()})
                with atomic_path(ckpt, suffix=".npz") as tmp, open(tmp, "wb") as fh:
                    np.savez(fh, **arrays)

    out: dict[str, dict[str, np.ndarray]] = {}
    offset = 0
    for s, b in zip(names, sizes):
        rows = slice(offset, offset + b)
        offset += b
        fields: dict[str, list[np.ndarray]] = {}
        for tk in kept_steps:
            rec = records[tk]
            piece = {"x_init": rec["x_init"][rows], "u_lower": lo[rows], "u_upper": hi[rows],
                     "x": rec["x"][rows], "u": rec["u_plan"][rows, :T],
                     "cost": rec["cost"][rows], "converged": rec["converged"][rows],
                     "iterations": rec["iterations"][rows], "u_plan": rec["u_plan"][rows],
                     "episode": np.arange(b, dtype=np.int64),
                     "t": np.full(b, tk, dtype=np.int64)}
            if goal is not None:
                piece["goal"] = goal[rows]
            for f, a in piece.items():
                fields.setdefault(f, []).append(a)
        out[s] = {f: np.concatenate(parts) for f, parts in fields.items()}
        out[s]["u"] = np.ascontiguousarray(out[s]["u_plan"][:, :T])
    return out, counts


def generate_mpc_dataset(dataset_id: str, path: str | os.PathLike, *,
                         parameters: dict[str, Any] | None = None,
                         progress: bool | None = True, created: str | None = None) -> Path:
    """The registry's ``mpc`` generator: write ``dataset_id`` (``<env>/mpc-H<H>-T<T>[-seed<k>]
    -v<k>``; env, H, T and seed from the id) at ``path``; returns ``path``.

    ``parameters``: the recipe, as a file records it in its ``expert`` parameters (module
    docstring, *Recipe*), written back unchanged; default the published file's
    (:func:`~kcpo_gym.experts.generation.published_parameters`), else today's
    (:func:`mpc_parameters`). Atomic,
    deterministic for the recipe, resumable and safe for concurrent calls on one path.
    ``created``: the time stamp to record (default now, or ``$SOURCE_DATE_EPOCH``);
    ``progress``: a bar (None: on a terminal). ``ValueError`` for an id of another family, an H
    below 2T, or ``parameters`` of another horizon, seed or kept-step interval.
    """
    env_id, H, T, seed = resolve_mpc_dataset_id(dataset_id)
    variant = parse_dataset_id(dataset_id).variant
    keep = 1 if variant is not None else version_keep(parse_dataset_id(dataset_id).version)
    path = Path(path)
    params = parameters if parameters is not None else published_parameters(dataset_id)
    if params is None:
        params = mpc_parameters(env_id, H, T, seed, keep=keep, variant=variant)
    for name, want in (("horizon", H), ("seed", seed), ("keep", keep)):
        if params.get(name, want) != want:
            raise ValueError(f"parameters: {name} {params.get(name)!r} is not {dataset_id!r}'s "
                             f"({want})")
    recipe = recipe_from_parameters(params)
    check_regenerable(dataset_id, recipe.solver)
    if (recipe.box_families is None) != (variant is None):
        raise ValueError(f"parameters: {dataset_id!r} needs "
                         f"{'no ' if variant is None else ''}box_families")
    parts_dir = path.with_name(path.name + ".parts")
    key = hashlib.sha256(json.dumps({"id": dataset_id, "expert": params}, sort_keys=True)
                         .encode()).hexdigest()[:16]
    with file_lock(parts_dir):
        splits, counts = run_mpc_episodes(env_id, H, T, seed, keep=keep, recipe=recipe,
                                          checkpoint=parts_dir / key / "state.npz",
                                          progress=progress)
        meta: dict[str, Any] = {"dataset_id": dataset_id, "env_id": system(env_id).env_id,
                                "horizon": T, "plan_horizon": H, "seed": seed,
                                "expert": {"name": EXPERT_NAME, "parameters": params}, **counts}
        write_verified(path, splits, meta, parts_dir, created)
    return path


def certified_plans(env_id: str, plan_horizon: int, x: np.ndarray, lo: np.ndarray,
                    hi: np.ndarray, goal: np.ndarray | None = None,
                    warm: np.ndarray | None = None, recipe: MPCRecipe | None = None
                    ) -> tuple[dict[str, np.ndarray], int]:
    """The MPC's certified H-step plans from states ``x [B, n]`` under boxes ``lo``/``hi [B,
    m]`` (goals ``[B, n]``), warm-started from ``warm [B, H, m]`` (None: zeros), uncertified
    plans re-solved as in :func:`run_mpc_episodes`, under ``recipe``'s solver and certificate
    (default :func:`current_recipe`): ``({"x" [B, H+1, n], "u" [B, H, m], "cost", "converged",
    "iterations" [B]}, rows retried)``. The OOD curve of the family
    (:mod:`kcpo_gym.experts.ood_curve`) labels its boxes with it, and
    :mod:`kcpo_gym.data.verify` re-certifies the stored labels with it."""
    rc = current_recipe(env_id) if recipe is None else recipe
    return _planner(env_id, plan_horizon, rc)(x, lo, hi, goal, warm)


def certify_labels(metadata: dict[str, Any], split: dict[str, np.ndarray]
                   ) -> dict[str, np.ndarray]:
    """The re-solve of an mpc file's stored labels (the ``certify`` hook of
    :mod:`kcpo_gym.data.verify`; a dataset of this family or its OOD curve): each H-step plan
    ``u_plan [N, H, m]`` of ``split`` warm-started from itself by :func:`certified_plans` under
    the recorded recipe (:func:`recipe_from_parameters`); ``{"cost", "converged",
    "iterations"}`` ([N] each; zero iterations where the certificate holds at the stored
    plan)."""
    recipe = recipe_from_parameters(metadata["expert"]["parameters"])
    sol, _ = certified_plans(metadata["env_id"], int(metadata["plan_horizon"]),
                             np.array(split["x_init"]), np.array(split["u_lower"]),
                             np.array(split["u_upper"]),
                             None if "goal" not in split else np.array(split["goal"]),
                             np.array(split["u_plan"]), recipe=recipe)
    return {k: sol[k] for k in ("cost", "converged", "iterations")}


def executed_controls(metadata: dict[str, Any], split_name: str, split: dict[str, np.ndarray]
                      ) -> np.ndarray:
    """The control ``u_exec [N, m]`` that each stored state's episode executed (the
    ``executed_controls`` hook of :mod:`kcpo_gym.data.verify`): ``clip(u_plan[:, 0] +
    noise·(hi − lo)·z, lo, hi)`` with ``z`` the sample's row of :func:`noise_draw` at its step
    ``t``, rebuilt from the recorded seed, noise and episodes; the next state of its episode is
    ``dynamics(x_init, u_exec)``."""
    recipe = recipe_from_parameters(metadata["expert"]["parameters"])
    episodes = EPISODES if recipe.episodes is None else recipe.episodes
    noise = NOISE if recipe.noise is None else recipe.noise
    count, m = episodes[split_name], split["u_plan"].shape[-1]
    ep, steps = np.asarray(split["episode"]), np.asarray(split["t"])
    z = np.empty((ep.shape[0], m))
    for t in np.unique(steps):
        rows = steps == t
        z[rows] = noise_draw(int(metadata["seed"]), split_name, int(t), count, m)[ep[rows]]
    lo, hi = np.asarray(split["u_lower"]), np.asarray(split["u_upper"])
    sigma = noise * (hi - lo)
    return np.clip(np.asarray(split["u_plan"])[:, 0] + sigma * z, lo, hi)


generate_mpc_dataset.certify = certify_labels  # type: ignore[attr-defined]
generate_mpc_dataset.executed_controls = executed_controls  # type: ignore[attr-defined]
