"""A sweep: every (env, policy, seed) of a protocol trained and scored, resumed from the runs
already stored, and aggregated into a board (:func:`run`).

Its steps: the protocol from the arguments, a preset (:mod:`~.presets`) or a ``--baseline``
board (:mod:`~.baseline`); one :class:`~.protocol.RunSpec` per run (:func:`_specs`, or
:func:`_zoo_specs` for the shipped checkpoints), its identity completed (:func:`_resolved`:
the resolved config, the datasets' sha256); the stored runs of the same identity reused
(:func:`_stored`), the others executed (:mod:`~.executors`) and written through the journal of
temporary names (:mod:`~.journal`), then the board (:mod:`~.board`); with a data budget, the
same sweep on the first K train episodes (:func:`budget_epochs`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from kcpo_gym.core.files import file_lock, probe_writable
from kcpo_gym.leaderboard.baseline import (
    _baseline_protocol,
    _copy_baseline_runs,
    _occupant,
    _warn_platform,
)
from kcpo_gym.leaderboard.board import Leaderboard, write_board
from kcpo_gym.leaderboard.journal import TemporaryNames, recover
from kcpo_gym.leaderboard.presets import (
    BUDGET_SEEDS,
    DEFAULT_TRACKS,
    PRESETS,
    _family,
    _family_horizons,
    default_envs,
)
from kcpo_gym.leaderboard.schema import validate_run

__all__ = ["budget_epochs", "run"]


def _specs(envs, policies, seeds, epochs, horizon, tracks, config, data="boxddp",
           episodes=None, batch_size=100):
    from kcpo_gym.core.validation import check_int
    from kcpo_gym.data.registry import family_dataset_id
    from kcpo_gym.envs import canonical_env_id
    from kcpo_gym.leaderboard.protocol import RunSpec
    from kcpo_gym.leaderboard.tracks import TRACKS
    from kcpo_gym.policies import list_policies, policy_class

    envs = [canonical_env_id(e) for e in envs]
    known = list_policies()
    for name in policies:
        if name not in known:
            raise ValueError(f"unknown policy {name!r}; known: {', '.join(known)}")
        policy_class(name)  # a broken plug-in fails here, before any run
    seeds = [check_int("seed", s, minimum=0) for s in seeds]
    if not seeds:
        raise ValueError("seeds: name at least one seed")
    epochs = check_int("epochs", epochs, minimum=1)
    horizon = check_int("horizon", horizon, minimum=1)
    for t in tracks:
        if t not in TRACKS:
            raise ValueError(f"unknown track {t!r}; known: {', '.join(TRACKS)}")
    if episodes is not None:
        episodes = check_int("episodes", episodes, minimum=1)
        if data == "boxddp":
            raise ValueError("episodes: the boxddp data has no episodes (a data budget needs "
                             "--data mpc or mpc-dense)")
    return [RunSpec(env_id=e, policy=p, seed=s, epochs=epochs, horizon=horizon,
                    dataset_id=family_dataset_id(e, horizon, data),
                    tracks=tuple(tracks), config=dict((config or {}).get(p, {})),
                    train_episodes=episodes,
                    batch_size=check_int("batch_size", batch_size, minimum=1))
            for e in envs for p in policies for s in seeds]


def _zoo_specs(envs, policies, horizon, tracks):
    """One ``zoo`` run per (env, policy) the zoo ships: its seed, epochs and dataset."""
    import dataclasses

    from kcpo_gym.policies.zoo import read_manifest, zoo_id

    manifest = read_manifest()
    specs = []
    for spec in _specs(envs, policies, [0], 1, horizon, tracks, None):
        key = zoo_id(spec.policy, spec.env_id, horizon)
        entry = manifest.get(key)
        if entry is None:
            raise ValueError(f"pretrained: the zoo has no {key}; see `kcpo-gym zoo list`")
        specs.append(dataclasses.replace(spec, seed=entry["seed"], epochs=entry["epochs"],
                                         dataset_id=entry["dataset_id"], source="zoo"))
    return specs


def run(envs: Sequence[str] | None = None, policies: Sequence[str] | None = None,
        seeds: Iterable[int] | None = None, epochs: int | None = None,
        horizon: int | None = None, executor: str = "process", workers: int | None = None,
        address: str | None = None, out_dir: str | os.PathLike[str] = "results/leaderboard",
        preset: str | None = None, progress: bool = True,
        tracks: Sequence[str] | None = None, config: dict[str, dict[str, Any]] | None = None,
        figures: bool = True, html: bool = True,
        baseline: str | os.PathLike[str] | None = None, pretrained: bool = False,
        data: str | None = None, episodes: int | None = None,
        budget: Sequence[int] | None = None, batch_size: int | None = None,
        run_missing: bool = True) -> Leaderboard:
    """Train and score every (env, policy, seed) of the sweep, then aggregate.

    Args:
        envs: env ids or short names (default every env with a published dataset).
        policies: registered policy names (default all: built-ins and plug-ins).
        seeds, epochs: the sweep (default the preset's, else ``paper``'s).
        horizon: T of the datasets and policies (default 10).
        executor, workers, address: where the runs execute (:mod:`~.executors`).
        out_dir: the results directory (layout in :mod:`~.schema`).
        preset: ``smoke``, ``quick``, ``paper`` or ``mpc`` (explicit arguments override it).
        progress: show a progress bar over runs.
        tracks: the tracks to run (default :data:`~.presets.DEFAULT_TRACKS`).
        config: per-policy constructor keywords, ``{policy: {key: value}}``.
        figures: write the PNG figures; html: write ``leaderboard.html``.
        baseline: a published board's directory: its protocol is the sweep's (an explicit
            argument that contradicts it is a ``ValueError`` naming it), its runs join this
            board (copied, marked ``reused_from``, each checked against the sweep's run
            identity in every field but policy and config), and only what it lacks is run.
        pretrained: score the shipped zoo checkpoints of (policy, env) as they are, with no
            training (seed 0 and the zoo's epochs; ``kcpo-gym demo``).
        data: the data family (:data:`~kcpo_gym.data.registry.DATA_FAMILIES`): ``boxddp``
            (default, the paper's), ``mpc`` (the receding-horizon datasets; the ``mpc``
            preset's) or ``mpc-dense`` (their every-step v1; the ``mpc-dense`` preset's); it
            sets the default envs (:data:`~.presets.FAMILY_ENVS`) and each run's dataset.
        episodes: the data budget K: train on the first K train episodes of a receding-horizon
            dataset (None: all); part of the run identity.
        batch_size: ``fit``'s minibatch size (default the preset's, else 100); part of the
            run identity.
        budget: after the sweep, the data-budget sweeps: for each K the same sweep on the
            first K train episodes with :data:`~.presets.BUDGET_SEEDS`, as a board of its own under
            ``out_dir/budget/K<k>/`` (default the preset's; the main board's protocol records
            them and its figures plot them).
        run_missing: False: run nothing, write the boards (and the budget sub-boards) of the
            runs already stored; a board that lacks runs of the sweep says so in its
            protocol's ``partial`` (``"122 of 160 runs ..."``). A long sweep committed as it
            goes is written so, and resumed later by the same call with ``run_missing=True``.

    A run whose file exists with the same run identity (:data:`~.schema.IDENTITY_FIELDS`) is
    not redone (a killed sweep resumes); a stored run with another identity is refused
    (``ValueError`` naming the field), never reused; a failed run is retried. A run that fails
    here is recorded as failed (``Leaderboard.failed``) and the sweep goes on. Every file is
    written atomically; only the temporary names this sweep created are ever removed.
    """
    if preset is not None and preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    base_board = None
    if baseline is not None:
        from kcpo_gym.leaderboard.schema import read_board

        if preset is not None:
            raise ValueError("preset: a --baseline board sets the protocol; drop --preset")
        from kcpo_gym.leaderboard.published import resolve_board

        baseline = resolve_board(baseline)  # a published board's name -> its shipped directory
        base_board = read_board(baseline)
        envs, seeds, epochs, horizon, tracks, data, episodes = _baseline_protocol(
            {"data": "boxddp", **base_board["protocol"]}, baseline, envs=envs, seeds=seeds,
            epochs=epochs, horizon=horizon, tracks=tracks, data=data, episodes=episodes)
    base = PRESETS[preset or "paper"]
    seeds = list(base["seeds"] if seeds is None else seeds)
    epochs = base["epochs"] if epochs is None else epochs
    horizon = 10 if horizon is None else horizon
    tracks = tuple(base.get("tracks", DEFAULT_TRACKS)) if tracks is None else tuple(tracks)
    batch_size = base.get("batch_size", 100) if batch_size is None else batch_size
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
    if policies is None:
        from kcpo_gym.policies import list_policies

        policies = list_policies()
    if pretrained:
        if baseline is not None or config or data != "boxddp":
            raise ValueError("pretrained: the zoo's checkpoints are scored as shipped (no "
                             "baseline, no config, their boxddp data)")
        specs = _zoo_specs(envs, policies, horizon, tracks)
        seeds, epochs = [0], sorted({s.epochs for s in specs})[-1]
    else:
        specs = _specs(envs, policies, seeds, epochs, horizon, tracks, config, data, episodes,
                       batch_size)
    budget = base.get("budget") if budget is None else budget
    out = Path(out_dir)
    probe_writable(out, is_dir=True)
    if base_board is not None:
        if Path(baseline).resolve() == out.resolve():
            raise ValueError(f"baseline: {baseline} is the output directory; name another --out")
        policies = list(dict.fromkeys([*base_board["protocol"]["policies"], *policies]))
        specs = _specs(envs, policies, seeds, epochs, horizon, tracks, config, data, episodes,
                       batch_size)
    with file_lock(out / "leaderboard"):  # one sweep at a time writes into a directory
        journal = TemporaryNames(out / ".leaderboard-temporaries")
        journal.remove_leftovers()
        recover(out)  # a re-scoring that a kill interrupted: finished or undone first
        specs = [_resolved(spec) for spec in specs]
        copied: set[str] = set()
        if base_board is not None:
            copied = _copy_baseline_runs(Path(baseline), base_board, specs, out, journal)
        board = _sweep(specs, out, seeds, epochs, horizon, policies, tracks, executor, workers,
                       address, progress, figures, html, journal,
                       None if baseline is None else str(baseline), data, copied, episodes,
                       _budget_protocol(budget), run_missing)
        journal.close()
    if budget:
        # the data budget: the same sweep on the first K train episodes, 3 seeds, one board
        # per K under out/budget/K<k>, as many gradient updates as the full runs (epochs
        # scaled by all/K); then the main board again, with its budget figure
        available = _train_episodes(specs[0].dataset_id)
        for k in budget:
            run(envs=envs, policies=policies, seeds=BUDGET_SEEDS,
                epochs=budget_epochs(epochs, available, k),
                horizon=horizon, executor=executor, workers=workers, address=address,
                out_dir=out / "budget" / f"K{k}", progress=progress, tracks=tracks,
                config=config, figures=False, html=html, data=data, episodes=k, budget=(),
                batch_size=batch_size, run_missing=run_missing)
        with file_lock(out / "leaderboard"):
            journal = TemporaryNames(out / ".leaderboard-temporaries")
            board = write_board(out, board.runs, board.board["protocol"], figures=figures,
                                html=html, journal=journal)
            journal.close()
    return board


def budget_epochs(epochs: int, available: int, k: int) -> int:
    """The epochs of a data-budget run on ``k`` of ``available`` train episodes: as many
    gradient updates as the full run's ``epochs`` (``ceil(epochs · available / k)``), so that
    the budget measures data, not optimisation."""
    if not 1 <= k <= available:
        raise ValueError(f"budget: {k} episodes asked, the train split has {available}")
    return -(-epochs * available // k)


def _train_episodes(dataset_id: str) -> int:
    """The number of train episodes of a receding-horizon dataset."""
    import numpy as np

    from kcpo_gym.data import load

    split = load(dataset_id)["train"]
    if "episode" not in split:
        raise ValueError(f"budget: {dataset_id} has no episodes (a data budget needs --data "
                         "mpc or mpc-dense)")
    return int(np.max(split["episode"])) + 1


def _budget_protocol(budget: Sequence[int] | None) -> dict[str, Any] | None:
    """The main board's record of its data-budget sweeps (None without them)."""
    if not budget:
        return None
    from kcpo_gym.core.validation import check_int

    return {"episodes": [check_int("budget", k, minimum=1) for k in budget],
            "seeds": list(BUDGET_SEEDS),
            "dirs": [f"budget/K{k}" for k in budget]}


