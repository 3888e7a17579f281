"""Closed-loop reference costs: the 0 and 100 marks of the closed-loop score.

For a dataset (its env, horizon T and test split) and each box — ``test`` (the in-dist box) and
``test_ood`` (the OOD box) — the reference controllers run the closed-loop protocol of
:func:`kcpo_gym.leaderboard.metrics.closed_loop` (from each test episode's start and goal,
:func:`~kcpo_gym.leaderboard.metrics.episode_starts`, 100 steps, replanning every step):

* ``random``: uniform random actions in the box (:class:`~kcpo_gym.policies.RandomPolicy`,
  seed 0) — ``J_random``;
* ``zero``: the zero action clipped into the box (:class:`~kcpo_gym.policies.ZeroPolicy`) —
  ``J_zero``;
* ``expert``: the dataset's own expert in closed loop — ``J_expert``: for a Box-DDP dataset the
  same-T Box-DDP expert, receding horizon (in a twin, planning on the twin's model); for a
  receding-horizon dataset (``mpc-H<H>``) the H-step MPC that made the data
  (:meth:`~kcpo_gym.policies.ExpertPolicy.from_dataset_metadata`; in a twin too it plans on the
  data's model, as a policy trained on that data does, so the twin's score measures mismatch);
  :func:`expert_policy` is that controller. The references hold costs, not timings: a board
  times the expert itself, beside each policy (the ``timing`` track's ``expert_step_ms``);
* ``mpc``: a long-horizon Box-DDP MPC, horizon ``system.mpc_horizon`` (documented per env; not
  run where it is None, as on the physics engines, nor for a receding-horizon dataset, whose
  ``expert`` is that MPC; its ``mpc_horizon`` is then the data's H);
* ``controller``: the env's feedback controller.

``J_0 = min(J_random, J_zero)`` is the 0 mark (random actions alone are no zero: on the
differential drive they cost 61,990 OOD against J_ref = 54, so doing nothing would score 96.5).
``J_ref`` is the lowest mean cost among ``expert``, ``mpc`` and ``controller`` (``ref`` names
it): the 100 mark. The short-horizon expert alone can be no better than random in closed loop,
so it cannot be the 100 mark by itself. :func:`closed_loop_score` is the one definition of the
score on these marks.

**Box families and curve scales** (:func:`box_references`, the box board's): the data's expert
under each named family's boxes (:func:`~kcpo_gym.envs.box_families.draw_boxes` from a seed,
recorded with the entry) and under the symmetric ``s ×`` boxes of a board's own curve scales,
from the test starts (:func:`cycled_starts`), per episode; a family or scale where it succeeds
in under :data:`EXPERT_FAILS_BELOW` of the episodes is marked ``expert_fails`` (relative cost is
then not scored there). One entry per (dataset, family, episodes, seed) and per (dataset, scale,
episodes), resolved like the others: published (``box_references.json`` beside the shipped
datasets, written by :func:`publish_box_references`), then cached
(``$KCPO_GYM_HOME/references/<file>__boxes.json``), then computed once and cached.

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

__all__ = ["CURVE_EPISODES", "EXPERT_FAILS_BELOW", "MIN_REFERENCE_SPREAD", "REFERENCES_FORMAT",
           "REFERENCES_VERSION", "box_references", "closed_loop_score", "compute_references",
           "curve_boxes", "cycled_starts", "episode_record", "expert_policy", "family_boxes",
           "publish_box_references", "publish_references", "references", "success",
           "vs_expert"]

REFERENCES_FORMAT, REFERENCES_VERSION = "kcpo-gym-references", 1
BOXES = ("test", "test_ood")
REFERENCE_POLICIES = ("random", "zero", "expert", "mpc", "controller")
#: The score is undefined (null) when the marks are closer than this share of |J_0|.
MIN_REFERENCE_SPREAD = 0.05
#: "The expert fails" at a box scale or family where its success is under this share:
#: relative cost against it is not scored there.
EXPERT_FAILS_BELOW = 0.5
#: The fewest episodes per scale of a board's own curve scales (the starts are cycled).
CURVE_EPISODES = 20


def closed_loop_score(J: float | None, entry: dict[str, Any]) -> tuple[float | None, str | None]:
    """``100·(J_0 − J)/(J_0 − J_ref)`` on the marks of one box's references ``entry``, with
    ``J_0 = min(J_random, J_zero)``: ``(score, None)``, or ``(None, reason)`` when an episode
    diverged (``J`` inf or None) or the marks are closer than 5% of ``|J_0|``."""
    J0, J_ref = entry["J_0"], entry["J_ref"]
    if J is None or not np.isfinite(J):
        return None, "an episode diverged"
    spread = J0 - J_ref
    if spread < MIN_REFERENCE_SPREAD * abs(J0):
        return None, (f"J_0 − J_ref = {spread:.3g} is under {MIN_REFERENCE_SPREAD:.0%} of "
                      f"|J_0| (J_0 = {J0:.4g}, the {entry['zero_mark']} reference)")
    return 100.0 * (J0 - J) / spread, None


def vs_expert(J: float | None, entry: dict[str, Any]) -> float | None:
    """``closed_loop_vs_expert``: the mean closed-loop cost ``J`` over the data's expert's
    ``J_expert`` in one box's references ``entry`` (None when an episode diverged)."""
    return None if J is None or not np.isfinite(J) else J / entry["J_expert"]


