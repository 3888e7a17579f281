"""The runs a sweep reuses rather than recomputes: a ``--baseline`` board's whole protocol,
which becomes the sweep's (:func:`baseline_protocol`), and its runs, copied in after the
run-identity check (:func:`_copy_baseline_runs`); and the two checks a resumed sweep shares
with it: what a stored run file holds (:func:`_occupant`) and whether stored runs were
computed on another platform (:func:`_warn_platform`)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from kcpo_gym.leaderboard.journal import TemporaryNames
from kcpo_gym.leaderboard.schema import IDENTITY_FIELDS, validate_run


def baseline_protocol(baseline: str | os.PathLike[str]) -> tuple[Path, dict[str, Any], Any]:
    """The baseline board's directory (a directory, or a published board's name), its board
    (an interrupted re-scoring recovered first) and its whole protocol
    (:meth:`~.protocol.Protocol.from_record`). ``ValueError`` naming the board when it is not
    one this version can extend."""
    from kcpo_gym.leaderboard.journal import recover
    from kcpo_gym.leaderboard.protocol import Protocol
    from kcpo_gym.leaderboard.published import resolve_board
    from kcpo_gym.leaderboard.schema import read_board

    where = Path(resolve_board(baseline))
    if (where / "leaderboard.json").is_file():
        recover(where)
    board = read_board(where)
    return where, board, Protocol.from_record(board["protocol"], f"baseline {where}")


def _copy_baseline_runs(baseline: Path, board: dict[str, Any], specs: list[Any], out: Path,
                        journal: TemporaryNames) -> set[str]:
    """Copy every run of the baseline board that the sweep contains into ``out`` (marked
    ``reused_from``), after checking it against the sweep's run identity in every field but
    policy and config (``ValueError`` naming the field otherwise). A run already in ``out`` of
    another identity is never replaced (``ValueError`` naming the run and the field); one of
    the same identity that finished here is kept as it is. Every check comes first: on an
    error nothing is written. Warns once (:func:`_warn_platform`) when the copied runs were
    computed on another platform. Returns the names of the runs copied."""
    from kcpo_gym.leaderboard.schema import identity_mismatch, run_path

    theirs = set(board["protocol"]["policies"]) | set(
        (board["protocol"].get("control") or {}).get("policies", ()))  # its control rows too
    copies: list[tuple[Any, dict[str, Any], bytes | None]] = []
    for spec in specs:
        if spec.policy not in theirs:
            continue
        path = run_path(baseline, spec.name)
        try:
            run = json.loads(path.read_text(encoding="utf-8"))
            validate_run(run)
        except (OSError, ValueError) as exc:
            raise ValueError(f"baseline {baseline}: {path.name}: not a valid run "
                             f"({' '.join(str(exc).split())})") from None
        mismatch = identity_mismatch(run, spec.identity(), ignore=("policy", "config"))
        if mismatch is not None or run["policy"] != spec.policy:
            raise ValueError(f"baseline {baseline}: {path.name}: "
                             f"{mismatch or 'policy differs'}")
        if run["status"] != "ok":
            raise ValueError(f"baseline {baseline}: {path.name}: a failed run; a baseline "
                             "holds finished runs only")
        present = _occupant(run_path(out, spec.name))
        if present is not None:
            field = next((k for k in IDENTITY_FIELDS if present.get(k) != run.get(k)), None)
            if field is not None:
                raise ValueError(f"{run_path(out, spec.name)}: another run than the baseline's "
                                 f"({field}: {present.get(field)!r} here, {run.get(field)!r} "
                                 f"in {baseline}); it is never replaced: use another --out, "
                                 "or remove the run")
            if present.get("status") == "ok" and not present.get("reused_from"):
                continue  # the same run, finished here: keep it
        copied = {**run, "reused_from": run.get("reused_from") or str(baseline)}
        checkpoint = None
        if run.get("checkpoint") and (baseline / run["checkpoint"]).is_file():
            checkpoint = (baseline / run["checkpoint"]).read_bytes()
        else:
            copied["checkpoint"] = None
        copies.append((spec, copied, checkpoint))
    _warn_platform([(spec.name, copied) for spec, copied, _ in copies],
                   f"baseline {baseline}")
    for spec, copied, checkpoint in copies:
        if checkpoint is not None:
            journal.write(out / copied["checkpoint"], checkpoint)
        journal.write_json(run_path(out, spec.name), copied)
    return {spec.name for spec, _, _ in copies}


def _occupant(path: Path) -> dict[str, Any] | None:
    """The run file at ``path`` as a JSON object carrying a run identity, or None when there is
    none (missing, not JSON, not a run: a sweep redoes such a file)."""
    from kcpo_gym.leaderboard.schema import RUN_FORMAT

    try:
        run = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return run if isinstance(run, dict) and run.get("format") == RUN_FORMAT else None


def _warn_platform(runs: list[tuple[str, dict[str, Any]]], what: str) -> None:
    """One warning (:class:`~kcpo_gym.core.platform.PlatformWarning`, one line) when any of
    ``runs`` (name, run) was computed on a platform that differs from this one in a field
    that decides floating point (:func:`~kcpo_gym.core.platform.platform_difference`): a
    re-run here can differ far beyond round-off, so compare seed distributions."""
    import warnings

    from kcpo_gym.core.platform import PlatformWarning, platform_difference, platform_info

    if not runs:
        return
    here = platform_info()
    differ = [(name, diff) for name, run in runs
              if (diff := platform_difference(run.get("platform"), here)) is not None]
    if differ:
        name, diff = differ[0]
        warnings.warn(f"{what}: {len(differ)} of {len(runs)} stored run(s) were computed on "
                      f"another platform (e.g. {name}: {diff}); a re-run here can differ "
                      "beyond round-off: compare seed distributions, not single seeds",
                      PlatformWarning, stacklevel=3)