def _dataset_sha256(dataset_id: str) -> str:
    """The sha256 of the dataset file a run trains on (the manifest's when published)."""
    from kcpo_gym.core.files import sha256_file
    from kcpo_gym.data import get_entry, load

    try:
        entry = get_entry(dataset_id)
    except ValueError:
        entry = None
    if entry is not None and entry.sha256 is not None:
        return entry.sha256
    return sha256_file(load(dataset_id, generate=True, progress=False).path)


_RESOLVED: dict[str, Any] = {}


def _resolved(spec: Any) -> Any:
    """``spec`` with its identity completed: the dataset's sha256, the policy's full config
    (the constructor's defaults filled in, as the run file records them) and the OOD-curve
    dataset of its data family with its sha256 (generated here, once, when not published)."""
    import dataclasses

    from kcpo_gym import policies

    key = json.dumps([spec.env_id, spec.policy, spec.horizon, spec.config, spec.source],
                     sort_keys=True)
    if key not in _RESOLVED:
        policy = (policies.load_pretrained(spec.policy, spec.env_id, horizon=spec.horizon)
                  if spec.source == "zoo" else
                  policies.make(spec.policy, spec.env_id, horizon=spec.horizon, seed=0,
                                **spec.config))
        _RESOLVED[key] = policy.config
    curve_id = None
    if "ood_curve" in spec.tracks:
        from kcpo_gym.experts.ood_curve import family_ood_curve_id

        curve_id = family_ood_curve_id(spec.dataset_id)
    for dataset_id in filter(None, (spec.dataset_id, curve_id)):
        if f"sha256:{dataset_id}" not in _RESOLVED:
            _RESOLVED[f"sha256:{dataset_id}"] = _dataset_sha256(dataset_id)
    return dataclasses.replace(
        spec, resolved_config=_RESOLVED[key],
        dataset_sha256=_RESOLVED[f"sha256:{spec.dataset_id}"], ood_curve_dataset_id=curve_id,
        ood_curve_sha256=None if curve_id is None else _RESOLVED[f"sha256:{curve_id}"])


