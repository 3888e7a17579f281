"""A sweep: every (env, policy, seed) of a :class:`~.protocol.Protocol` trained and scored,
resumed from the runs already stored, and aggregated into a board (:func:`run`), with its
data-budget sub-boards.

Its steps: the protocol (one value: built by the CLI, from a preset, or taken whole from a
``--baseline`` board, :mod:`~.baseline`); one :class:`~.protocol.RunSpec` per run
(:meth:`~.protocol.Protocol.specs`, or :func:`_zoo_specs` for the shipped checkpoints), its
identity completed (:func:`_resolved`: the resolved config, the sha256 of the bytes a run
would read here); the stored runs of the same identity reused (:func:`_stored`), the others'
datasets made available (:func:`_ensure_datasets`: had, or one line naming the id and the
three ways to get it) and executed (:mod:`~.executors`), every file written through the
journal of temporary names (:mod:`~.journal`), then the board (:mod:`~.board`); with a data
budget, the same sweep on the first K train episodes into ``budget/K<k>/``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from kcpo_gym.core.files import file_lock, probe_writable
from kcpo_gym.leaderboard.baseline import (
    _copy_baseline_runs,
    _occupant,
    _warn_platform,
    baseline_protocol,
)
from kcpo_gym.leaderboard.board import Leaderboard, write_board
from kcpo_gym.leaderboard.journal import TemporaryNames, recover
from kcpo_gym.leaderboard.protocol import (
    PROTOCOL_OPTIONS,
    Protocol,
    budget_epochs,
    build_protocol,
)
from kcpo_gym.leaderboard.schema import validate_run

__all__ = ["budget_epochs", "run", "sweep_protocol"]


def _zoo_specs(protocol: Protocol, policies: Sequence[str]) -> list[Any]:
    """One ``zoo`` run per (env, policy) the zoo ships: its seed, epochs and dataset."""
    import dataclasses

    from kcpo_gym.policies.zoo import read_manifest, zoo_id

    manifest = read_manifest()
    specs = []
    for spec in dataclasses.replace(protocol, seeds=(0,), epochs=1).specs(list(policies)):
        key = zoo_id(spec.policy, spec.env_id, protocol.horizon)
        entry = manifest.get(key)
        if entry is None:
            raise ValueError(f"pretrained: the zoo has no {key}; see `kcpo-gym zoo list`")
        specs.append(dataclasses.replace(spec, seed=entry["seed"], epochs=entry["epochs"],
                                         dataset_id=entry["dataset_id"], source="zoo"))
    return specs


def _the_protocol(protocol: Protocol | None, preset: str | None, baseline: Any,
                  pretrained: bool, fields: dict[str, Any]
                  ) -> tuple[Protocol, Path | None, dict[str, Any] | None]:
    """The sweep's protocol, the baseline board's directory and its board (None without one).
    ``protocol`` is taken as it is; else the baseline's (whole: every field, the budget
    included; an explicit field or ``protocol`` that contradicts it is a ``ValueError``
    naming the option), else :func:`~.protocol.build_protocol` of the preset and fields."""
    unknown = sorted(set(fields) - set(PROTOCOL_OPTIONS))
    if unknown:
        raise TypeError(f"run() got unexpected keyword argument(s): {', '.join(unknown)}")
    given = {k: v for k, v in fields.items() if v is not None}
    if protocol is not None and (given or preset is not None):
        raise ValueError(f"protocol: given whole, so {', '.join([*given] or ['preset'])} "
                         "cannot be given too (set it on the protocol)")
    if baseline is not None:
        if preset is not None:
            raise ValueError("preset: a --baseline board sets the protocol; drop --preset")
        if pretrained:
            raise ValueError("pretrained: the zoo's checkpoints are scored as shipped (no "
                             "baseline)")
        where, board, theirs = baseline_protocol(baseline)
        if protocol is not None:
            given = {name: getattr(protocol, name) for name in PROTOCOL_OPTIONS}
        wrong = theirs.contradiction(given)
        if wrong is not None:
            raise ValueError(f"{wrong.split(' (')[0]} contradicts the baseline board {where} "
                             f"({wrong.split(' (', 1)[1]}; leave it out to use the baseline's")
        return theirs, where, board
    if protocol is None:
        protocol = build_protocol(preset, source="zoo" if pretrained else "trained", **given)
    elif not isinstance(protocol, Protocol):
        raise TypeError(f"protocol: expected a Protocol, got {type(protocol).__name__}")
    return protocol, None, None


def sweep_protocol(preset: str | None = None, baseline: str | os.PathLike[str] | None = None,
                   **given: Any) -> Protocol:
    """The protocol a sweep of ``preset`` (or of the ``baseline`` board, whole) with the
    explicit fields ``given`` (None: not given) runs: what the CLI hands :func:`run`.
    ``ValueError`` naming the option that contradicts the baseline."""
    return _the_protocol(None, preset, baseline, False, given)[0]


def run(protocol: Protocol | None = None, policies: Sequence[str] | None = None,
        out_dir: str | os.PathLike[str] = "results/leaderboard", executor: str = "process",
        workers: int | None = None, address: str | None = None, *, progress: bool = True,
        figures: bool = True, html: bool = True, config: dict[str, dict[str, Any]] | None = None,
        baseline: str | os.PathLike[str] | None = None, pretrained: bool = False,
        run_missing: bool = True, preset: str | None = None, **fields: Any) -> Leaderboard:
    """Train and score every (env, policy, seed) of the protocol, then aggregate.

    Args:
        protocol: what every run is asked (:class:`~.protocol.Protocol`: envs, seeds, epochs,
            horizon, data family, tracks, batch size, data budget, ...). Without it, the
            protocol is built from ``preset`` (default ``paper``) and the protocol's fields
            given as keywords (``envs=``, ``seeds=``, ``epochs=``, ``horizon=``, ``data=``,
            ``tracks=``, ``batch_size=``, ``episodes=``, ``budget=``; see
            :func:`~.protocol.build_protocol`), or taken whole from ``baseline``.
        policies: registered policy names (default the preset's, else all: built-ins and
            plug-ins; the rows that read the box, ``reflexnet+box``, ..., by name). The
            protocol's ``control`` policies run beside them on its ``control_seeds``.
        out_dir: the results directory (layout in :mod:`~.schema`).
        executor, workers, address: where the runs execute (:mod:`~.executors`).
        progress: show a progress bar over runs.
        figures: write the PNG figures; html: write ``leaderboard.html``.
        config: per-policy constructor keywords, ``{policy: {key: value}}``.
        baseline: a board's directory or a published board's name (``paper-T10``,
            ``mpc-T10``, ``mpc-T10-v1``): its whole protocol is the sweep's (a field given
            that contradicts it is a ``ValueError`` naming the option), its runs join this
            board (copied, marked ``reused_from``, each checked against the sweep's run
            identity in every field but policy and config), its budget sub-boards those of
            this board's, and only what it lacks is run.
        pretrained: score the shipped zoo checkpoints of (policy, env) as they are, with no
            training (seed 0 and the zoo's epochs; ``kcpo-gym demo``).
        run_missing: False: run nothing and read no dataset: write the boards (and the budget
            sub-boards) of the runs already stored, failed ones counted; a board that lacks
            runs of the sweep says so in its protocol's ``partial`` (``"122 of 160 runs
            ..."``). A long sweep committed as it goes is written so, and resumed later by the
            same call with ``run_missing=True``.

    A run whose file exists with the same run identity (:data:`~.schema.IDENTITY_FIELDS`) is
    not redone (a killed sweep resumes); a stored run with another identity is refused
    (``ValueError`` naming the field), never reused; a failed run is retried. A run that fails
    here is recorded as failed (``Leaderboard.failed``, sub-boards included) and the sweep goes
    on. The runs to do get their datasets first (cached, shipped, fetched or generated; a
    ``ValueError`` naming the id and the three ways to get it when none works). Every file is
    written atomically; only the temporary names this sweep created are ever removed.
    """
    protocol, base_dir, base_board = _the_protocol(protocol, preset, baseline, pretrained,
                                                   fields)
    if policies is None:
        from kcpo_gym.leaderboard.presets import preset_policies
        from kcpo_gym.policies import list_policies

        policies = preset_policies(preset) or list_policies()
    policies = list(policies)
    if base_board is not None:
        policies = list(dict.fromkeys([*base_board["protocol"]["policies"], *policies]))
    if protocol.source == "zoo":
        if config or protocol.data != "boxddp":
            raise ValueError("pretrained: the zoo's checkpoints are scored as shipped (no "
                             "config, their boxddp data)")
        specs = _zoo_specs(protocol, policies)
    else:
        specs = protocol.specs(policies, config)
    out = Path(out_dir)
    probe_writable(out, is_dir=True)
    if base_dir is not None and base_dir.resolve() == out.resolve():
        raise ValueError(f"baseline: {baseline} is the output directory; name another --out")
    with file_lock(out / "leaderboard"):  # one sweep at a time writes into a directory
        journal = TemporaryNames(out / ".leaderboard-temporaries")
        journal.remove_leftovers()
        recover(out)  # a re-scoring that a kill interrupted: finished or undone first
        specs = [_resolved(spec) for spec in specs]
        copied: set[str] = set()
        if base_board is not None:
            copied = _copy_baseline_runs(base_dir, base_board, specs, out, journal)
        board = _sweep(protocol, specs, out, policies, executor, workers, address, progress,
                       figures, html, journal, None if base_dir is None else str(baseline),
                       copied, run_missing)
        journal.close()
    if protocol.budget:
        # the data budget: the same sweep on the first K train episodes, as many gradient
        # updates as the full runs, one board per K under out/budget/K<k>; then the main board
        # again, with its budget figure
        available = _train_episodes(protocol.dataset_id(protocol.envs[0]))
        for k in protocol.budget:
            sub_baseline = None
            if base_dir is not None:
                sub_baseline = base_dir / "budget" / f"K{k}"
                if not (sub_baseline / "leaderboard.json").is_file():
                    raise ValueError(f"baseline {base_dir}: its protocol has the data budget "
                                     f"K={k} but no board budget/K{k}/")
            sub = run(protocol.budget_board(k, available), policies, out / "budget" / f"K{k}",
                      executor, workers, address, progress=progress, figures=False, html=html,
                      config=config, baseline=sub_baseline, run_missing=run_missing)
            board.sub_boards[f"budget/K{k}"] = sub
        with file_lock(out / "leaderboard"):
            journal = TemporaryNames(out / ".leaderboard-temporaries")
            subs = board.sub_boards
            board = write_board(out, board.runs, board.board["protocol"], figures=figures,
                                html=html, journal=journal)
            board.sub_boards.update(subs)
            journal.close()
    return board


def _train_episodes(dataset_id: str) -> int:
    """The number of train episodes of a receding-horizon dataset: the manifest's record of a
    published one (no file is read), else the local copy's."""
    import numpy as np

    from kcpo_gym.data import get_entry, load

    try:
        entry = get_entry(dataset_id)
    except ValueError:
        entry = None
    episodes = ((entry.expert or {}).get("parameters", {}).get("episodes")
                if entry is not None and entry.sha256 is not None else None)
    if isinstance(episodes, dict) and isinstance(episodes.get("train"), int):
        return episodes["train"]
    split = load(dataset_id)["train"]
    if "episode" not in split:
        raise ValueError(f"budget: {dataset_id} has no episodes (a data budget needs --data "
                         "mpc or mpc-dense)")
    return int(np.max(split["episode"])) + 1


def _dataset_sha256(dataset_id: str) -> str:
    """The manifest's sha256 of a published dataset, else the sha256 of its local copy
    (generated here when there is none); the upgrade of format-1 and -2 run files
    (:mod:`~.rescore`) takes a published one on trust."""
    from kcpo_gym.core.files import sha256_file
    from kcpo_gym.data import get_entry, load

    try:
        entry = get_entry(dataset_id)
    except ValueError:
        entry = None
    if entry is not None and entry.sha256 is not None:
        return entry.sha256
    return sha256_file(load(dataset_id, generate=True, progress=False).path)


def _expected_sha256(dataset_id: str) -> str | None:
    """The sha256 of the bytes a run of ``dataset_id`` would read here, read without
    generating, downloading or opening more than the file's header: the first good local
    copy (cache, shipped, generated), else the manifest's published sha256, else None (not
    published and not here: had before any run reads it)."""
    from kcpo_gym.data import get_entry
    from kcpo_gym.data.registry import _sha256_cached, check_copy, local_copies

    try:
        entry = get_entry(dataset_id)
    except ValueError:
        entry = None
    for source, path in local_copies(dataset_id):
        if path.is_file() and check_copy(path, dataset_id,
                                         None if source == "generated" else entry) is None:
            return _sha256_cached(path)
    return None if entry is None else entry.sha256


_CONFIGS: dict[str, Any] = {}


def _resolved(spec: Any, sha256: dict[str, str | None] | None = None) -> Any:
    """``spec`` with its identity completed: the policy's full config (the constructor's
    defaults filled in, as the run file records them), the OOD-curve dataset of its data
    family, and the sha256 of the bytes each dataset a run reads (``sha256``: {id: sha256},
    e.g. of the copies just had; else :func:`_expected_sha256`)."""
    import dataclasses

    from kcpo_gym import policies

    key = json.dumps([spec.env_id, spec.policy, spec.horizon, spec.config, spec.source],
                     sort_keys=True)
    if key not in _CONFIGS:
        policy = (policies.load_pretrained(spec.policy, spec.env_id, horizon=spec.horizon)
                  if spec.source == "zoo" else
                  policies.make(spec.policy, spec.env_id, horizon=spec.horizon, seed=0,
                                **spec.config))
        _CONFIGS[key] = policy.config
    curve_id = None
    if "ood_curve" in spec.tracks:
        from kcpo_gym.experts.ood_curve import family_ood_curve_id

        curve_id = family_ood_curve_id(spec.dataset_id)

    def sha(dataset_id: str | None) -> str | None:
        if dataset_id is None:
            return None
        if sha256 is not None and dataset_id in sha256:
            return sha256[dataset_id]
        return _expected_sha256(dataset_id)

    return dataclasses.replace(
        spec, resolved_config=_CONFIGS[key], dataset_sha256=sha(spec.dataset_id),
        ood_curve_dataset_id=curve_id, ood_curve_sha256=sha(curve_id))


def _stored(out: Path, spec: Any) -> dict[str, Any] | None:
    """The stored run of ``spec`` with the same identity, finished or failed: None when
    missing or broken (redo it); ``ValueError`` naming the field when it is another run
    (another identity: another config, epochs, ..., or other bytes of the data). A dataset
    whose bytes are not known here yet (``dataset_sha256`` None: not published, no copy) is
    compared once it is had. A baseline's copied run (``reused_from``) was checked against
    the sweep in every field but its config when it was copied, and is compared so again."""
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
    ignore = ["config"] if run.get("reused_from") else []
    ignore += [k for k in ("dataset_sha256", "ood_curve_sha256") if getattr(spec, k) is None]
    mismatch = identity_mismatch(run, spec.identity(), ignore=tuple(ignore))
    if mismatch is not None:
        raise ValueError(f"{where}: {_other_data(mismatch)} (use another --out, or remove the "
                         "run)")
    # a board commits its run files, not its checkpoints (.gitignore): a run whose checkpoint
    # is not here stands on its stored metrics and costs (the checkpoint is written first, so
    # a missing one was removed, not half-written)
    return run


def _other_data(mismatch: str) -> str:
    """``mismatch`` with what a differing sha256 means."""
    if mismatch.startswith(("dataset_sha256", "ood_curve_sha256")):
        return (f"{mismatch}: the copy of the data here is other bytes than the run read (a "
                "generated copy that differs from the published file is other data: get the "
                "published file from the Hub or a remote)")
    return mismatch


def _warn_checkpoints(out: Path, runs: list[dict[str, Any]]) -> None:
    """One warning when reused runs have no checkpoint here (their scores are kept)."""
    import warnings

    gone = [r for r in runs if r.get("checkpoint") and not r.get("reused_from")
            and not (out / r["checkpoint"]).is_file()]
    if gone:
        warnings.warn(f"resuming {out}: {len(gone)} of the {len(runs)} stored runs have no "
                      "checkpoint here (a board commits its runs, not its checkpoints); their "
                      "stored metrics are reused", stacklevel=3)


def _ensure_datasets(todo: list[Any]) -> dict[str, str]:
    """Make every dataset the runs to do read available here, once, before any worker starts:
    a cached, shipped or downloaded copy, else generated now (``load(id, generate=True)``: the
    first use of a published set that does not ship), so that workers never race to generate
    one. Returns {id: sha256 of the copy had}. One that cannot be had (no copy, no remote, a
    generation that fails) is a ``ValueError``: one line naming the id and the three ways to
    get it."""
    from kcpo_gym.data import load
    from kcpo_gym.data.registry import _sha256_cached, three_ways

    had = {}
    for dataset_id in dict.fromkeys(i for s in todo
                                    for i in (s.dataset_id, s.ood_curve_dataset_id) if i):
        try:
            had[dataset_id] = _sha256_cached(load(dataset_id, generate=True,
                                                  progress=False).path)
        except Exception as exc:  # noqa: BLE001 - any reason: the user gets the three ways
            first = " ".join(str(exc).split(";")[0].split()) or type(exc).__name__
            raise ValueError(f"dataset {dataset_id!r} cannot be had here ({first}): "
                             f"{three_ways(dataset_id)}") from None
    return had


def _sweep(protocol: Protocol, specs: list[Any], out: Path, policies: list[str], executor: str,
           workers: int | None, address: str | None, progress: bool, figures: bool,
           html: bool, journal: TemporaryNames, baseline: str | None = None,
           copied: set[str] | frozenset[str] = frozenset(),
           run_missing: bool = True) -> Leaderboard:
    """Run what ``out`` lacks of ``specs`` (stored runs of the same identity are reused, with
    one warning when any was computed on another platform; ``copied``: the runs just copied
    from the baseline, warned about there), write every run file, then the board (without
    ``run_missing``: the board of the stored runs, failed ones counted, ``partial`` when some
    are missing; no dataset is read)."""
    import time

    from tqdm.auto import tqdm

    from kcpo_gym.leaderboard.executors import execute
    from kcpo_gym.leaderboard.schema import METRICS_VERSION, run_path

    start = time.perf_counter()
    runs: dict[str, dict[str, Any]] = {}
    todo = []
    for spec in specs:
        stored = _stored(out, spec)
        if stored is not None and (stored["status"] == "ok" or not run_missing):
            runs[spec.name] = stored  # a failed run is retried by a sweep, counted by --no-run
        else:
            todo.append(spec)
    _warn_platform([(name, run) for name, run in runs.items() if name not in copied],
                   f"resuming {out}")
    _warn_checkpoints(out, [run for name, run in runs.items() if name not in copied])
    missing = [] if run_missing else todo
    todo = todo if run_missing else []
    if todo:
        had = _ensure_datasets(todo)
        todo = [_resolved(spec, had) for spec in todo]
        for spec in specs:  # the stored runs must have read the bytes had here
            if spec.name in runs:
                _stored(out, _resolved(spec, had))
    executed = 0
    with tqdm(total=len(specs), initial=len(runs), desc="leaderboard runs", unit="run",
              disable=not progress) as bar:
        for spec, result, checkpoint in execute(todo, executor, workers, address):
            validate_run(result)
            if checkpoint is not None:  # first: a run file implies its checkpoint
                journal.write(out / result["checkpoint"], checkpoint)
            journal.write_json(run_path(out, spec.name), result)
            runs[spec.name] = result
            executed += 1
            bar.update()
    ordered = [runs[s.name] for s in specs if s.name in runs]
    recorded = protocol.record()
    if protocol.source == "zoo":  # the zoo's own seed and epochs
        recorded.update(seeds=[0], epochs=max(s.epochs for s in specs))
    shas: dict[str, str | None] = {}
    for r in ordered:  # the bytes the runs read
        for key, sha in (("dataset_id", "dataset_sha256"),
                         ("ood_curve_dataset_id", "ood_curve_sha256")):
            if r.get(key):
                shas.setdefault(r[key], r[sha])
    for s in specs:
        shas.setdefault(s.dataset_id, s.dataset_sha256)
    record = {"envs": recorded.pop("envs"), "policies": list(policies),
              **{k: recorded.pop(k) for k in ("seeds", "epochs", "horizon", "tracks", "data",
                                              "episodes", "batch_size")},
              "metrics_version": METRICS_VERSION,
              "dataset_ids": sorted({s.dataset_id for s in specs}),
              "dataset_sha256": {s.dataset_id: shas[s.dataset_id] for s in specs},
              "runs": len(ordered), "runs_reused": len(ordered) - executed,
              "runs_failed": sum(r["status"] == "failed" for r in ordered),
              "baseline": baseline,
              "wall_s": time.perf_counter() - start if run_missing else None}
    if missing:
        record["partial"] = (f"{len(ordered)} of {len(specs)} runs of the sweep so far "
                             "(the sweep resumes)")
    curves = sorted({s.ood_curve_dataset_id for s in specs if s.ood_curve_dataset_id})
    if curves:
        record["ood_curve_dataset_ids"] = curves
    record.update(recorded)  # the budget, a zoo source
    unpublished = _unpublished(shas)
    if unpublished:
        record["unpublished_data"] = unpublished
    return write_board(out, ordered, record, figures=figures, html=html, journal=journal)


def _unpublished(shas: dict[str, str | None]) -> list[str]:
    """The published dataset ids of ``shas`` ({id: sha256 read}) whose bytes read are not the
    published file's (a generated copy that differs: other data)."""
    from kcpo_gym.data import get_entry

    out = []
    for dataset_id, sha in sorted(shas.items()):
        try:
            entry = get_entry(dataset_id)
        except ValueError:
            continue
        if entry.sha256 is not None and sha is not None and sha != entry.sha256:
            out.append(dataset_id)
    return out
