"""Re-score a finished board from its stored costs, without retraining.

When a metric's definition changes (:data:`~kcpo_gym.leaderboard.schema.METRICS_VERSION`), every
metric derived from the costs a run file stores and the published references follows again:
the closed-loop scores (:func:`~kcpo_gym.leaderboard.references.closed_loop_score`) and the
costs relative to the data's expert (:func:`vs_expert`), in the env and in its twin, then the
aggregates over seeds (``n``, ``n_null``, mean, std, median, ci95) and the tables, figures and
page. :func:`rescore`:

1. reads and validates every run file of the board's protocol first, and re-scores it in memory
   (a malformed file is one ``ValueError`` naming the file and the field; nothing is written);
2. builds the new board, its tables, figures and page in memory;
3. replaces the whole board at once or not at all (:func:`~.journal.replace_all`: every file
   is staged under a journaled temporary name, the journal is marked committed, and only then
   are the files renamed into place; a crash before the mark leaves the old board, one after it
   is rolled forward by the next ``rescore`` or ``leaderboard run`` in that directory).

Runs of format 1 (before the run identity) are upgraded: ``status`` ``ok``, ``source``
``trained``, the dataset's sha256 from the manifest (taken on trust: the files themselves are
not re-hashed), and ``platform`` marked as not recorded. Runs of format 2 (before the data
budget and the family's OOD curve joined the identity) are upgraded with what they were run
with: ``train_episodes`` null (the whole train split), ``batch_size`` 100 (``fit``'s, the only
one then), and, with an ``ood_curve`` track, the
curve format 2 scored every run against (``<env>/oodcurve-T<T>-v0``, the T-step Box-DDP
expert's, whatever the run's data family) and its sha256 from the manifest — so a sweep of
the mpc family, whose curve is now its own MPC's, never reuses such a run. The relative costs
(``rel_cost_{median,iqm}_*``) are recomputed from the per-episode costs where the run stores
them, those of the box families against the data's MPC under each family's boxes
(:func:`~kcpo_gym.leaderboard.references.box_references`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from kcpo_gym.core.files import file_lock
from kcpo_gym.leaderboard.board import Leaderboard, board_files
from kcpo_gym.leaderboard.journal import JOURNAL_NAME, recover, replace_all
from kcpo_gym.leaderboard.metrics import relative_cost_summary
from kcpo_gym.leaderboard.references import closed_loop_score, references, vs_expert
from kcpo_gym.leaderboard.schema import METRICS_VERSION, RUN_VERSION, validate_run
from kcpo_gym.leaderboard.sweep import _dataset_sha256

__all__ = ["JOURNAL_NAME", "recover", "rescore", "rescore_run"]

#: (metric prefix, the env the references were run in: None = the run's own env)
_SCORED = (("", None), ("mismatch_", "twin"))


def rescore_run(run: dict[str, Any], dataset_sha256: str | None = None,
                platform_note: str | None = None) -> dict[str, Any]:
    """``run`` with every metric derived from its stored costs recomputed under the current
    definitions (scores and ``vs_expert``, in the env and its twin), at the current format (a
    copy; ``dataset_sha256`` and ``platform_note`` fill the fields a format-1 run lacks).
    ``ValueError`` naming the field when the run is malformed."""
    from kcpo_gym.envs import system, twins

    if not isinstance(run, dict):
        raise ValueError("run: expected a JSON object")
    run = json.loads(json.dumps(run))
    if run.get("format_version") == 1:
        run.update({"format_version": 2, "status": "ok", "source": "trained",
                    "dataset_sha256": dataset_sha256,
                    "platform": {"recorded": False, "note": platform_note or "not recorded"}})
    if run.get("format_version") == 2:
        _upgrade_from_2(run)
    validate_run(run)  # before any field is used
    for key in ("env_id", "dataset_id"):
        if not isinstance(run[key], str):
            raise ValueError(f"{key}: expected a string, got {run[key]!r}")
    system(run["env_id"])  # a registered env, or ValueError naming it
    if run["status"] == "failed":
        run["metrics_version"] = METRICS_VERSION
        return validate_run(run)
    metrics = run["metrics"]
    for prefix, where in _SCORED:
        if f"{prefix}closed_loop_cost_test" not in metrics and \
                f"{prefix}closed_loop_score_test" not in metrics:
            continue
        env_id = None
        if where == "twin":
            declared = twins(run["env_id"])
            if not declared:
                continue
            env_id = declared[0]
        refs = references(run["dataset_id"], env_id)
        for box, tag in (("test", "test"), ("test_ood", "ood")):
            J = metrics.get(f"{prefix}closed_loop_cost_{tag}")
            key = f"{prefix}closed_loop_score_{tag}"
            metrics.pop(f"{key}_reason", None)
            metrics[key], reason = closed_loop_score(J, refs["boxes"][box])
            if reason is not None:
                metrics[f"{key}_reason"] = reason
            metrics[f"{prefix}closed_loop_vs_expert_{tag}"] = vs_expert(J, refs["boxes"][box])
            episodes = metrics.get(f"{prefix}closed_loop_episodes_{tag}")
            if episodes is not None:
                for stat in ("median", "iqm"):
                    metrics.pop(f"{prefix}rel_cost_{stat}_{tag}_reason", None)
                metrics.update(relative_cost_summary(
                    episodes["cost"], refs["boxes"][box].get("episode_cost", {}).get("expert"),
                    f"{prefix}rel_cost", tag))
    if metrics.get("closed_loop_families"):  # the box families: against the MPC there
        from kcpo_gym.leaderboard.references import box_references
        from kcpo_gym.leaderboard.tracks import family_summary, family_tag

        refs = box_references(run["dataset_id"], tuple(run["families"]),
                              run["family_episodes"], run["family_seed"])["families"]
        for record in metrics["closed_loop_families"]:
            tag = family_tag(record["family"])
            for stat in ("median", "iqm"):
                metrics.pop(f"rel_cost_{stat}_{tag}_reason", None)
            metrics.update(family_summary(record["family"], record, refs[record["family"]]))
    run["metrics_version"] = METRICS_VERSION
    return validate_run(run)


def _upgrade_from_2(run: dict[str, Any]) -> None:
    """Fill the identity fields format 3 added with what a format-2 run was run with (in
    place; module docstring)."""
    tracks, env_id, horizon = run.get("tracks"), run.get("env_id"), run.get("horizon")
    curve = None
    if isinstance(tracks, list) and "ood_curve" in tracks:
        if not isinstance(env_id, str) or not isinstance(horizon, int):
            raise ValueError("env_id, horizon: expected an env id and an int")
        from kcpo_gym.experts.ood_curve import ood_curve_dataset_id

        curve = ood_curve_dataset_id(env_id, horizon)
    run.update({"format_version": RUN_VERSION, "train_episodes": None, "batch_size": 100,
                "ood_curve_dataset_id": curve,
                "ood_curve_sha256": None if curve is None else _dataset_sha256(curve)})


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path}: missing (the board's protocol lists this run)") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None


def _rescored_runs(out: Path, protocol: dict[str, Any], platform_note: str | None
                   ) -> list[tuple[str, dict[str, Any]]]:
    """Every run of the board's protocol, read, validated and re-scored in memory, as (name,
    run); ``ValueError`` naming the first malformed file and its field."""
    from kcpo_gym.leaderboard.schema import run_name, run_path

    out_runs = []
    sha: dict[str, str] = {}
    control = protocol.get("control") or {}  # the control rows, on their own seeds
    seeds_of = {p: protocol["seeds"] for p in protocol["policies"]}
    for p in control.get("policies", ()):
        seeds_of.setdefault(p, control["seeds"])
    for env_id in protocol["envs"]:
        for policy in seeds_of:
            for seed in seeds_of[policy]:
                name = run_name(env_id, policy, protocol["horizon"], seed)
                path = run_path(out, name)
                if protocol.get("partial") and not path.exists():
                    continue  # a partial board holds the runs of the sweep so far
                stored = _read_json(path)
                try:
                    known = None
                    if isinstance(stored, dict) and stored.get("format_version") == 1:
                        ds = stored.get("dataset_id")
                        if isinstance(ds, str):
                            known = sha[ds] = sha.get(ds) or _dataset_sha256(ds)
                    run = rescore_run(stored, known, platform_note)
                    held = run_name(run["env_id"], run["policy"], run["horizon"], run["seed"])
                    if held != name:
                        raise ValueError(f"env_id, policy, horizon, seed: the file holds {held}")
                    first = sha.setdefault(run["dataset_id"], run["dataset_sha256"])
                    if run["dataset_sha256"] != first:
                        raise ValueError(f"dataset_sha256: {run['dataset_sha256']!r}, another "
                                         f"run of {run['dataset_id']} has {first!r}")
                except KeyError as exc:
                    raise ValueError(f"{path}: missing field {exc}") from None
                except (ValueError, TypeError, FileNotFoundError) as exc:  # its data too
                    raise ValueError(f"{path}: {' '.join(str(exc).split())}") from None
                out_runs.append((name, run))
    return out_runs


def _rescored_board(out: Path, platform_note: str | None
                    ) -> tuple[dict[str, Any], list[tuple[str, dict[str, Any]]]]:
    """The protocol of the board in ``out`` and its runs as (name, run), re-scored in
    memory."""
    from kcpo_gym.leaderboard.schema import read_board

    protocol = dict(read_board(out)["protocol"])
    named = _rescored_runs(out, protocol, platform_note)
    runs = [run for _, run in named]
    protocol["metrics_version"] = METRICS_VERSION
    protocol.setdefault("data", "boxddp")  # boards before data families were all boxddp
    protocol["dataset_sha256"] = {k: v for k, v in sorted(
        {r["dataset_id"]: r["dataset_sha256"] for r in runs}.items())}
    protocol["rescored"] = True
    return protocol, named


def _board_bytes(out: Path, protocol: dict[str, Any], named: list[tuple[str, dict[str, Any]]],
                 figures: bool, html: bool, budget_dir: Path | None = None
                 ) -> tuple[Leaderboard, dict[str, bytes]]:
    """The re-scored board and every file of it, ``{path relative to out: bytes}`` (run
    files, tables, figures, page)."""
    runs = [run for _, run in named]
    new, markdown, files = board_files(out, runs, protocol, figures=figures, html=html,
                                       budget_dir=budget_dir)
    staged = {f"runs/{name}.json": _run_bytes(run) for name, run in named}
    return Leaderboard(out, new, runs, markdown), {**staged, **files}


def _run_bytes(run: dict[str, Any]) -> bytes:
    return (json.dumps(run, indent=2, allow_nan=False) + "\n").encode()


def rescore(out_dir: str | os.PathLike[str], platform_note: str | None = None,
            figures: bool = True, html: bool = True) -> Any:
    """Re-score every run of the board in ``out_dir`` and of its data-budget sub-boards
    (``budget/K<k>/``), partial boards included, and replace the board and its sub-boards as
    one whole (run files, ``leaderboard.json``/``.csv``/``.md``, figures, pages; steps in the
    module's docstring); returns the :class:`~kcpo_gym.leaderboard.Leaderboard` (its
    ``sub_boards`` too). ``ValueError`` naming the file and field, with nothing written,
    when a run file or a board is malformed."""
    import contextlib
    import tempfile

    out = Path(out_dir)
    with contextlib.ExitStack() as locks:
        locks.enter_context(file_lock(out / "leaderboard"))  # no sweep writes meanwhile
        recover(out)
        protocol, named = _rescored_board(out, platform_note)
        staged: dict[str, bytes] = {}
        subs: dict[str, Leaderboard] = {}
        for rel in (protocol.get("budget") or {}).get("dirs", []):
            locks.enter_context(file_lock(out / rel / "leaderboard"))
            sub, files = _board_bytes(out / rel, *_rescored_board(out / rel, platform_note),
                                      figures=False, html=html)
            subs[rel] = sub
            staged.update({f"{rel}/{name}": data for name, data in files.items()})
        with tempfile.TemporaryDirectory(prefix="kcpo-gym-rescore-") as scratch:
            budget_dir = None
            if subs and figures:  # the budget figure plots the re-scored boards
                budget_dir = Path(scratch)
                copies = {**{f"runs/{n}.json": _run_bytes(r) for n, r in named},
                          "leaderboard.json": (out / "leaderboard.json").read_bytes(),
                          **{rel: data for rel, data in staged.items()
                             if rel.endswith("/leaderboard.json") or "/runs/" in rel}}
                for rel, data in copies.items():
                    (budget_dir / rel).parent.mkdir(parents=True, exist_ok=True)
                    (budget_dir / rel).write_bytes(data)
            board, files = _board_bytes(out, protocol, named, figures, html, budget_dir)
        replace_all(out, {**staged, **files})
    board.sub_boards.update(subs)
    return board
