"""Re-score a finished board from its stored costs, without retraining.

When a metric's definition changes (:data:`~kcpo_gym.leaderboard.schema.METRICS_VERSION`), the
closed-loop scores follow from the costs each run file stores and the published references
(:func:`~kcpo_gym.leaderboard.references.closed_loop_score`); :func:`rescore` rewrites the run
files at the current format and metrics version and regenerates the board, its tables, figures
and page. Runs of format 1 (before the run identity) are upgraded: ``status`` ``ok``, the
dataset's sha256 from the manifest (``expected_sha256`` guards that the file is the one the runs
trained on), and ``platform`` marked as not recorded.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from kcpo_gym.core.files import write_json
from kcpo_gym.leaderboard.references import closed_loop_score, references
from kcpo_gym.leaderboard.schema import METRICS_VERSION, RUN_VERSION, validate_run

__all__ = ["rescore", "rescore_run"]

#: (metric prefix, the env the references were run in: None = the run's own env)
_SCORED = (("", None), ("mismatch_", "twin"))


def rescore_run(run: dict[str, Any], dataset_sha256: str | None = None,
                platform_note: str | None = None) -> dict[str, Any]:
    """``run`` with its closed-loop scores recomputed from its stored costs under the current
    definitions, at the current format (a copy; ``dataset_sha256`` and ``platform_note`` fill
    the fields a format-1 run lacks)."""
    from kcpo_gym.envs import twins

    run = json.loads(json.dumps(run))
    if run.get("format_version") == 1:
        run.update({"format_version": RUN_VERSION, "status": "ok", "source": "trained",
                    "dataset_sha256": dataset_sha256,
                    "platform": {"recorded": False, "note": platform_note or "not recorded"}})
    if run.get("status") == "failed":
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
            key = f"{prefix}closed_loop_score_{tag}"
            metrics.pop(f"{key}_reason", None)
            metrics[key], reason = closed_loop_score(metrics.get(f"{prefix}closed_loop_cost_{tag}"),
                                                     refs["boxes"][box])
            if reason is not None:
                metrics[f"{key}_reason"] = reason
    run["metrics_version"] = METRICS_VERSION
    return validate_run(run)


def rescore(out_dir: str | os.PathLike[str], platform_note: str | None = None,
            figures: bool = True, html: bool = True) -> Any:
    """Re-score every run of the board in ``out_dir`` and rewrite the board
    (:func:`kcpo_gym.leaderboard.write_board`); returns the :class:`~kcpo_gym.leaderboard.
    Leaderboard`."""
    from kcpo_gym.leaderboard import _dataset_sha256, write_board
    from kcpo_gym.leaderboard.schema import read_board, run_name, run_path

    out = Path(out_dir)
    board = read_board(out)
    protocol = dict(board["protocol"])
    runs = []
    sha: dict[str, str] = {}
    for env_id in protocol["envs"]:
        for policy in protocol["policies"]:
            for seed in protocol["seeds"]:
                path = run_path(out, run_name(env_id, policy, protocol["horizon"], seed))
                run = json.loads(path.read_text(encoding="utf-8"))
                ds = run["dataset_id"]
                sha.setdefault(ds, _dataset_sha256(ds))
                run = rescore_run(run, sha[ds], platform_note)
                write_json(path, run)
                runs.append(run)
    protocol["metrics_version"] = METRICS_VERSION
    protocol.setdefault("data", "boxddp")  # boards before data families were all boxddp
    protocol["dataset_sha256"] = {k: sha[k] for k in sorted(sha)}
    protocol["rescored"] = True
    return write_board(out, runs, protocol, figures=figures, html=html)
