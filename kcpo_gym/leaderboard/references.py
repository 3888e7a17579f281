"""Closed-loop reference costs: the 0 and 100 marks of the closed-loop score.

For a dataset (its env, horizon T and test split) and each box — ``test`` (the in-dist box) and
``test_ood`` (the OOD box) — the reference controllers run the closed-loop protocol of
:func:`kcpo_gym.leaderboard.metrics.closed_loop` (from each test initial state and goal, 100
steps, replanning every step):

* ``random``: uniform random actions in the box (:class:`~kcpo_gym.policies.RandomPolicy`,
  seed 0) — the 0 mark, ``J_random``;
* ``expert``: the dataset's Box-DDP expert, same T, receding horizon — ``J_expert``;
* ``mpc``: a long-horizon Box-DDP MPC, horizon ``system.mpc_horizon`` (documented per env; not
  run where it is None, as on the physics engines);
* ``controller``: the env's feedback controller.

``J_ref`` is the lowest mean cost among ``expert``, ``mpc`` and ``controller`` (``ref`` names
it): the 100 mark. The short-horizon expert alone can be no better than random in closed loop,
so it cannot be the 100 mark by itself.

Resolution of :func:`references`: the published file ``references.json`` beside the shipped
datasets (a fresh clone never recomputes the default ones), then the cache
(``$KCPO_GYM_HOME/references/<file>.json``), then computed once and cached.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from kcpo_gym.core.files import file_lock, write_json

__all__ = ["REFERENCES_FORMAT", "REFERENCES_VERSION", "compute_references", "publish_references",
           "references", "success"]

REFERENCES_FORMAT, REFERENCES_VERSION = "kcpo-gym-references", 1
BOXES = ("test", "test_ood")
REFERENCE_POLICIES = ("random", "expert", "mpc", "controller")


def success(env_id: str, final_state: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Whether each episode ended within the env's goal tolerance: the state part of the cost
    at the final state, ½ Σ wᵢ (xᵢ − goalᵢ)², at most ``system.success_cost``. ``[B]`` bool
    (False for a diverged episode)."""
    from kcpo_gym.envs import system

    env_system = system(env_id)
    x = np.asarray(final_state, np.float64)
    cost = env_system.final_cost(x, np.asarray(goal, np.float64))
    return np.isfinite(cost) & (cost <= env_system.success_cost)


def _reference_policy(name: str, env_id: str, horizon: int):
    from kcpo_gym.envs import system
    from kcpo_gym.policies import ExpertPolicy, FeedbackController, RandomPolicy

    if name == "random":
        return RandomPolicy(env_id, seed=0)
    if name == "expert":
        return ExpertPolicy(env_id, horizon=horizon)
    if name == "mpc":
        return ExpertPolicy(env_id, horizon=system(env_id).mpc_horizon)
    return FeedbackController(env_id)


def compute_references(dataset: Any, env_id: str | None = None, progress: bool = False
                       ) -> dict[str, Any]:
    """Run the reference controllers on ``dataset`` (an id or a loaded dataset), in ``env_id``
    (default the dataset's env; another env with the same state and control, e.g. a physics
    engine twin, for the mismatch track).

    Returns ``{"dataset_id", "env_id", "horizon", "mpc_horizon", "episodes", "boxes": {box:
    {"J": {policy: mean cost}, "success": {policy: share}, "J_random", "J_expert", "J_ref",
    "ref"}}}``.
    """
    from tqdm.auto import tqdm

    from kcpo_gym.data import load
    from kcpo_gym.envs import system
    from kcpo_gym.leaderboard.metrics import closed_loop

    ds = load(dataset) if isinstance(dataset, str) else dataset
    env_id = ds.env_id if env_id is None else system(env_id).env_id
    horizon = ds.horizon
    out: dict[str, Any] = {"dataset_id": ds.dataset_id, "env_id": env_id, "horizon": horizon,
                           "mpc_horizon": system(env_id).mpc_horizon,
                           "episodes": ds.counts["test"], "boxes": {}}
    names = [n for n in REFERENCE_POLICIES if n != "mpc" or system(env_id).mpc_horizon]
    jobs = [(box, name) for box in BOXES for name in names]
    for box in BOXES:
        out["boxes"][box] = {"J": {}, "success": {}}
    with warnings.catch_warnings():  # a few unconverged MPC steps are fine for a reference
        warnings.simplefilter("ignore", RuntimeWarning)
        for box, name in tqdm(jobs, desc=f"references {ds.dataset_id}", disable=not progress,
                              leave=False):
            s = ds[box]
            goal = s["goal"] if "goal" in s else None
            result = closed_loop(_reference_policy(name, env_id, horizon), env_id, s["x_init"],
                                 s["u_lower"], s["u_upper"], goal)
            entry = out["boxes"][box]
            entry["J"][name] = float(np.mean(result.cost))
            entry["success"][name] = float(np.mean(success(env_id, result.final_state,
                                                           result.goal)))
    for entry in out["boxes"].values():
        J = entry["J"]
        entry["J_random"] = J["random"]
        entry["J_expert"] = J["expert"]
        entry["ref"] = min((k for k in ("expert", "mpc", "controller") if k in J),
                           key=lambda k: J[k])
        entry["J_ref"] = J[entry["ref"]]
    return out


