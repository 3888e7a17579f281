"""The leaderboard's results layout: the one definition of the run and leaderboard files.

Under an output directory::

    runs/<env-short>__<policy>__T<T>__seed<k>.json      one file per run (below)
    checkpoints/<env-short>__<policy>__T<T>__seed<k>.safetensors
    leaderboard.json, leaderboard.csv, leaderboard.md    the aggregate (kcpo_gym.leaderboard.report)
    figures/*.png

A run file (``format`` ``"kcpo-gym-run"``, ``format_version`` 3)::

    {"format", "format_version", "status": "ok" | "failed", "error": str (failed runs),
     "env_id", "policy", "config", "horizon", "epochs", "seed", "dataset_id", "dataset_sha256",
     "train_episodes": K or null, "batch_size", "ood_curve_dataset_id", "ood_curve_sha256"
     (null: no track), "tracks": [track names], "metrics_version", "source",
     "families", "family_episodes", "family_seed", "curve_scales" (only when set: the box
     families and the closed-loop curve's own scales)
                                                     <- the run identity (IDENTITY_FIELDS)
     "published": whether the bytes read (dataset_sha256, ood_curve_sha256: the files the run
                  loaded) are the published files (runs before this field: not recorded),
     "versions": {package: version}, "platform": {cpu_model, cpu_count, torch_threads, blas, ...},
     "metrics": {name: number or null, name + "_reason": str, ...,
                 "ood_curve": [{"box", "label", "scale", "mse"}],
                 "closed_loop_episodes_{test,ood}": {"cost": [B], "success": [B]} (per episode),
                 "closed_loop_curve": [{"box", "label", "scale", "cost": [B], "success": [B]}],
                 "closed_loop_families": [{"family", "lower": [n][m], "upper": [n][m],
                                           "cost": [n], "success": [n]}] (the box families)},
     "curves": {"epoch": [...], "train_loss": [...], "val_mse": [...], "val_ood_mse": [...]},
     "checkpoint": "checkpoints/<name>.safetensors" (relative to the output directory; null for
                   a failed run), "reused_from": the baseline board it was copied from (if any)}

**The run identity** (:data:`IDENTITY_FIELDS`, :func:`identity_mismatch`) is the one definition
of "the same run", used by resume and by ``--baseline``: env id, policy, its (resolved) config,
horizon, epochs, seed, dataset id and the sha256 of the file the run read (not the manifest's:
a generated copy that differs from the published bytes is other data), the data budget
(``train_episodes``), ``fit``'s minibatch size, the OOD-curve dataset id and the sha256 of the
file read (the curve of the data's own expert), the
track set, :data:`METRICS_VERSION` (bumped
whenever a metric's definition changes; 2: the closed-loop score's zero became
min(J_random, J_zero)), the source (:data:`SOURCES`: trained here, or the zoo's checkpoint),
and the box families (names, episodes, draw seed) and the closed-loop curve's scales where a
board sets them (:data:`OPTIONAL_IDENTITY_FIELDS`: absent from a run without them, which is
then a run with none: a run scored under other families is another run).

``leaderboard.json`` (``format`` ``"kcpo-gym-leaderboard"``, ``format_version`` 1)::

    {"format", "format_version", "protocol": {...}, "rows": [{"env_id", "policy", "horizon",
     "n_seeds", "seeds", "n_failed", "failed_seeds", "reused",
     "metrics": {name: {"mean", "std", "median", "ci95": [lo, hi], "n", "n_null"}},
     "ood_curve": [{"label", "scale", "box", "mse": {"mean", "std", "median", "ci95"}}]}],
     "reference": [the paper's published rows],
     "experts": [per env, the data's expert in closed loop (with a closed-loop track)]}

Every file is written atomically (:mod:`kcpo_gym.core.files`); :func:`read_run` returns a run
only if it validates (so a resumed sweep redoes exactly the runs that are missing or broken).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from kcpo_gym.core.files import write_json
from kcpo_gym.envs import system

__all__ = ["BOARD_FORMAT", "BOARD_VERSION", "IDENTITY_FIELDS", "METRICS_VERSION",
           "OPTIONAL_IDENTITY_FIELDS", "RUN_FORMAT",
           "RUN_VERSION", "SCALAR_METRICS", "checkpoint_relpath", "identity_mismatch",
           "read_board", "read_run", "run_name", "run_path", "validate_board", "validate_run",
           "write_run"]

RUN_FORMAT, RUN_VERSION = "kcpo-gym-run", 3
BOARD_FORMAT, BOARD_VERSION = "kcpo-gym-leaderboard", 1
#: Bumped whenever a metric's definition changes (stored runs of another version are not reused).
METRICS_VERSION = 2
#: The fields that make two runs the same run (resume and ``--baseline`` compare these).
IDENTITY_FIELDS: tuple[str, ...] = ("env_id", "policy", "config", "horizon", "epochs", "seed",
                                    "dataset_id", "dataset_sha256", "train_episodes",
                                    "batch_size", "ood_curve_dataset_id", "ood_curve_sha256",
                                    "tracks", "metrics_version", "source", "families",
                                    "family_episodes", "family_seed", "curve_scales")
#: The identity fields a run file holds only when set (the box families and the curve's
#: scales): a run stored without them is a run with none, so no format bump.
OPTIONAL_IDENTITY_FIELDS: tuple[str, ...] = ("families", "family_episodes", "family_seed",
                                             "curve_scales")
#: ``trained``: trained by the sweep; ``zoo``: the shipped pretrained checkpoint, scored as is.
SOURCES = ("trained", "zoo")

#: The per-run scalar metrics the leaderboard aggregates, in table order (a track may leave
#: some out; ``null`` values, e.g. a score with no reference spread, are skipped).
SCALAR_METRICS: tuple[str, ...] = (
    "mse_test", "mse_test_ood", "max_violation",
    "closed_loop_cost_test", "closed_loop_cost_ood",
    "closed_loop_score_test", "closed_loop_score_ood",
    "closed_loop_vs_expert_test", "closed_loop_vs_expert_ood",
    "success_test", "success_ood",
    "mismatch_closed_loop_cost_test", "mismatch_closed_loop_cost_ood",
    "mismatch_closed_loop_score_test", "mismatch_closed_loop_score_ood",
    "inference_ms", "step_ms", "train_s",
)
_CURVE_KEYS = ("epoch", "train_loss", "val_mse", "val_ood_mse")
_REQUIRED = ("format", "format_version", "status",
             *(k for k in IDENTITY_FIELDS if k not in OPTIONAL_IDENTITY_FIELDS), "versions",
             "platform", "metrics", "curves", "checkpoint")
STATUSES = ("ok", "failed")


def run_name(env_id: str, policy: str, horizon: int, seed: int) -> str:
    """``<env-short>__<policy>__T<T>__seed<k>``, e.g. ``pendulum__kcpo__T10__seed0``."""
    return f"{system(env_id).short_name}__{policy}__T{horizon}__seed{seed}"


def run_path(out_dir: str | os.PathLike[str], name: str) -> Path:
    return Path(out_dir) / "runs" / f"{name}.json"


def checkpoint_relpath(name: str) -> str:
    return f"checkpoints/{name}.safetensors"


def _finite_or_null(value: Any, where: str) -> None:
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where}: expected a number or null, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{where}: not finite ({value!r}); store null with a reason instead")


def _episodes(value: Any, where: str) -> None:
    """A per-episode record: ``{"cost": [number or null], "success": [bool]}`` of one length."""
    if not isinstance(value, dict) or not isinstance(value.get("cost"), list) or \
            not isinstance(value.get("success"), list):
        raise ValueError(f"{where}: expected cost and success lists")
    if len(value["cost"]) != len(value["success"]):
        raise ValueError(f"{where}: {len(value['cost'])} costs for {len(value['success'])} "
                         "successes")
    for i, c in enumerate(value["cost"]):
        _finite_or_null(c, f"{where}.cost[{i}]")
    if not all(isinstance(v, bool) for v in value["success"]):
        raise ValueError(f"{where}.success: expected true/false per episode")


def identity_mismatch(run: dict[str, Any], identity: dict[str, Any],
                      ignore: tuple[str, ...] = ()) -> str | None:
    """The first field of :data:`IDENTITY_FIELDS` (not in ``ignore``) where ``run`` differs
    from ``identity``, as ``"<field>: the run has X, the sweep wants Y"``; None if the same."""
    for key in IDENTITY_FIELDS:
        if key in ignore:
            continue
        have, want = run.get(key), identity.get(key)
        if have != want:
            return f"{key}: the run has {have!r}, the sweep wants {want!r}"
    return None


def validate_run(run: Any, expect: dict[str, Any] | None = None) -> dict[str, Any]:
    """Check a run object against the layout above (and, when given, that its identity
    equals ``expect``: :func:`identity_mismatch`). Returns it; ``ValueError`` naming the field
    otherwise."""
    if not isinstance(run, dict):
        raise ValueError("run: expected a JSON object")
    missing = [k for k in _REQUIRED if k not in run]
    if missing:
        raise ValueError(f"run: missing field(s) {', '.join(missing)}")
    if run["format"] != RUN_FORMAT:
        raise ValueError(f"format: expected {RUN_FORMAT!r}, got {run['format']!r}")
    if run["format_version"] != RUN_VERSION:
        raise ValueError(f"format_version {run['format_version']!r} is not supported "
                         f"(this reader reads {RUN_VERSION})")
    if run["status"] not in STATUSES:
        raise ValueError(f"status: expected one of {', '.join(STATUSES)}, got {run['status']!r}")
    failed = run["status"] == "failed"
    if failed and not isinstance(run.get("error"), str):
        raise ValueError("error: a failed run states its error")
    if not failed and not isinstance(run["checkpoint"], str) and not run.get("reused_from"):
        raise ValueError("checkpoint: expected a path relative to the output directory")
    metrics = run["metrics"]
    if not isinstance(metrics, dict):
        raise ValueError("metrics: expected an object")
    for key, value in metrics.items():
        if "closed_loop_episodes_" in key:
            _episodes(value, f"metrics.{key}")
        elif key == "closed_loop_curve":
            if not isinstance(value, list):
                raise ValueError("metrics.closed_loop_curve: expected a list")
            for i, point in enumerate(value):
                if not isinstance(point, dict) or {"box", "label", "scale"} - set(point):
                    raise ValueError(f"metrics.closed_loop_curve[{i}]: expected box, label, "
                                     "scale, cost and success")
                _episodes(point, f"metrics.closed_loop_curve[{i}]")
        elif key == "closed_loop_families":
            if not isinstance(value, list):
                raise ValueError("metrics.closed_loop_families: expected a list")
            for i, point in enumerate(value):
                where = f"metrics.closed_loop_families[{i}]"
                if not isinstance(point, dict) or {"family", "lower", "upper"} - set(point) \
                        or not isinstance(point["family"], str):
                    raise ValueError(f"{where}: expected family, lower, upper, cost and "
                                     "success")
                _episodes(point, where)
                for side in ("lower", "upper"):
                    if not isinstance(point[side], list) or \
                            len(point[side]) != len(point["cost"]):
                        raise ValueError(f"{where}.{side}: expected one box side per episode")
        elif key == "ood_curve":
            if not isinstance(value, list):
                raise ValueError("metrics.ood_curve: expected a list")
            for i, point in enumerate(value):
                if not isinstance(point, dict) or {"box", "label", "mse"} - set(point):
                    raise ValueError(f"metrics.ood_curve[{i}]: expected box, label and mse")
                _finite_or_null(point["mse"], f"metrics.ood_curve[{i}].mse")
        elif key.endswith("_reason"):
            if not isinstance(value, str):
                raise ValueError(f"metrics.{key}: expected a string")
        else:
            _finite_or_null(value, f"metrics.{key}")
    curves = run["curves"]
    if not isinstance(curves, dict) or set(_CURVE_KEYS) - set(curves):
        raise ValueError(f"curves: expected the keys {', '.join(_CURVE_KEYS)}")
    if "published" in run and not isinstance(run["published"], bool):
        raise ValueError(f"published: expected true or false, got {run['published']!r}")
    if run["source"] not in SOURCES:
        raise ValueError(f"source: expected one of {', '.join(SOURCES)}, got {run['source']!r}")
    lengths = {len(curves[k]) for k in _CURVE_KEYS}
    partial = failed or run["source"] == "zoo"  # a zoo checkpoint ships without its curves
    if len(lengths) != 1 or (not partial and lengths != {run["epochs"]}):
        raise ValueError(f"curves: expected {run['epochs']} entries per curve, got {lengths}")
    if expect is not None:
        mismatch = identity_mismatch(run, expect)
        if mismatch is not None:
            raise ValueError(mismatch)
    return run


def write_run(path: str | os.PathLike[str], run: dict[str, Any]) -> Path:
    """Validate and atomically write a run file."""
    validate_run(run)
    return write_json(path, run)


def read_run(path: str | os.PathLike[str], expect: dict[str, Any] | None = None
             ) -> dict[str, Any] | None:
    """The run stored at ``path`` if it exists and validates (against ``expect``), else None."""
    try:
        with open(path, encoding="utf-8") as fh:
            run = json.load(fh)
        return validate_run(run, expect)
    except (OSError, ValueError):
        return None


def _summary(value: Any, where: str) -> None:
    """A metric's summary over seeds: mean, std, median (numbers or null), ci95 ([lo, hi], each
    a number or null) and, where present, the counts n and n_null."""
    if not isinstance(value, dict) or {"mean", "std", "median", "ci95"} - set(value):
        raise ValueError(f"{where}: expected mean, std, median and ci95")
    for key in ("mean", "std", "median"):
        _finite_or_null(value[key], f"{where}.{key}")
    ci = value["ci95"]
    if not isinstance(ci, list) or len(ci) != 2:
        raise ValueError(f"{where}.ci95: expected [lo, hi]")
    for i, bound in enumerate(ci):
        _finite_or_null(bound, f"{where}.ci95[{i}]")
    for key in ("n", "n_null"):
        if key in value:
            _count(value[key], f"{where}.{key}")


def _count(value: Any, where: str, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{where}: expected an integer >= {minimum}, got {value!r}")
    return value


def _strings(value: Any, where: str, nonempty: bool = True) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value) or (
            nonempty and not value):
        raise ValueError(f"{where}: expected a {'non-empty ' if nonempty else ''}list of "
                         f"strings, got {value!r}")
    return value


def _env_id(value: Any, where: str) -> str:
    """A registered env id (:mod:`kcpo_gym.envs`), written in full."""
    from kcpo_gym.envs import ENV_MODULES

    if not isinstance(value, str) or value not in ENV_MODULES:
        raise ValueError(f"{where}: {value!r} is not a registered env id (known: "
                         f"{', '.join(ENV_MODULES)})")
    return value


#: The protocol fields every board carries (:func:`kcpo_gym.leaderboard.run` writes them, and
#: more: those are checked where present).
PROTOCOL_FIELDS: tuple[str, ...] = ("envs", "policies", "seeds", "epochs", "horizon", "tracks")


def _protocol(protocol: Any, where: str) -> None:
    from kcpo_gym.data.registry import DATA_FAMILIES

    if not isinstance(protocol, dict):
        raise ValueError(f"{where}: expected an object")
    missing = [k for k in PROTOCOL_FIELDS if k not in protocol]
    if missing:
        raise ValueError(f"{where}: missing field(s) {', '.join(missing)}")
    for i, env_id in enumerate(_strings(protocol["envs"], f"{where}.envs")):
        _env_id(env_id, f"{where}.envs[{i}]")
    _strings(protocol["policies"], f"{where}.policies")
    seeds = protocol["seeds"]
    if not isinstance(seeds, list) or not seeds:
        raise ValueError(f"{where}.seeds: expected a non-empty list of seeds, got {seeds!r}")
    for i, seed in enumerate(seeds):
        _count(seed, f"{where}.seeds[{i}]")
    _count(protocol["epochs"], f"{where}.epochs", 1)
    _count(protocol["horizon"], f"{where}.horizon", 1)
    _strings(protocol["tracks"], f"{where}.tracks", nonempty=False)
    if "metrics_version" in protocol:
        _count(protocol["metrics_version"], f"{where}.metrics_version", 1)
    if "dataset_ids" in protocol:
        _strings(protocol["dataset_ids"], f"{where}.dataset_ids", nonempty=False)
    for key in ("runs", "runs_reused", "runs_failed"):
        if key in protocol:
            _count(protocol[key], f"{where}.{key}")
    if "data" in protocol and protocol["data"] not in DATA_FAMILIES:
        raise ValueError(f"{where}.data: expected one of {', '.join(DATA_FAMILIES)}, got "
                         f"{protocol['data']!r}")
    if "wall_s" in protocol:
        _finite_or_null(protocol["wall_s"], f"{where}.wall_s")


def _numbers_of(entry: Any, where: str, text: tuple[str, ...]) -> None:
    """An object whose fields are the strings ``text`` and otherwise numbers or null."""
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: expected an object")
    for key, value in entry.items():
        if key in text:
            if not isinstance(value, str):
                raise ValueError(f"{where}.{key}: expected a string, got {value!r}")
        else:
            _finite_or_null(value, f"{where}.{key}")


def validate_board(board: Any, where: str = "leaderboard.json") -> dict[str, Any]:
    """Check a ``leaderboard.json`` object (layout above) as :func:`validate_run` checks runs:
    format, version, the protocol (:data:`PROTOCOL_FIELDS`, registered env ids), every row's
    fields (a registered env id) and summaries, the OOD curves, the paper's reference rows and
    the experts' rows: every number the tables and the page print. Returns it; ``ValueError``
    naming the file and field otherwise."""
    def bad(field: str, msg: str) -> ValueError:
        return ValueError(f"{where}: {field}: {msg}")

    if not isinstance(board, dict) or board.get("format") != BOARD_FORMAT:
        raise ValueError(f"{where}: not a kcpo-gym leaderboard")
    version = board.get("format_version")
    if not isinstance(version, int) or version > BOARD_VERSION:
        raise bad("format_version", f"{version!r} is not supported (this reader reads "
                                    f"{BOARD_VERSION}; upgrade kcpo-gym)")
    _protocol(board.get("protocol"), f"{where}: protocol")
    rows = board.get("rows")
    if not isinstance(rows, list):
        raise bad("rows", "expected a list")
    for i, row in enumerate(rows):
        w = f"rows[{i}]"
        if not isinstance(row, dict):
            raise bad(w, "expected an object")
        for key, kind in (("env_id", str), ("policy", str), ("horizon", int), ("n_seeds", int),
                          ("metrics", dict)):
            if not isinstance(row.get(key), kind) or isinstance(row.get(key), bool):
                raise bad(f"{w}.{key}", f"expected {kind.__name__}, got {row.get(key)!r}")
        _env_id(row["env_id"], f"{where}: {w}.env_id")
        _count(row["horizon"], f"{where}: {w}.horizon", 1)
        _count(row["n_seeds"], f"{where}: {w}.n_seeds")
        if "n_failed" in row:
            _count(row["n_failed"], f"{where}: {w}.n_failed")
        for name, value in row["metrics"].items():
            _summary(value, f"{where}: {w}.metrics.{name}")
        curve = row.get("ood_curve", [])
        if not isinstance(curve, list):
            raise bad(f"{w}.ood_curve", "expected a list")
        for j, point in enumerate(curve):
            if not isinstance(point, dict) or not isinstance(point.get("label"), str):
                raise bad(f"{w}.ood_curve[{j}]", "expected an object with a label")
            if "scale" in point:
                _finite_or_null(point["scale"], f"{where}: {w}.ood_curve[{j}].scale")
            _summary(point.get("mse"), f"{where}: {w}.ood_curve[{j}].mse")
        for j, family in enumerate(row.get("families", [])):
            w_f = f"{w}.families[{j}]"
            if not isinstance(family, dict) or not isinstance(family.get("family"), str) or \
                    not isinstance(family.get("expert_fails"), bool):
                raise bad(w_f, "expected an object with family and expert_fails")
            _finite_or_null(family.get("expert_success"), f"{where}: {w_f}.expert_success")
    for i, entry in enumerate(board.get("families_aggregate", [])):
        w = f"families_aggregate[{i}]"
        if not isinstance(entry, dict) or not all(isinstance(entry.get(k), str)
                                                  for k in ("policy", "family")) or \
                not all(isinstance(entry.get(k), dict) for k in ("success", "rel_cost_iqm")):
            raise bad(w, "expected policy, family, success and rel_cost_iqm")
        _strings(entry.get("envs"), f"{where}: {w}.envs")
    for key, text in (("reference", ("env_id", "policy")),
                      ("experts", ("env_id", "dataset_id", "expert"))):
        entries = board.get(key, [])
        if not isinstance(entries, list):
            raise bad(key, "expected a list")
        for i, entry in enumerate(entries):
            _numbers_of(entry, f"{where}: {key}[{i}]", text)
            if key == "experts":
                _env_id(entry.get("env_id"), f"{where}: {key}[{i}].env_id")
    return board


def read_board(out_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """The validated ``leaderboard.json`` of ``out_dir``: ``FileNotFoundError`` when there is
    none, ``ValueError`` naming the problem when it is not a valid board."""
    path = Path(out_dir) / "leaderboard.json"
    if not Path(out_dir).is_dir():
        raise FileNotFoundError(f"{out_dir}: no such directory")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no leaderboard here (run `kcpo-gym leaderboard run "
                                f"--out {out_dir}` first)")
    try:
        board = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    return validate_board(board, str(path))