def _marks(entry: dict[str, Any]) -> dict[str, Any]:
    """Set the marks of one box's entry from its ``J`` (in place; returns it)."""
    J = entry["J"]
    entry["J_random"] = J["random"]
    entry["J_zero"] = J["zero"]
    entry["zero_mark"] = min(("random", "zero"), key=lambda k: J[k])
    entry["J_0"] = J[entry["zero_mark"]]
    entry["J_expert"] = J["expert"]
    entry["ref"] = min((k for k in ("expert", "mpc", "controller") if k in J),
                       key=lambda k: J[k])
    entry["J_ref"] = J[entry["ref"]]
    return entry


def success(env_id: str, final_state: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Whether each episode ended within the env's goal tolerance: the state part of the cost
    at the final state, ½ Σ wᵢ (xᵢ − goalᵢ)², at most ``system.success_cost``. ``[B]`` bool
    (False for a diverged episode)."""
    from kcpo_gym.envs import system

    env_system = system(env_id)
    x = np.asarray(final_state, np.float64)
    cost = env_system.final_cost(x, np.asarray(goal, np.float64))
    return np.isfinite(cost) & (cost <= env_system.success_cost)


def _reference_policy(name: str, env_id: str, horizon: int, metadata: dict[str, Any] | None = None):
    from kcpo_gym.envs import system
    from kcpo_gym.policies import ExpertPolicy, FeedbackController, RandomPolicy, ZeroPolicy

    if name == "expert" and metadata is not None and metadata["expert"].get("name") == "mpc":
        # the data's MPC as it is, also in a twin (where it plans on its own, analytic model,
        # as a policy trained on its data does)
        return ExpertPolicy.from_dataset_metadata(metadata)
    if name == "random":
        return RandomPolicy(env_id, seed=0)
    if name == "zero":
        return ZeroPolicy(env_id)
    if name == "expert":
        return ExpertPolicy(env_id, horizon=horizon)
    if name == "mpc":
        return ExpertPolicy(env_id, horizon=system(env_id).mpc_horizon)
    return FeedbackController(env_id)


def expert_policy(dataset: Any, env_id: str | None = None) -> Any:
    """The data's expert in closed loop (the ``expert`` reference) for a loaded ``dataset``,
    acting in ``env_id`` (default the dataset's env): the H-step MPC that made a
    receding-horizon dataset, else the same-T Box-DDP expert, receding horizon."""
    env_id = dataset.env_id if env_id is None else env_id
    return _reference_policy("expert", env_id, dataset.horizon, dataset.metadata)


def compute_references(dataset: Any, env_id: str | None = None, progress: bool = False,
                       policies: tuple[str, ...] | None = None,
                       known: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run the reference controllers on ``dataset`` (an id or a loaded dataset), in ``env_id``
    (default the dataset's env; another env with the same state and control, e.g. a physics
    engine twin, for the mismatch track).

    ``policies`` (default all of :data:`REFERENCE_POLICIES` that apply) are run; the costs and
    successes of the others are taken from ``known`` (a stored entry of the same dataset and
    env), so a new reference is added without recomputing the rest.

    Returns ``{"dataset_id", "env_id", "horizon", "mpc_horizon", "episodes", "boxes": {box:
    {"J": {policy: mean cost}, "success": {policy: share}, "episode_cost": {policy: [B]},
    "episode_success": {policy: [B] bool}, "J_random", "J_zero", "J_0", "zero_mark",
    "J_expert", "J_ref", "ref"}}, "curve": [{"label", "scale", "box", "episode_cost":
    {"expert": [B]}, "episode_success": {"expert": [B]}, "success": {"expert": share}}]}``:
    per episode, so that relative costs compare episode with episode; ``curve`` is the data's
    expert on the closed-loop OOD curve's boxes
    (:func:`~kcpo_gym.experts.ood_curve.closed_loop_curve_boxes`), from the test starts.
    Entries published before per-episode costs existed lack ``episode_*`` and ``curve``.
    """
    from tqdm.auto import tqdm

    from kcpo_gym.data import load
    from kcpo_gym.envs import system
    from kcpo_gym.leaderboard.metrics import closed_loop, episode_starts

    ds = load(dataset) if isinstance(dataset, str) else dataset
    env_id = ds.env_id if env_id is None else system(env_id).env_id
    horizon = ds.horizon
    out: dict[str, Any] = {"dataset_id": ds.dataset_id, "env_id": env_id, "horizon": horizon,
                           "mpc_horizon": system(env_id).mpc_horizon,
                           "episodes": int(episode_starts(ds["test"])[0].shape[0]),
                           "boxes": {}}
    # a receding-horizon dataset's expert is itself the long-horizon MPC: no second one
    receding = ds.metadata["expert"].get("name") == "mpc"
    if receding:
        out["mpc_horizon"] = int(ds.metadata["expert"]["parameters"]["horizon"])
    names = [n for n in REFERENCE_POLICIES
             if n != "mpc" or (system(env_id).mpc_horizon and not receding)]
    run_names = names if policies is None else [n for n in names if n in policies]
    jobs = [(box, name) for box in BOXES for name in run_names]
    per_box = ("J", "success", "episode_cost", "episode_success")
    for box in BOXES:
        old = (known or {}).get("boxes", {}).get(box, {})
        out["boxes"][box] = {key: {k: v for k, v in old.get(key, {}).items() if k in names}
                             for key in per_box}
    with warnings.catch_warnings():  # a few unconverged MPC steps are fine for a reference
        warnings.simplefilter("ignore", RuntimeWarning)
        for box, name in tqdm(jobs, desc=f"references {ds.dataset_id}", disable=not progress,
                              leave=False):
            x0, lo, hi, goal = episode_starts(ds[box])
            policy = _reference_policy(name, env_id, horizon, ds.metadata)
            result = closed_loop(policy, env_id, x0, lo, hi, goal)
            entry = out["boxes"][box]
            record = episode_record(result, env_id)
            entry["J"][name] = float(np.mean(result.cost))
            entry["success"][name] = float(np.mean(record["success"]))
            entry["episode_cost"][name] = record["cost"]
            entry["episode_success"][name] = record["success"]
        if "expert" in run_names:
            out["curve"] = _expert_curve(ds, env_id, horizon, progress)
        elif known is not None and "curve" in known:
            out["curve"] = known["curve"]
    for box, entry in out["boxes"].items():
        missing = [n for n in names if n not in entry["J"]]
        if missing:
            raise ValueError(f"references of {ds.dataset_id} [{box}]: no cost for "
                             f"{', '.join(missing)} (run them or pass a stored entry)")
        for key in per_box:
            entry[key] = {n: entry[key][n] for n in names if n in entry[key]}
            if key.startswith("episode_") and set(entry[key]) != set(names):
                del entry[key]  # a stored entry from before per-episode costs: none, not some
        _marks(entry)
    return out


def episode_record(result: Any, env_id: str) -> dict[str, list[Any]]:
    """The per-episode record of closed-loop episodes (a
    :class:`~kcpo_gym.leaderboard.metrics.ClosedLoopResult` of B episodes): ``{"cost": [B]
    (null where diverged), "success": [B] bool}``, what run files and references store so that
    relative costs and intervals are recomputed without re-running."""
    return {"cost": [float(c) if np.isfinite(c) else None for c in result.cost],
            "success": [bool(v) for v in success(env_id, result.final_state, result.goal)]}


def _expert_curve(ds: Any, env_id: str, horizon: int, progress: bool) -> list[dict[str, Any]]:
    """The data's expert on the closed-loop OOD curve's boxes, from the test starts."""
    from tqdm.auto import tqdm

    from kcpo_gym.experts.ood_curve import closed_loop_curve_boxes
    from kcpo_gym.leaderboard.metrics import closed_loop, episode_starts

    x0, _, _, goal = episode_starts(ds["test"])
    B = x0.shape[0]
    points = []
    for box in tqdm(closed_loop_curve_boxes(env_id), desc=f"expert curve {ds.dataset_id}",
                    disable=not progress, leave=False):
        policy = _reference_policy("expert", env_id, horizon, ds.metadata)
        result = closed_loop(policy, env_id, x0, np.tile(box["lower"], (B, 1)),
                             np.tile(box["upper"], (B, 1)), goal)
        record = episode_record(result, env_id)
        points.append({"label": box["label"], "scale": box["scale"],
                       "box": {"lower": box["lower"], "upper": box["upper"]},
                       "episode_cost": {"expert": record["cost"]},
                       "episode_success": {"expert": record["success"]},
                       "success": {"expert": float(np.mean(record["success"]))}})
    return points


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


def _complete(value: dict[str, Any]) -> bool:
    """Whether a stored entry has every mark (one written before ``zero`` existed has not)."""
    return all("J_0" in entry for entry in value["boxes"].values())


def references(dataset_id: str, env_id: str | None = None, progress: bool = False
               ) -> dict[str, Any]:
    """The references of ``dataset_id`` (run in ``env_id``, default the dataset's env):
    published → cached → computed (and cached)."""
    if env_id is not None:
        from kcpo_gym.envs import system

        env_id = system(env_id).env_id
    key = reference_key(dataset_id, env_id)
    published = _published()
    if key in published and _complete(published[key]):
        return published[key]
    from kcpo_gym.data.registry import home_dir

    path = home_dir() / "references" / _file_name(key)
    with file_lock(path):  # two processes computing the same references do it once
        cached = _read(path) if path.is_file() else {}
        if key in cached and _complete(cached[key]):
            return cached[key]
        known = published.get(key) or cached.get(key)
        value = compute_references(dataset_id, env_id, progress=progress, known=known,
                                   policies=None if known is None else ("zero",))
        write_json(path, {"format": REFERENCES_FORMAT, "format_version": REFERENCES_VERSION,
                          "references": {key: value}})
    return value


def publish_references(targets: list[tuple[str, str | None]], directory: str | Path,
                       progress: bool = True, force: bool = False,
                       policies: tuple[str, ...] | None = None) -> Path:
    """Compute the references of each ``(dataset_id, env_id or None)`` and add them to
    ``<directory>/references.json`` (maintainers: ``directory`` = the repository's
    ``datasets/``), one entry at a time (an interrupted run keeps what it finished; without
    ``force`` entries already there are kept, except that the reference controllers they lack
are added; ``policies`` recomputes only those). Several processes may publish into one file."""
    from kcpo_gym.envs import system

    path = Path(directory) / "references.json"

    def stored() -> dict[str, Any]:
        return _read(path) if path.is_file() else {}

    for dataset_id, env_id in targets:
        env_id = None if env_id is None else system(env_id).env_id
        key = reference_key(dataset_id, env_id)
        known = stored().get(key)
        todo = policies
        if known is not None and not force and todo is None:
            have = set.intersection(*(set(b["J"]) for b in known["boxes"].values()))
            todo = tuple(n for n in REFERENCE_POLICIES if n not in have)
            if not todo:
                continue
        value = compute_references(dataset_id, env_id, progress=progress, policies=todo,
                                   known=None if force and policies is None else known)
        with file_lock(path):
            data = stored()
            data[key] = value
            write_json(path, {"format": REFERENCES_FORMAT, "format_version": REFERENCES_VERSION,
                              "references": dict(sorted(data.items()))})
    return path


def cycled_starts(split: Any, n: int) -> tuple[np.ndarray, np.ndarray | None]:
    """``n`` closed-loop starts from a test split's episode starts
    (:func:`~.metrics.episode_starts`), cycling through them when fewer: ``(x0 [n, n_x],
    goal [n, n_x] or None)``; start ``i`` is the split's start ``i mod B``."""
    from kcpo_gym.leaderboard.metrics import episode_starts

    x0, _, _, goal = episode_starts(split)
    rows = np.arange(int(n)) % x0.shape[0]
    return x0[rows], None if goal is None else goal[rows]


def family_boxes(env_id: str, family: str, episodes: int, seed: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The boxes of a family's episodes: :func:`~kcpo_gym.envs.box_families.draw_boxes`
    ``(lower [n, m], upper [n, m])``, the one draw the track and the references share."""
    from kcpo_gym.envs.box_families import draw_boxes

    return draw_boxes(env_id, family, int(episodes), seed=int(seed))


def curve_boxes(env_id: str, scales: tuple[float, ...] | None) -> list[dict[str, Any]]:
    """The closed-loop curve's boxes ``{"label", "scale", "lower" [m], "upper" [m]}``: those of
    :func:`~kcpo_gym.experts.ood_curve.closed_loop_curve_boxes` (``scales`` None), else the
    symmetric :func:`~kcpo_gym.envs.box_families.scaled_box` of each scale."""
    from kcpo_gym.envs.box_families import scaled_box
    from kcpo_gym.experts.ood_curve import closed_loop_curve_boxes

    if scales is None:
        return closed_loop_curve_boxes(env_id)
    out = []
    for s in scales:
        lower, upper = scaled_box(env_id, float(s))
        out.append({"label": f"{float(s):g}x", "scale": float(s), "lower": lower.tolist(),
                    "upper": upper.tolist()})
    return out


def curve_episodes(split: Any, scales: tuple[float, ...] | None) -> int:
    """The episodes per scale of the closed-loop curve: every test start; with a board's own
    ``scales``, at least :data:`CURVE_EPISODES` (the starts cycled)."""
    from kcpo_gym.leaderboard.metrics import episode_starts

    B = int(episode_starts(split)[0].shape[0])
    return B if scales is None else max(B, CURVE_EPISODES)


def _family_key(family: str, episodes: int, seed: int) -> str:
    return f"family={family};episodes={int(episodes)};seed={int(seed)}"


def _scale_key(scale: float) -> str:
    return f"scale={float(scale):g}"  # its episodes: the dataset's test starts, cycled


def _expert_entry(ds: Any, env_id: str, x0: np.ndarray, goal: np.ndarray | None,
                  lower: np.ndarray, upper: np.ndarray) -> dict[str, Any]:
    """The data's expert from ``x0 [n]`` under the boxes ``lower``/``upper [n, m]``, per
    episode: ``{"episode_cost": {"expert": [n]}, "episode_success": {"expert": [n]},
    "success": {"expert": share}, "expert_fails"}``."""
    from kcpo_gym.leaderboard.metrics import closed_loop

    with warnings.catch_warnings():  # a few unconverged MPC steps are fine for a reference
        warnings.simplefilter("ignore", RuntimeWarning)
        result = closed_loop(expert_policy(ds, env_id), env_id, x0, lower, upper, goal)
    record = episode_record(result, env_id)
    share = float(np.mean(record["success"]))
    return {"episode_cost": {"expert": record["cost"]},
            "episode_success": {"expert": record["success"]},
            "success": {"expert": share}, "expert_fails": share < EXPERT_FAILS_BELOW}


def compute_box_references(dataset: Any, families: tuple[str, ...] = (), episodes: int = 40,
                           seed: int = 0, curve_scales: tuple[float, ...] | None = None,
                           progress: bool = False) -> dict[str, Any]:
    """The data's expert under each family's boxes and each of ``curve_scales``' boxes, from
    the test starts of ``dataset`` (an id or a loaded dataset): ``{"families": {family:
    {"family", "episodes", "seed", "lower" [n][m], "upper" [n][m], "episode_cost",
    "episode_success", "success", "expert_fails"}}, "curve": [{"label", "scale", "box",
    "episode_cost", "episode_success", "success", "expert_fails"}] (None without
    ``curve_scales``)}``. Computed here, uncached (:func:`box_references` caches)."""
    from tqdm.auto import tqdm

    from kcpo_gym.data import load

    ds = load(dataset) if isinstance(dataset, str) else dataset
    env_id = ds.env_id
    out: dict[str, Any] = {"families": {}, "curve": None}
    jobs = [("family", f) for f in families] + [("scale", s) for s in (curve_scales or ())]
    n_curve = curve_episodes(ds["test"], curve_scales)
    for kind, what in tqdm(jobs, desc=f"box references {ds.dataset_id}", disable=not progress,
                           leave=False):
        if kind == "family":
            x0, goal = cycled_starts(ds["test"], episodes)
            lower, upper = family_boxes(env_id, what, episodes, seed)
            out["families"][what] = {"family": what, "episodes": int(episodes),
                                     "seed": int(seed), "lower": lower.tolist(),
                                     "upper": upper.tolist(),
                                     **_expert_entry(ds, env_id, x0, goal, lower, upper)}
        else:
            box = curve_boxes(env_id, (what,))[0]
            x0, goal = cycled_starts(ds["test"], n_curve)
            lower, upper = (np.tile(box[k], (n_curve, 1)) for k in ("lower", "upper"))
            out["curve"] = out["curve"] or []
            out["curve"].append({"label": box["label"], "scale": box["scale"],
                                 "box": {"lower": box["lower"], "upper": box["upper"]},
                                 "episodes": n_curve,
                                 **_expert_entry(ds, env_id, x0, goal, lower, upper)})
    return out


def box_references(dataset_id: str, families: tuple[str, ...] = (), episodes: int = 40,
                   seed: int = 0, curve_scales: tuple[float, ...] | None = None,
                   progress: bool = False) -> dict[str, Any]:
    """:func:`compute_box_references` of ``dataset_id``, each family's and scale's entry
    published → cached → computed (and cached); only the entries missing are computed (a
    loaded dataset is needed only then)."""
    from kcpo_gym.data.registry import home_dir

    key = reference_key(dataset_id)
    published = _published_boxes().get(f"{key}#boxes", {})
    path = home_dir() / "references" / _file_name(f"{key}__boxes")
    wanted_f = {f: _family_key(f, episodes, seed) for f in families}
    wanted_s = {s: _scale_key(s) for s in (curve_scales or ())}

    def have(store: dict[str, Any]) -> dict[str, Any]:
        return {**store, **published}

    with file_lock(path):
        cached = _read(path).get(f"{key}#boxes", {}) if path.is_file() else {}
        store = have(cached)
        missing_f = tuple(f for f, k in wanted_f.items() if k not in store)
        missing_s = tuple(s for s, k in wanted_s.items() if k not in store)
        if missing_f or missing_s:
            value = compute_box_references(dataset_id, missing_f, episodes, seed,
                                           missing_s or None, progress)
            for f, entry in value["families"].items():
                cached[wanted_f[f]] = entry
            for point in value["curve"] or []:
                cached[wanted_s[point["scale"]]] = point
            write_json(path, {"format": REFERENCES_FORMAT, "format_version": REFERENCES_VERSION,
                              "references": {f"{key}#boxes": dict(sorted(cached.items()))}})
            store = have(cached)
    return {"families": {f: store[k] for f, k in wanted_f.items()},
            "curve": None if curve_scales is None else [store[k] for k in wanted_s.values()]}


def _published_boxes() -> dict[str, Any]:
    from kcpo_gym.data.registry import shipped_dirs

    for directory in shipped_dirs():
        path = Path(directory) / "box_references.json"
        if path.is_file():
            return _read(path)
    return {}


def publish_box_references(dataset_ids: list[str], directory: str | Path,
                           families: tuple[str, ...] = (), episodes: int = 40, seed: int = 0,
                           curve_scales: tuple[float, ...] | None = None,
                           progress: bool = True) -> Path:
    """Add the box references (:func:`box_references`: each family's and scale's entry) of
    each dataset to ``<directory>/box_references.json`` (maintainers: ``directory`` = the
    repository's ``datasets/``, beside ``references.json``), one dataset at a time; entries
    already there are kept. Several processes may publish into one file."""
    path = Path(directory) / "box_references.json"
    for dataset_id in dataset_ids:
        value = box_references(dataset_id, families, episodes, seed, curve_scales, progress)
        key = f"{reference_key(dataset_id)}#boxes"
        with file_lock(path):
            data = _read(path) if path.is_file() else {}
            entry = dict(data.get(key, {}))
            entry.update({_family_key(f, episodes, seed): value["families"][f]
                          for f in families})
            entry.update({_scale_key(p["scale"]): p for p in value["curve"] or []})
            data[key] = dict(sorted(entry.items()))
            write_json(path, {"format": REFERENCES_FORMAT, "format_version": REFERENCES_VERSION,
                              "references": dict(sorted(data.items()))})
    return path