def reference_key(dataset_id: str, env_id: str | None = None) -> str:
    """``dataset_id``, or ``dataset_id@env_id`` for references run in another env."""
    return dataset_id if env_id is None else f"{dataset_id}@{env_id}"


def _file_name(key: str) -> str:
    return key.replace("/", "_").replace("@", "__") + ".json"


def _published() -> dict[str, Any]:
    from kcpo_gym.data.registry import shipped_dirs

    for directory in shipped_dirs():
        path = Path(directory) / "references.json"
        if path.is_file():
            return _read(path)
    return {}


def _read(path: Path) -> dict[str, Any]:
    data = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(data, dict) or data.get("format") != REFERENCES_FORMAT:
        raise ValueError(f"{path}: not a kcpo-gym references file")
    if data.get("format_version", 0) > REFERENCES_VERSION:
        raise ValueError(f"{path}: format_version {data['format_version']} is newer than this "
                         f"reader ({REFERENCES_VERSION}); upgrade kcpo-gym")
    return data.get("references", {})


def references(dataset_id: str, env_id: str | None = None, progress: bool = False
               ) -> dict[str, Any]:
    """The references of ``dataset_id`` (run in ``env_id``, default the dataset's env):
    published → cached → computed (and cached)."""
    if env_id is not None:
        from kcpo_gym.envs import system

        env_id = system(env_id).env_id
    key = reference_key(dataset_id, env_id)
    published = _published()
    if key in published:
        return published[key]
    from kcpo_gym.data.registry import home_dir

    path = home_dir() / "references" / _file_name(key)
    with file_lock(path):  # two processes computing the same references do it once
        if path.is_file():
            cached = _read(path)
            if key in cached:
                return cached[key]
        value = compute_references(dataset_id, env_id, progress=progress)
        write_json(path, {"format": REFERENCES_FORMAT, "format_version": REFERENCES_VERSION,
                          "references": {key: value}})
    return value


def publish_references(targets: list[tuple[str, str | None]], directory: str | Path,
                       progress: bool = True, force: bool = False) -> Path:
    """Compute the references of each ``(dataset_id, env_id or None)`` and add them to
    ``<directory>/references.json`` (maintainers: ``directory`` = the repository's
    ``datasets/``), one entry at a time (an interrupted run keeps what it finished; without
    ``force`` entries already there are kept). Several processes may publish into one file."""
    from kcpo_gym.envs import system

    path = Path(directory) / "references.json"

    def stored() -> dict[str, Any]:
        return _read(path) if path.is_file() else {}

    for dataset_id, env_id in targets:
        env_id = None if env_id is None else system(env_id).env_id
        key = reference_key(dataset_id, env_id)
        if key in stored() and not force:
            continue
        value = compute_references(dataset_id, env_id, progress=progress)
        with file_lock(path):
            data = stored()
            data[key] = value
            write_json(path, {"format": REFERENCES_FORMAT, "format_version": REFERENCES_VERSION,
                              "references": dict(sorted(data.items()))})
    return path