def _stored(out: Path, spec: Any) -> dict[str, Any] | None:
    """The reusable stored run of ``spec``: None when missing, broken or failed (redo it);
    ``ValueError`` naming the field when it is another run (another identity). A baseline's
    copied run (``reused_from``) was checked against the sweep in every field but its config
    when it was copied, and is compared so again."""
    from kcpo_gym.leaderboard.schema import RUN_VERSION, identity_mismatch, run_path

    path = run_path(out, spec.name)
    run = _occupant(path)
    if run is None:
        return None
    where = f"{path}: another run is stored under this name"
    if run.get("format_version") != RUN_VERSION:
        raise ValueError(f"{where}: format_version: the run has {run.get('format_version')!r}, "
                         f"the sweep writes {RUN_VERSION} (use another --out)")
    try:
        validate_run(run)
    except ValueError:
        return None
    mismatch = identity_mismatch(run, spec.identity(),
                                 ignore=("config",) if run.get("reused_from") else ())
    if mismatch is not None:
        raise ValueError(f"{where}: {mismatch} (use another --out, or remove the run)")
    if run["status"] != "ok":
        return None
    # a board commits its run files, not its checkpoints (.gitignore): a run whose checkpoint
    # is not here stands on its stored metrics and costs (the checkpoint is written first, so
    # a missing one was removed, not half-written)
    return run


