"""The leaderboard: every registered policy on every env, by one protocol, on one machine or a
Ray cluster — and whether it generalises to control bounds it never saw in training.

```python
from kcpo_gym import leaderboard
board = leaderboard.run(preset="quick", executor="process")   # or envs=, policies=, seeds=, ...
board.rows                                # the aggregate rows of leaderboard.json
print(leaderboard.show("results/leaderboard"))                 # the markdown table
```

- :func:`run` — train and score a sweep (resumable; local, process or Ray executor).
- :func:`show` — the markdown table of a finished sweep.
- :data:`PRESETS` — ``smoke`` (1 seed, 2 epochs), ``quick`` (3 seeds, 30 epochs), ``paper``
  (10 seeds, 250 epochs); all envs with a default dataset and all registered policies.
- :mod:`~kcpo_gym.leaderboard.tracks` — what is measured; :mod:`~.metrics` — the metric
  definitions; :mod:`~.references` — the closed-loop 0 and 100 marks; :mod:`~.schema` — the
  results layout; :mod:`~.protocol`, :mod:`~.executors`, :mod:`~.report`, :mod:`~.figures`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kcpo_gym.core.files import file_lock
from kcpo_gym.leaderboard.metrics import (
    ClosedLoopResult,
    closed_loop,
    closed_loop_metrics,
    imitation_metrics,
    imitation_mse,
    max_violation,
    plan_split,
)

__all__ = ["PRESETS", "ClosedLoopResult", "Leaderboard", "closed_loop", "closed_loop_metrics",
           "default_envs", "imitation_metrics", "imitation_mse", "max_violation", "plan_split",
           "run", "show"]

#: preset -> seeds and epochs (every env with a default dataset, every registered policy).
PRESETS: dict[str, dict[str, Any]] = {
    "smoke": {"seeds": (0,), "epochs": 2},
    "quick": {"seeds": (0, 1, 2), "epochs": 30},
    "paper": {"seeds": tuple(range(10)), "epochs": 250},
}
DEFAULT_TRACKS = ("imitation", "ood_curve", "closed_loop", "timing", "mismatch")


@dataclass
class Leaderboard:
    """A finished sweep: ``rows`` (the aggregate rows), ``runs`` (the run files), ``out_dir``,
    ``markdown`` (the table)."""

    out_dir: Path
    board: dict[str, Any]
    runs: list[dict[str, Any]]
    markdown: str

    @property
    def rows(self) -> list[dict[str, Any]]:
        return self.board["rows"]


def default_envs(horizon: int = 10) -> list[str]:
    """The analytic envs whose ``<env>/boxddp-T<horizon>-v0`` dataset is published."""
    from kcpo_gym.data import list_datasets
    from kcpo_gym.data.schema import format_dataset_id
    from kcpo_gym.envs import env_ids, system

    published = set(list_datasets())
    return [e for e in env_ids() if system(e).differentiable
            and format_dataset_id(system(e).short_name, horizon) in published]


def _check_out_dir(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PermissionError(f"out_dir {str(out_dir)!r} cannot be created ({exc.strerror})") \
            from None
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise PermissionError(f"out_dir {str(out_dir)!r} is not writable")


def _specs(envs, policies, seeds, epochs, horizon, tracks, config):
    from kcpo_gym.core.validation import check_int
    from kcpo_gym.data.schema import format_dataset_id
    from kcpo_gym.envs import canonical_env_id, system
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
    return [RunSpec(env_id=e, policy=p, seed=s, epochs=epochs, horizon=horizon,
                    dataset_id=format_dataset_id(system(e).short_name, horizon),
                    tracks=tuple(tracks), config=dict((config or {}).get(p, {})))
            for e in envs for p in policies for s in seeds]


def run(envs: Sequence[str] | None = None, policies: Sequence[str] | None = None,
        seeds: Iterable[int] | None = None, epochs: int | None = None, horizon: int = 10,
        executor: str = "process", workers: int | None = None, address: str | None = None,
        out_dir: str | os.PathLike[str] = "results/leaderboard", preset: str | None = None,
        progress: bool = True, tracks: Sequence[str] = DEFAULT_TRACKS,
        config: dict[str, dict[str, Any]] | None = None, figures: bool = True) -> Leaderboard:
    """Train and score every (env, policy, seed) of the sweep, then aggregate.

    Args:
        envs: env ids or short names (default every env with a published dataset).
        policies: registered policy names (default all: built-ins and plug-ins).
        seeds, epochs: the sweep (default the preset's, else ``paper``'s).
        horizon: T of the datasets and policies.
        executor, workers, address: where the runs execute (:mod:`~.executors`).
        out_dir: the results directory (layout in :mod:`~.schema`).
        preset: ``smoke``, ``quick`` or ``paper`` (explicit arguments override it).
        progress: show a progress bar over runs.
        tracks: the tracks to run (:data:`~.tracks.TRACKS`).
        config: per-policy constructor keywords, ``{policy: {key: value}}``.
        figures: write the PNG figures.

    A run whose file exists and validates for the same protocol is not redone (a killed sweep
    resumes); every file is written atomically.
    """
    if preset is not None and preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    base = PRESETS[preset or "paper"]
    seeds = list(base["seeds"] if seeds is None else seeds)
    epochs = base["epochs"] if epochs is None else epochs
    if envs is None:
        envs = default_envs(horizon)
    if policies is None:
        from kcpo_gym.policies import list_policies

        policies = list_policies()
    specs = _specs(envs, policies, seeds, epochs, horizon, tracks, config)
    out = Path(out_dir)
    _check_out_dir(out)
    with file_lock(out / "leaderboard"):  # one sweep at a time writes into a directory
        _remove_stale_temporaries(out)
        return _sweep(specs, out, seeds, epochs, horizon, policies, tracks, executor, workers,
                      address, progress, figures)


def _remove_stale_temporaries(out: Path) -> None:
    """Temporary files a killed sweep left (``.<name>.<random>.tmp*``; never a result)."""
    for sub in ("", "runs", "checkpoints", "figures"):
        for tmp in (out / sub).glob(".*.tmp*"):
            tmp.unlink(missing_ok=True)


def _sweep(specs, out, seeds, epochs, horizon, policies, tracks, executor, workers, address,
           progress, figures) -> Leaderboard:
    import time

    from tqdm.auto import tqdm

    from kcpo_gym.core.files import write_bytes, write_json, write_text
    from kcpo_gym.leaderboard import report
    from kcpo_gym.leaderboard.executors import execute
    from kcpo_gym.leaderboard.schema import read_run, run_path, write_run

    start = time.perf_counter()
    runs: dict[str, dict[str, Any]] = {}
    todo = []
    for spec in specs:
        stored = read_run(run_path(out, spec.name), spec.identity())
        if stored is not None and (out / stored["checkpoint"]).is_file():
            runs[spec.name] = stored
        else:
            todo.append(spec)
    with tqdm(total=len(specs), initial=len(runs), desc="leaderboard runs", unit="run",
              disable=not progress) as bar:
        for spec, result, checkpoint in execute(todo, executor, workers, address):
            write_bytes(out / result["checkpoint"], checkpoint)  # first: a run file implies it
            write_run(run_path(out, spec.name), result)
            runs[spec.name] = result
            bar.update()
    ordered = [runs[s.name] for s in specs]
    protocol = {"envs": list(dict.fromkeys(s.env_id for s in specs)),
                "policies": list(policies), "seeds": seeds, "epochs": epochs,
                "horizon": horizon, "tracks": list(tracks),
                "dataset_ids": sorted({s.dataset_id for s in specs}),
                "runs": len(specs), "runs_reused": len(specs) - len(todo),
                "wall_s": time.perf_counter() - start}
    board = report.aggregate(ordered, protocol)
    write_json(out / "leaderboard.json", board)
    write_text(out / "leaderboard.csv", report.to_csv(board))
    markdown = report.markdown_table(board)
    write_text(out / "leaderboard.md", markdown)
    if figures:
        from kcpo_gym.leaderboard.figures import write_figures

        write_figures(board, ordered, out)
    return Leaderboard(out, board, ordered, markdown)


def show(out_dir: str | os.PathLike[str]) -> str:
    """The markdown table of the sweep in ``out_dir`` (from its ``leaderboard.json``)."""
    from kcpo_gym.leaderboard import report
    from kcpo_gym.leaderboard.schema import BOARD_FORMAT, BOARD_VERSION

    path = Path(out_dir) / "leaderboard.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no leaderboard here (run `kcpo-gym leaderboard run "
                                f"--out {out_dir}` first)")
    try:
        board = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(board, dict) or board.get("format") != BOARD_FORMAT:
        raise ValueError(f"{path}: not a kcpo-gym leaderboard")
    if board.get("format_version", 0) > BOARD_VERSION:
        raise ValueError(f"{path}: format_version {board['format_version']} is newer than this "
                         f"reader ({BOARD_VERSION}); upgrade kcpo-gym")
    return report.markdown_table(board)
