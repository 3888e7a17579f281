"""The protocol: the sweep's one value (:class:`Protocol`: what every run is asked, read by
the sweep, ``--baseline``, the run identity and the board) and one run of it (env, policy,
seed; :class:`RunSpec`, :func:`execute_run`), the same on every executor.

A run:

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

import dataclasses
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

__all__ = ["Protocol", "RunSpec", "build_protocol", "execute_run", "failed_run"]

#: The :class:`Protocol` fields a sweep's caller may set, with the CLI option that sets each
#: (its name in a one-line error).
PROTOCOL_OPTIONS: dict[str, str] = {
    "envs": "--envs", "seeds": "--seeds", "epochs": "--epochs", "horizon": "--horizon",
    "data": "--data", "tracks": "tracks", "batch_size": "--batch-size",
    "episodes": "--episodes", "budget": "budget", "budget_seeds": "budget seeds",
    "families": "--families", "family_episodes": "--family-episodes",
    "family_seed": "--family-seed", "curve_scales": "--curve-scales",
    "control": "--control", "control_seeds": "--control-seeds",
}


@dataclass(frozen=True)
class Protocol:
    """What every run of a sweep is asked: one value, built by the CLI (:func:`build_protocol`)
    or by ``leaderboard.run(protocol=...)``, read by the sweep (:meth:`specs`), by
    ``--baseline`` (:meth:`from_record` of the baseline board's ``protocol``), by the run
    identity (each :class:`RunSpec` carries its fields) and by the board (:meth:`record`).
    A new axis of the protocol is one field here.

    Fields: ``envs`` (canonical ids), ``seeds``, ``epochs``, ``horizon`` (T), ``data`` (the
    data family), ``tracks``, ``batch_size`` (``fit``'s minibatch), ``episodes`` (the data
    budget K of this board: train on the first K train episodes; None: all), ``budget`` (the
    data-budget sub-boards ``budget/K<k>/`` run after the main sweep, each on
    ``budget_seeds``), ``source`` (``trained``, or ``zoo``: the shipped checkpoints scored
    as they are), ``families`` (the box families of the ``closed_loop_families`` track,
    :data:`~kcpo_gym.envs.box_families.FAMILIES`; naming any adds the track), each scored on
    ``family_episodes`` episodes from the test starts with boxes drawn from ``family_seed``,
    ``curve_scales`` (the symmetric scales of the ``closed_loop_curve`` track; None: the
    closed-loop OOD curve's boxes of :func:`~kcpo_gym.experts.ood_curve.closed_loop_curve_boxes`),
    ``control`` (policies run beside the sweep's on ``control_seeds`` only: the box board's
    blind baselines, a control on the same data).
    """

    envs: tuple[str, ...]
    seeds: tuple[int, ...]
    epochs: int
    horizon: int = 10
    data: str = "boxddp"
    tracks: tuple[str, ...] = ()
    batch_size: int = 100
    episodes: int | None = None
    budget: tuple[int, ...] = ()
    budget_seeds: tuple[int, ...] = (0, 1, 2)
    source: str = "trained"
    families: tuple[str, ...] = ()
    family_episodes: int = 40
    family_seed: int = 0
    curve_scales: tuple[float, ...] | None = None
    control: tuple[str, ...] = ()
    control_seeds: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self) -> None:
        from kcpo_gym.core.validation import check_int
        from kcpo_gym.envs import canonical_env_id
        from kcpo_gym.leaderboard.presets import _family
        from kcpo_gym.leaderboard.tracks import TRACKS

        def ints(name: str, values: Any, minimum: int) -> tuple[int, ...]:
            if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
                raise TypeError(f"{name}: expected a sequence of ints, got {values!r}")
            return tuple(check_int(name, v, minimum=minimum) for v in values)

        if isinstance(self.envs, str) or not self.envs:
            raise ValueError("envs: name at least one env")
        set_ = object.__setattr__  # frozen: normalised once, here
        set_(self, "envs", tuple(dict.fromkeys(canonical_env_id(e) for e in self.envs)))
        set_(self, "seeds", ints("seeds", self.seeds, 0))
        if not self.seeds:
            raise ValueError("seeds: name at least one seed")
        set_(self, "epochs", check_int("epochs", self.epochs, minimum=1))
        set_(self, "horizon", check_int("horizon", self.horizon, minimum=1))
        set_(self, "data", _family(self.data))
        set_(self, "tracks", tuple(self.tracks))
        for t in self.tracks:
            if t not in TRACKS:
                raise ValueError(f"unknown track {t!r}; known: {', '.join(TRACKS)}")
        set_(self, "batch_size", check_int("batch_size", self.batch_size, minimum=1))
        if self.episodes is not None:
            set_(self, "episodes", check_int("episodes", self.episodes, minimum=1))
        set_(self, "budget", ints("budget", self.budget, 1))
        set_(self, "budget_seeds", ints("budget_seeds", self.budget_seeds, 0)
             if self.budget else (0, 1, 2))  # no budget: its seeds are no part of the value
        if (self.episodes is not None or self.budget) and self.data == "boxddp":
            raise ValueError("episodes: the boxddp data has no episodes (a data budget needs "
                             "--data mpc or mpc-dense)")
        if self.source not in ("trained", "zoo"):
            raise ValueError(f"source: expected 'trained' or 'zoo', got {self.source!r}")
        self._box_families(ints)

    def _box_families(self, ints: Any) -> None:
        """Normalise the box families, the curve's scales and the control (in place, once)."""
        from kcpo_gym.core.validation import check_int
        from kcpo_gym.envs.box_families import FAMILIES

        set_ = object.__setattr__
        if isinstance(self.families, str):
            raise TypeError(f"families: expected a sequence of names, got {self.families!r}")
        set_(self, "families", tuple(dict.fromkeys(self.families)))
        for name in self.families:
            if name not in FAMILIES:
                raise ValueError(f"families: unknown box family {name!r}; known: "
                                 f"{', '.join(FAMILIES)}")
        if self.families:
            set_(self, "family_episodes", check_int("family_episodes", self.family_episodes,
                                                    minimum=1))
            set_(self, "family_seed", check_int("family_seed", self.family_seed, minimum=0))
            if "closed_loop_families" not in self.tracks:
                set_(self, "tracks", (*self.tracks, "closed_loop_families"))
        else:  # no families: their episodes and seed are no part of the value
            if "closed_loop_families" in self.tracks:
                raise ValueError("tracks: closed_loop_families needs the box families "
                                 "(--families)")
            set_(self, "family_episodes", 40)
            set_(self, "family_seed", 0)
        if self.curve_scales is not None:
            if isinstance(self.curve_scales, (str, bytes)) or not hasattr(self.curve_scales,
                                                                           "__iter__"):
                raise TypeError(f"curve_scales: expected a sequence of numbers, got "
                                f"{self.curve_scales!r}")
            scales = tuple(float(v) for v in self.curve_scales)
            if not scales or not all(v > 0 and v == v and v != float("inf") for v in scales):
                raise ValueError(f"curve_scales: expected positive finite scales, got "
                                 f"{self.curve_scales!r}")
            set_(self, "curve_scales", scales)
        if isinstance(self.control, str):
            raise TypeError(f"control: expected a sequence of policy names, got "
                            f"{self.control!r}")
        set_(self, "control", tuple(dict.fromkeys(self.control)))
        set_(self, "control_seeds", ints("control_seeds", self.control_seeds, 0)
             if self.control else (0, 1, 2))
        if self.control and not self.control_seeds:
            raise ValueError("control_seeds: name at least one seed")

    def dataset_id(self, env_id: str) -> str:
        """The dataset the runs on ``env_id`` train on (the data family's at T)."""
        from kcpo_gym.data.registry import family_dataset_id

        return family_dataset_id(env_id, self.horizon, self.data)

    def specs(self, policies: list[str], config: dict[str, dict[str, Any]] | None = None
              ) -> list[RunSpec]:
        """One :class:`RunSpec` per (env, policy, seed), in that order (identity not yet
        completed: the sweep resolves configs and sha256). ``ValueError`` naming an unknown
        policy; a broken plug-in fails here, before any run."""
        from kcpo_gym.policies import list_policies, policy_class

        known = list_policies(variants=True)
        control = [p for p in self.control if p not in policies]
        for name in [*policies, *control]:
            if name not in known:
                raise ValueError(f"unknown policy {name!r}; known: {', '.join(known)}")
            policy_class(name)
        seeds = {**{p: self.seeds for p in policies}, **{p: self.control_seeds for p in control}}
        return [RunSpec(env_id=e, policy=p, seed=s, epochs=self.epochs, horizon=self.horizon,
                        dataset_id=self.dataset_id(e), tracks=self.tracks,
                        config=dict((config or {}).get(p, {})), source=self.source,
                        train_episodes=self.episodes, batch_size=self.batch_size,
                        families=self.families, family_episodes=self.family_episodes,
                        family_seed=self.family_seed, curve_scales=self.curve_scales)
                for e in self.envs for p in [*policies, *control] for s in seeds[p]]

    def budget_board(self, k: int, available: int) -> Protocol:
        """The protocol of the data-budget sub-board ``budget/K<k>/``: the same sweep on the
        first ``k`` of the ``available`` train episodes, on :attr:`budget_seeds`, with as many
        gradient updates as the main runs (:func:`budget_epochs`), no budget and no control
        rows of its own."""
        return dataclasses.replace(self, seeds=self.budget_seeds, episodes=k, budget=(),
                                   epochs=budget_epochs(self.epochs, available, k), control=())

    def record(self) -> dict[str, Any]:
        """The protocol as a board records it (``leaderboard.json``'s ``protocol``, less what
        the sweep adds: policies, runs, sha256s)."""
        out: dict[str, Any] = {"envs": list(self.envs), "seeds": list(self.seeds),
                               "epochs": self.epochs, "horizon": self.horizon,
                               "tracks": list(self.tracks), "data": self.data,
                               "episodes": self.episodes, "batch_size": self.batch_size}
        if self.budget:
            out["budget"] = {"episodes": list(self.budget), "seeds": list(self.budget_seeds),
                             "dirs": [f"budget/K{k}" for k in self.budget]}
        if self.source != "trained":
            out["source"] = self.source
        if self.families:
            out["families"] = {"names": list(self.families), "episodes": self.family_episodes,
                               "seed": self.family_seed}
        if self.curve_scales is not None:
            out["curve_scales"] = list(self.curve_scales)
        if self.control:
            out["control"] = {"policies": list(self.control), "seeds": list(self.control_seeds)}
        return out

    @classmethod
    def from_record(cls, record: dict[str, Any], where: Any = "board") -> Protocol:
        """The protocol a board recorded (:meth:`record`; boards written before a field
        existed ran with its then only value: data ``boxddp``, batch 100, no budget).
        ``ValueError`` naming ``where`` and the field when it lacks one this version needs."""
        for name in ("envs", "seeds", "epochs", "horizon", "tracks"):
            if record.get(name) is None:
                raise ValueError(f"{where}: its protocol has no {name}; not a board this "
                                 "version can extend")
        budget = record.get("budget") or {}
        families = record.get("families") or {}
        control = record.get("control") or {}
        scales = record.get("curve_scales")
        try:
            return cls(envs=tuple(record["envs"]), seeds=tuple(record["seeds"]),
                       epochs=record["epochs"], horizon=record["horizon"],
                       data=record.get("data") or "boxddp", tracks=tuple(record["tracks"]),
                       batch_size=record.get("batch_size") or 100,
                       episodes=record.get("episodes"),
                       budget=tuple(budget.get("episodes", ())),
                       budget_seeds=tuple(budget.get("seeds", (0, 1, 2))),
                       source=record.get("source", "trained"),
                       families=tuple(families.get("names", ())),
                       family_episodes=families.get("episodes", 40),
                       family_seed=families.get("seed", 0),
                       curve_scales=None if scales is None else tuple(scales),
                       control=tuple(control.get("policies", ())),
                       control_seeds=tuple(control.get("seeds", (0, 1, 2))))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: its protocol: {exc}") from None

    def contradiction(self, given: dict[str, Any]) -> str | None:
        """The first explicit field of ``given`` ({field: value or None}) that differs from
        this protocol, as ``"<option> <value> (<field> <ours>)"``; None when all agree."""
        from kcpo_gym.envs import canonical_env_id

        for name, value in given.items():
            if value is None:
                continue
            ours = getattr(self, name)
            mine = value
            if name == "envs":
                mine = tuple(canonical_env_id(e) for e in value)
            if isinstance(ours, tuple) and mine is not None:
                mine = tuple(mine)
            if mine != ours:
                shown = " ".join(map(str, mine)) if isinstance(mine, tuple) else mine
                theirs = list(ours) if isinstance(ours, tuple) else ours
                return f"{PROTOCOL_OPTIONS.get(name, name)} {shown} ({name} {theirs})"
        return None


def budget_epochs(epochs: int, available: int, k: int) -> int:
    """The epochs of a data-budget run on ``k`` of ``available`` train episodes: as many
    gradient updates as the full run's ``epochs`` (``ceil(epochs · available / k)``), so that
    the budget measures data, not optimisation."""
    if not 1 <= k <= available:
        raise ValueError(f"budget: {k} episodes asked, the train split has {available}")
    return -(-epochs * available // k)


def build_protocol(preset: str | None = None, *, envs: Any = None, seeds: Any = None,
                   epochs: int | None = None, horizon: int | None = None,
                   data: str | None = None, tracks: Any = None,
                   batch_size: int | None = None, episodes: int | None = None,
                   budget: Any = None, budget_seeds: Any = None,
                   source: str = "trained", families: Any = None,
                   family_episodes: int | None = None, family_seed: int | None = None,
                   curve_scales: Any = None, control: Any = None,
                   control_seeds: Any = None) -> Protocol:
    """The :class:`Protocol` of a preset (default ``paper``) with every explicit field in
    place of the preset's (None: the preset's). The default envs are the data family's with a
    published dataset at T (:func:`~.presets.default_envs`)."""
    from kcpo_gym.leaderboard.presets import (
        BUDGET_SEEDS,
        DEFAULT_TRACKS,
        PRESETS,
        _family,
        _family_horizons,
        default_envs,
    )

    if preset is not None and preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    base = PRESETS[preset or "paper"]
    horizon = 10 if horizon is None else horizon
    data = _family(base.get("data", "boxddp") if data is None else data)
    if envs is None:
        envs = default_envs(horizon, data)
        if not envs:
            raise ValueError(f"horizon {horizon}: the {data} data family publishes no dataset "
                             f"at T={horizon} (it does at T="
                             f"{', '.join(map(str, _family_horizons(data))) or 'none'}; see "
                             "`kcpo-gym datasets list`)")
    if not list(envs):
        raise ValueError("envs: name at least one env")
    return Protocol(
        envs=tuple(envs), seeds=tuple(base["seeds"] if seeds is None else seeds),
        epochs=base["epochs"] if epochs is None else epochs, horizon=horizon, data=data,
        tracks=tuple(base.get("tracks", DEFAULT_TRACKS) if tracks is None else tracks),
        batch_size=base.get("batch_size", 100) if batch_size is None else batch_size,
        episodes=episodes, budget=tuple(base.get("budget", ()) if budget is None else budget),
        budget_seeds=tuple(BUDGET_SEEDS if budget_seeds is None else budget_seeds),
        source=source,
        families=tuple(base.get("families", ()) if families is None else families),
        family_episodes=base.get("family_episodes", 40) if family_episodes is None
        else family_episodes,
        family_seed=base.get("family_seed", 0) if family_seed is None else family_seed,
        curve_scales=base.get("curve_scales") if curve_scales is None else tuple(curve_scales),
        control=tuple(base.get("control", ()) if control is None else control),
        control_seeds=tuple(base.get("control_seeds", BUDGET_SEEDS) if control_seeds is None
                            else control_seeds))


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
    #: the box families of the ``closed_loop_families`` track, their episodes and draw seed,
    #: and the closed-loop curve's scales (None: the default boxes); in the identity only
    #: when set, so a run stored before they existed is a run with none
    families: tuple[str, ...] = ()
    family_episodes: int = 40
    family_seed: int = 0
    curve_scales: tuple[float, ...] | None = None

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
                "source": self.source, **self.box_identity()}

    def box_identity(self) -> dict[str, Any]:
        """The box families' and curve scales' part of the identity: ``families``,
        ``family_episodes``, ``family_seed`` (with families) and ``curve_scales`` (when not
        the default), absent otherwise (a stored run without them has none)."""
        out: dict[str, Any] = {}
        if self.families:
            out.update(families=list(self.families), family_episodes=self.family_episodes,
                       family_seed=self.family_seed)
        if self.curve_scales is not None:
            out["curve_scales"] = list(self.curve_scales)
        return out


def bytes_read(dataset: Any, curve: Any = None) -> dict[str, Any]:
    """The identity of the bytes a run read: the sha256 of the dataset file loaded and of the
    OOD-curve file (``curve``, or None), and ``published``: whether both are the published
    files (the manifest's sha256). A generated copy that differs from the published bytes, by
    one ulp of one label, is other data: ``published`` false, and its sha256 its own."""
    from kcpo_gym.data import get_entry
    from kcpo_gym.data.registry import _sha256_cached

    out: dict[str, Any] = {"dataset_sha256": _sha256_cached(Path(dataset.path))}
    published = True
    for ds, key in ((dataset, "dataset_sha256"), (curve, "ood_curve_sha256")):
        if ds is None:
            continue
        sha = out[key] = _sha256_cached(Path(ds.path))
        try:
            published &= get_entry(ds.dataset_id).sha256 == sha
        except ValueError:  # not in the manifest
            published = False
    out["published"] = bool(published)
    return out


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
        curve = None if spec.ood_curve_dataset_id is None else load(spec.ood_curve_dataset_id)
        record.update(bytes_read(dataset, curve))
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
        context = EvalContext(spec.env_id, spec.horizon, dataset, ood_curve=curve,
                              families=spec.families, family_episodes=spec.family_episodes,
                              family_seed=spec.family_seed, curve_scales=spec.curve_scales)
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
        for other in ("closed_loop_curve_max_violation", "families_max_violation"):
            if "closed_loop_max_violation" in metrics and other in metrics:
                metrics["closed_loop_max_violation"] = max(
                    metrics["closed_loop_max_violation"], metrics.pop(other))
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