def _warn_checkpoints(out: Path, runs: list[dict[str, Any]]) -> None:
    """One warning when reused runs have no checkpoint here (their scores are kept)."""
    import warnings

    gone = [r for r in runs if r.get("checkpoint") and not r.get("reused_from")
            and not (out / r["checkpoint"]).is_file()]
    if gone:
        warnings.warn(f"resuming {out}: {len(gone)} of the {len(runs)} stored runs have no "
                      "checkpoint here (a board commits its runs, not its checkpoints); their "
                      "stored metrics are reused", stacklevel=3)


def _ensure_datasets(todo: list[Any]) -> None:
    """Make every dataset the runs to do read available here, once, before any worker starts:
    a cached, shipped or downloaded copy, else generated now (``load(id, generate=True)``: the
    first use of a published set that does not ship), so that workers never race to generate
    one. One that cannot be had (no copy, no remote, a generation that fails) is warned about
    in one line, and its runs fail on the board with the loader's reason."""
    import warnings

    from kcpo_gym.data import load

    for dataset_id in dict.fromkeys(i for s in todo
                                    for i in (s.dataset_id, s.ood_curve_dataset_id) if i):
        try:
            load(dataset_id, generate=True, progress=False)
        except Exception as exc:  # noqa: BLE001 - the runs record it; the sweep goes on
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            warnings.warn(f"dataset {dataset_id!r} could not be had here ({first}); its runs "
                          "will fail", stacklevel=3)


