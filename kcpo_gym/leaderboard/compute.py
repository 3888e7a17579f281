"""The board's compute axis against a well-implemented MPC: the data's MPC re-timed with the
compiled Box-DDP (:func:`~kcpo_gym.control.compiled_box_ddp`), beside the step time the runs
stored (today's solver, for the boards whose data it made).

:func:`time_experts` times, per (env, dataset) of a board, the data's MPC with the compiled
solver by the policies' own ``step_ms`` protocol (:func:`~.metrics.step_time_ms`: one control
step at batch 1 from the first test state under the in-dist box, the median over 30 steps, one
torch thread and one numba thread, in this process) and writes ``expert_timing.json`` beside the
board's ``leaderboard.json``, with the platform it was timed on. The board then shows it as
``step_ms_compiled`` of its experts' rows ("the data's MPC, compiled"); writing the board reads
that file, never a dataset.

``expert_timing.json`` (``format`` ``"kcpo-gym-expert-timing"``, ``format_version`` 1)::

    {"format", "format_version", "solver", "protocol": str, "platform": {...},
     "entries": [{"env_id", "dataset_id", "step_ms", "steps"}]}
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["TIMING_FORMAT", "TIMING_NAME", "read_expert_timing", "time_experts"]

TIMING_NAME = "expert_timing.json"
TIMING_FORMAT, TIMING_VERSION = "kcpo-gym-expert-timing", 1
_PROTOCOL = ("the policies' step_ms: one closed-loop control step at batch 1 from the first test "
             "state under the in-dist box, median over 30 steps, one torch and one numba thread")


def compiled_expert(dataset: Any) -> Any:
    """The data's MPC of a loaded receding-horizon ``dataset`` (its horizon, tolerance,
    iteration cap and certificate) on the compiled Box-DDP."""
    from kcpo_gym.experts.mpc import COMPILED_SOLVER
    from kcpo_gym.policies import ExpertPolicy

    meta = json.loads(json.dumps(dict(dataset.metadata), default=str))
    if meta["expert"].get("name") != "mpc":
        raise ValueError(f"dataset {dataset.dataset_id!r}: not a receding-horizon (mpc) dataset")
    meta["expert"]["parameters"]["solver"] = COMPILED_SOLVER
    return ExpertPolicy.from_dataset_metadata(meta)


def time_experts(board_dir: str | os.PathLike[str], steps: int = 30) -> Path:
    """Time the compiled data's MPC for every (env, dataset) of the board in ``board_dir``
    (module docstring) and write ``board_dir/expert_timing.json``; returns its path. The
    datasets are loaded (a copy here, fetched or generated)."""
    import warnings

    import numba
    import torch

    from kcpo_gym.core.files import write_json
    from kcpo_gym.core.platform import platform_info
    from kcpo_gym.data import load
    from kcpo_gym.leaderboard.metrics import step_time_ms
    from kcpo_gym.leaderboard.schema import read_board

    out = Path(board_dir)
    board = read_board(out)
    protocol = board["protocol"]
    pairs = sorted({(e["env_id"], e["dataset_id"]) for e in board.get("experts", [])}
                   or {(env, ds) for env, ds in zip(protocol["envs"], protocol["dataset_ids"])})
    threads, numba_threads = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    entries = []
    try:
        for env_id, dataset_id in pairs:
            ds = load(dataset_id, generate=True, progress=False)
            s = ds["test"]
            goal = s["goal"][0] if "goal" in s else None
            expert = compiled_expert(ds)
            args = (s["x_init"][0], s["u_lower"][0], s["u_upper"][0], goal, steps)
            with warnings.catch_warnings():  # an uncertified step is fine for a timing
                warnings.simplefilter("ignore", RuntimeWarning)
                step_time_ms(expert, env_id, *args)  # compile and warm up
                ms = step_time_ms(expert, env_id, *args)
            entries.append({"env_id": env_id, "dataset_id": dataset_id, "step_ms": ms,
                            "steps": steps})
        platform = platform_info()
    finally:
        torch.set_num_threads(threads)
        numba.set_num_threads(numba_threads)
    from kcpo_gym.experts.mpc import COMPILED_SOLVER

    path = out / TIMING_NAME
    write_json(path, {"format": TIMING_FORMAT, "format_version": TIMING_VERSION,
                      "solver": COMPILED_SOLVER, "protocol": _PROTOCOL, "platform": platform,
                      "entries": entries})
    return path


def read_expert_timing(board_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The board's ``expert_timing.json`` (None when there is none); ``ValueError`` naming the
    file when it is not one."""
    path = Path(board_dir) / TIMING_NAME
    if not path.is_file():
        return None
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(value, dict) or value.get("format") != TIMING_FORMAT or \
            value.get("format_version") != TIMING_VERSION:
        raise ValueError(f"{path}: not a {TIMING_FORMAT} file of version {TIMING_VERSION}")
    entries = value.get("entries")
    if not isinstance(entries, list) or not all(
            isinstance(e, dict) and isinstance(e.get("step_ms"), (int, float))
            and isinstance(e.get("env_id"), str) and isinstance(e.get("dataset_id"), str)
            for e in entries):
        raise ValueError(f"{path}: entries: expected env_id, dataset_id and step_ms each")
    return value