def _sweep(specs, out, seeds, epochs, horizon, policies, tracks, executor, workers, address,
           progress, figures, html, journal, baseline=None, data="boxddp",
           copied: Iterable[str] = (), episodes: int | None = None,
           budget: dict[str, Any] | None = None, run_missing: bool = True) -> Leaderboard:
    """Run what ``out`` lacks of ``specs`` (stored runs of the same identity are reused, with
    one warning when any was computed on another platform; ``copied``: the runs just copied
    from the baseline, warned about there), write every run file, then the board (without
    ``run_missing``: the board of the stored runs, ``partial`` when some are missing)."""
    import time

    from tqdm.auto import tqdm

    from kcpo_gym.leaderboard.executors import execute
    from kcpo_gym.leaderboard.schema import METRICS_VERSION, run_path

    start = time.perf_counter()
    runs: dict[str, dict[str, Any]] = {}
    todo = []
    for spec in specs:
        stored = _stored(out, spec)
        if stored is not None:
            runs[spec.name] = stored
        else:
            todo.append(spec)
    _warn_platform([(name, run) for name, run in runs.items() if name not in copied],
                   f"resuming {out}")
    _warn_checkpoints(out, [run for name, run in runs.items() if name not in copied])
    missing = [] if run_missing else todo
    todo = todo if run_missing else []
    _ensure_datasets(todo)
    with tqdm(total=len(specs), initial=len(runs), desc="leaderboard runs", unit="run",
              disable=not progress) as bar:
        for spec, result, checkpoint in execute(todo, executor, workers, address):
            validate_run(result)
            if checkpoint is not None:  # first: a run file implies its checkpoint
                journal.write(out / result["checkpoint"], checkpoint)
            journal.write_json(run_path(out, spec.name), result)
            runs[spec.name] = result
            bar.update()
    ordered = [runs[s.name] for s in specs if s.name in runs]
    protocol = {"envs": list(dict.fromkeys(s.env_id for s in specs)),
                "policies": list(policies), "seeds": seeds, "epochs": epochs,
                "horizon": horizon, "tracks": list(tracks), "data": data,
                "episodes": episodes, "batch_size": specs[0].batch_size if specs else 100,
                "metrics_version": METRICS_VERSION,
                "dataset_ids": sorted({s.dataset_id for s in specs}),
                "dataset_sha256": {s.dataset_id: s.dataset_sha256 for s in specs},
                "runs": len(ordered), "runs_reused": len(ordered) - len(todo),
                "runs_failed": sum(r["status"] == "failed" for r in ordered),
                "baseline": baseline,
                "wall_s": time.perf_counter() - start if run_missing else None}
    if missing:
        protocol["partial"] = (f"{len(ordered)} of {len(specs)} runs of the sweep so far "
                               "(the sweep resumes)")
    curves = sorted({s.ood_curve_dataset_id for s in specs if s.ood_curve_dataset_id})
    if curves:
        protocol["ood_curve_dataset_ids"] = curves
    if budget is not None:
        protocol["budget"] = budget
    return write_board(out, ordered, protocol, figures=figures, html=html, journal=journal)
