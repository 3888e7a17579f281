"""The kcpo-gym expert-dataset schema: the one definition of the HDF5 layout (format_version 1).

Every dataset file written or read by kcpo-gym follows this layout; :mod:`kcpo_gym.data.dataset`
writes and reads it, and nothing else in the package describes it a second time.

Layout
------
::

    / (root) attributes
        format            str   "kcpo-gym-dataset"
        format_version    int   1
        dataset_id        str   e.g. "pendulum/boxddp-T10-v0"
        env_id            str   e.g. "KCPO/Pendulum-v0"
        horizon           int   T, the planning horizon
        n_state           int   n, the state dimension
        n_ctrl            int   m, the control dimension
        expert            str   JSON object {"name": str, "parameters": {...}}
        seed              int   the protocol seed
        kcpo_gym_version  str   version of kcpo-gym that wrote the file
        created           str   UTC ISO 8601 time stamp, e.g. "2026-01-01T00:00:00Z"
        plan_horizon      int   H, the length of the stored plans ``u_plan`` (only in files
                                that have them, e.g. the receding-horizon ``mpc`` family)
        (further scalar attributes -- str, int, float, bool -- may follow; readers keep them)

    /<split>  for split in train, val, test, val_ood, test_ood (at least one present)
        x_init      [N, n]      float64  initial states x_0
        u_lower     [N, m]      float64  per-sample lower control bound
        u_upper     [N, m]      float64  per-sample upper control bound
        goal        [N, n]      float64  goal state (goal-conditioned envs such as Reacher only;
                                         present in every split or in none)
        x           [N, T+1, n] float64  expert plan states, x[:, 0] == x_init
        u           [N, T, m]   float64  expert plan controls, u_lower <= u <= u_upper
        cost        [N]         float64  expert plan cost
        converged   [N]         bool     the expert's convergence flag
        iterations  [N]         int64    the expert's iteration count
        u_plan      [N, H, m]   float64  the expert's whole H-step plan, H = plan_horizon >= T;
                                         u == u_plan[:, :T] and x holds the states its first T
                                         controls predict (optional, with episode and t)
        episode     [N]         int64    the closed-loop episode a sample was visited in (its
                                         number within the split)
        t           [N]         int64    the step of that episode (0: the episode's start)

``u_plan``, ``episode`` and ``t`` come together (all three or none) and, like ``goal``, are present
in every split or in none; a file with ``u_plan`` carries ``plan_horizon``.

Horizon convention (the solvers'): x_{t+1} = f(x_t, u_t) for t = 0..T-1, so a plan has T+1 states
and T controls. Bounds are stored per sample, so datasets with mixed bounds need no new format.

Storage
-------
The file uses the HDF5 1.10 file format (``libver=("v110", "v110")``; readable by HDF5 >= 1.10,
h5py >= 3). Every array is gzip-compressed (level 4, with the shuffle filter) and carries an HDF5
Fletcher-32 checksum, so a flipped byte inside the data is detected on read. Arrays are chunked
along the sample axis (a chunk holds whole samples; see :func:`chunk_shape`). Object time stamps are
not recorded, so writing the same arrays with the same metadata (including ``created``) gives a
byte-identical file.

Dataset ids
-----------
Every id is ``<env-slug>/<name>`` (:data:`DATASET_ID_PATTERN`). Expert datasets -- the ones a
generator can (re)produce -- follow one grammar, written and read only by
:func:`format_dataset_id` and :func:`parse_dataset_id`::

    <env>/<expert>-T<horizon>-v<version>              seed 0, e.g. pendulum/boxddp-T10-v0
    <env>/<expert>-T<horizon>-seed<seed>-v<version>   seed > 0, e.g. pendulum/boxddp-T10-seed3-v0
    <env>/<expert>-H<H>-T<horizon>[-seed<seed>]-v<version>
                                                      a plan horizon H, e.g.
                                                      cartpole-swingup/mpc-H40-T10-v0
    <env>/<expert>[-H<H>]-T<horizon>[-seed<seed>]-<variant>-v<version>
                                                      a variant of the protocol
                                                      (:data:`DATASET_VARIANTS`), e.g. the
                                                      box-randomized pendulum/mpc-H40-T10-boxes-v0

``<env>`` is the env's short name (versions after v0 carry it: ``differential-drive-v1``),
``<expert>`` names the generator that produces it (``boxddp``, ``oodcurve``, ``mpc``). ``H`` is the
length of the labelling plans (``u_plan``), at least ``2T`` (:data:`MIN_PLAN_HORIZON_RATIO`; an id
with a shorter H is a ``ValueError``). A ``<variant>`` is one of :data:`DATASET_VARIANTS`
(``boxes``: every episode under its own box); a variant's versions count on their own
(``...-boxes-v0`` is the first box-randomized version). The file of an id is
:func:`dataset_file_name` (``pendulum_boxddp-T10-v0.h5``). A file whose id follows the grammar
must carry the same ``horizon`` and ``seed`` as its id, and ``plan_horizon`` = H when the id
names one.

Validation
----------
:func:`validate_split` and :func:`validate_metadata` check everything above -- field names, shapes
consistent with n, m, T (and H), dtypes, finiteness, ``u_lower < u_upper``, ``u`` and ``u_plan``
inside their bounds (within :data:`BOUND_TOLERANCE`), ``u == u_plan[:, :T]`` and ``x[:, 0] ==
x_init`` -- and raise :class:`ValueError` naming the split and field. The same checks run when a
file is written and when it is read.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from kcpo_gym.core.validation import check_box, check_int

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "SPLITS",
    "IN_DIST_SPLITS",
    "OOD_SPLITS",
    "DATASET_VARIANTS",
    "FIELDS",
    "ALL_FIELDS",
    "REQUIRED_FIELDS",
    "OPTIONAL_FIELDS",
    "ROOT_ATTRS",
    "FLOAT_FIELDS",
    "PLAN_FIELDS",
    "INT_FIELDS",
    "BOUND_TOLERANCE",
    "MIN_PLAN_HORIZON_RATIO",
    "DATASET_ID_PATTERN",
    "EXPERT_ID_PATTERN",
    "DatasetName",
    "format_dataset_id",
    "parse_dataset_id",
    "dataset_file_name",
    "field_shape",
    "chunk_shape",
    "validate_dataset_id",
    "validate_metadata",
    "validate_split",
    "validate_splits",
    "encode_expert",
    "decode_expert",
]

#: Value of the root attribute ``format``.
FORMAT = "kcpo-gym-dataset"
#: The format version this package writes, and the newest it reads.
FORMAT_VERSION = 1

#: Split names, in file order.
SPLITS: tuple[str, ...] = ("train", "val", "test", "val_ood", "test_ood")
#: Splits planned with the in-distribution bounds.
IN_DIST_SPLITS: tuple[str, ...] = ("train", "val", "test")
#: Splits planned with the out-of-distribution bounds (same initial states as their in-dist twin).
OOD_SPLITS: tuple[str, ...] = ("val_ood", "test_ood")

#: The fields of every expert dataset (``goal`` optional), in file order.
FIELDS: tuple[str, ...] = (
    "x_init",
    "u_lower",
    "u_upper",
    "goal",
    "x",
    "u",
    "cost",
    "converged",
    "iterations",
)
#: The receding-horizon fields: the whole plan and where in its episode a sample was visited
#: (all three or none; after :data:`FIELDS` in file order).
PLAN_FIELDS: tuple[str, ...] = ("u_plan", "episode", "t")
#: Every field a split may hold, in file order.
ALL_FIELDS: tuple[str, ...] = FIELDS + PLAN_FIELDS
OPTIONAL_FIELDS: tuple[str, ...] = ("goal", *PLAN_FIELDS)
REQUIRED_FIELDS: tuple[str, ...] = tuple(f for f in FIELDS if f not in OPTIONAL_FIELDS)
#: Fields stored as float64 (states, controls, bounds, goal, cost, plans); all must be finite.
FLOAT_FIELDS: tuple[str, ...] = ("x_init", "u_lower", "u_upper", "goal", "x", "u", "cost",
                                 "u_plan")
#: Fields stored as non-negative int64.
INT_FIELDS: tuple[str, ...] = ("iterations", "episode", "t")
#: An id's plan horizon H must be at least this many times its T.
MIN_PLAN_HORIZON_RATIO = 2
#: The protocol variants an expert-dataset id may name (``-<variant>`` before ``-v<k>``):
#: ``boxes``, each episode under its own box drawn from the box families (docs/datasets.md).
DATASET_VARIANTS: tuple[str, ...] = ("boxes",)

#: Root attributes every file carries (all of them required on read).
ROOT_ATTRS: tuple[str, ...] = (
    "format",
    "format_version",
    "dataset_id",
    "env_id",
    "horizon",
    "n_state",
    "n_ctrl",
    "expert",
    "seed",
    "kcpo_gym_version",
    "created",
)

#: How far (absolute, scaled by ``1 + |bound|``) a control may lie outside its bounds, and how far
#: ``x[:, 0]`` may differ from ``x_init``, before validation rejects the plan.
BOUND_TOLERANCE = 1e-9

#: Dataset ids look like ``<env-slug>/<name>``, e.g. ``pendulum/boxddp-T10-v0``. The grammars
#: end in ``\Z``, not ``$`` (which also matches before a final newline), and are used with
#: ``fullmatch``.
DATASET_ID_PATTERN = re.compile(r"^[a-z0-9][a-z0-9_-]*/[A-Za-z0-9][A-Za-z0-9._-]*\Z")

#: The expert-dataset grammar (see the module docstring); seed 0 has no ``-seed`` part, so every
#: dataset has exactly one id.
EXPERT_ID_PATTERN = re.compile(
    r"^(?P<env>[a-z0-9][a-z0-9-]*)/(?P<expert>[a-z][a-z0-9]*)(?:-H(?P<plan_horizon>[1-9][0-9]*))?"
    r"-T(?P<horizon>[1-9][0-9]*)(?:-seed(?P<seed>[1-9][0-9]*))?"
    r"(?:-(?P<variant>" + "|".join(map(re.escape, DATASET_VARIANTS)) + r"))?"
    r"-v(?P<version>0|[1-9][0-9]*)\Z"
)

_ISO8601 = re.compile(r"\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(\.\d+)?(Z|[+-]00:00)")

#: Target size of one compressed chunk before compression (bytes); see :func:`chunk_shape`.
CHUNK_BYTES = 64 * 1024


def field_shape(field: str, n_samples: int, horizon: int, n_state: int, n_ctrl: int,
                plan_horizon: int | None = None) -> tuple:
    """The required shape of ``field`` for N samples, horizon T, n states and m controls (and
    ``plan_horizon`` H for ``u_plan``; ``ValueError`` without it)."""
    if field == "u_plan":
        if plan_horizon is None:
            raise ValueError("field 'u_plan': the file has no plan_horizon (H) attribute")
        return (n_samples, plan_horizon, n_ctrl)
    shapes = {
        "x_init": (n_samples, n_state),
        "u_lower": (n_samples, n_ctrl),
        "u_upper": (n_samples, n_ctrl),
        "goal": (n_samples, n_state),
        "x": (n_samples, horizon + 1, n_state),
        "u": (n_samples, horizon, n_ctrl),
        "cost": (n_samples,),
        "converged": (n_samples,),
        "iterations": (n_samples,),
        "episode": (n_samples,),
        "t": (n_samples,),
    }
    try:
        return shapes[field]
    except KeyError:
        raise ValueError(f"unknown field {field!r}; fields are {', '.join(ALL_FIELDS)}") from None


def field_dtype(field: str) -> np.dtype:
    """The stored dtype of ``field``."""
    if field in FLOAT_FIELDS:
        return np.dtype(np.float64)
    if field == "converged":
        return np.dtype(np.bool_)
    if field in INT_FIELDS:
        return np.dtype(np.int64)
    raise ValueError(f"unknown field {field!r}; fields are {', '.join(ALL_FIELDS)}")


def chunk_shape(shape: tuple, itemsize: int) -> tuple:
    """Chunk shape for an array of ``shape``: whole samples, about :data:`CHUNK_BYTES` per chunk."""
    per_sample = itemsize * math.prod(shape[1:])
    rows = max(1, min(shape[0], CHUNK_BYTES // max(1, per_sample)))
    return (rows, *shape[1:])


def validate_dataset_id(dataset_id: Any) -> str:
    """Check a dataset id (``<env-slug>/<name>``) and return it."""
    if not isinstance(dataset_id, str) or not DATASET_ID_PATTERN.fullmatch(dataset_id):
        raise ValueError(
            f"dataset_id: {dataset_id!r} is not a valid dataset id "
            "(expected '<env-slug>/<name>', e.g. 'pendulum/boxddp-T10-v0')"
        )
    return dataset_id


class DatasetName(NamedTuple):
    """The parts of an expert-dataset id (:func:`parse_dataset_id`)."""

    env: str  #: the env's short name, e.g. "pendulum"
    expert: str  #: the generator's name, e.g. "boxddp"
    horizon: int  #: T
    seed: int  #: the protocol seed
    version: int  #: the dataset version (the ``-v<k>`` suffix)
    plan_horizon: int | None = None  #: H, the labelling plans' length (the ``-H<H>`` part)
    variant: str | None = None  #: the protocol variant (:data:`DATASET_VARIANTS`), or None


def _check_plan_horizon(dataset_id: str, plan_horizon: int | None, horizon: int) -> None:
    if plan_horizon is not None and plan_horizon < MIN_PLAN_HORIZON_RATIO * horizon:
        raise ValueError(
            f"dataset_id {dataset_id!r}: the plan horizon H={plan_horizon} must be at least "
            f"{MIN_PLAN_HORIZON_RATIO}T = {MIN_PLAN_HORIZON_RATIO * horizon} (T={horizon})"
        )


def format_dataset_id(env: str, horizon: int, seed: int = 0, *, expert: str = "boxddp",
                      version: int = 0, plan_horizon: int | None = None,
                      variant: str | None = None) -> str:
    """The id of an expert dataset: ``("pendulum", 10)`` -> ``"pendulum/boxddp-T10-v0"``,
    ``("pendulum", 10, seed=3)`` -> ``"pendulum/boxddp-T10-seed3-v0"``, ``("pendulum", 10,
    expert="mpc", plan_horizon=40)`` -> ``"pendulum/mpc-H40-T10-v0"`` (H >= 2T); with
    ``variant="boxes"`` -> ``"pendulum/mpc-H40-T10-boxes-v0"``."""
    horizon = check_int("horizon", horizon, minimum=1)
    seed = check_int("seed", seed, minimum=0)
    version = check_int("version", version, minimum=0)
    seed_part = f"-seed{seed}" if seed else ""
    plan_part = ""
    if plan_horizon is not None:
        plan_part = f"-H{check_int('plan_horizon', plan_horizon, minimum=1)}"
    if variant is not None and variant not in DATASET_VARIANTS:
        raise ValueError(f"variant: expected None or one of {', '.join(DATASET_VARIANTS)}, "
                         f"got {variant!r}")
    variant_part = "" if variant is None else f"-{variant}"
    dataset_id = f"{env}/{expert}{plan_part}-T{horizon}{seed_part}{variant_part}-v{version}"
    if not EXPERT_ID_PATTERN.fullmatch(dataset_id):
        raise ValueError(f"env {env!r} / expert {expert!r}: not valid in a dataset id "
                         "(lowercase letters, digits and '-'; the expert name without '-')")
    _check_plan_horizon(dataset_id, plan_horizon, horizon)
    return dataset_id


def parse_dataset_id(dataset_id: Any) -> DatasetName:
    """Split an expert-dataset id into its parts (inverse of :func:`format_dataset_id`).

    ``ValueError`` naming ``dataset_id`` for anything else (including ``-seed0``: seed 0 has no
    seed part, and a plan horizon ``-H<H>`` below ``2T``).
    """
    m = EXPERT_ID_PATTERN.fullmatch(dataset_id) if isinstance(dataset_id, str) else None
    if m is None:
        raise ValueError(
            f"dataset_id {dataset_id!r} is not an expert dataset id "
            "('<env>/<expert>-T<horizon>-v<version>' or "
            "'<env>/<expert>-T<horizon>-seed<seed>-v<version>', optionally with a plan horizon "
            "'<env>/<expert>-H<H>-T<horizon>...', and a variant '...-boxes-v<version>', "
            "e.g. 'pendulum/boxddp-T10-v0', 'pendulum/mpc-H40-T10-v0', "
            "'pendulum/mpc-H40-T10-boxes-v0')"
        )
    plan_horizon = int(m["plan_horizon"]) if m["plan_horizon"] else None
    _check_plan_horizon(dataset_id, plan_horizon, int(m["horizon"]))
    return DatasetName(m["env"], m["expert"], int(m["horizon"]), int(m["seed"] or 0),
                       int(m["version"]), plan_horizon, m["variant"])


def dataset_file_name(dataset_id: str) -> str:
    """The file name of a dataset id: ``pendulum/boxddp-T10-v0`` -> ``pendulum_boxddp-T10-v0.h5``
    (in ``datasets/``, the cache and on a remote)."""
    return validate_dataset_id(dataset_id).replace("/", "_") + ".h5"


def encode_expert(expert: Any) -> str:
    """The JSON text stored in the ``expert`` attribute; checks ``{"name": str, "parameters":
    {}}``."""
    if isinstance(expert, str):
        expert = decode_expert(expert)
    if not isinstance(expert, Mapping):
        raise ValueError(
            "expert: expected a dict {'name': str, 'parameters': dict}, "
            f"got {type(expert).__name__}"
        )
    name, params = expert.get("name"), expert.get("parameters", {})
    if not isinstance(name, str) or not name:
        raise ValueError("expert: 'name' must be a non-empty string")
    if not isinstance(params, Mapping):
        raise ValueError("expert: 'parameters' must be a dict")
    try:
        return json.dumps(dict(expert), sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"expert: not JSON-serialisable ({exc})") from None


def decode_expert(text: Any) -> dict:
    """Decode the ``expert`` attribute (JSON text) into a dict."""
    if isinstance(text, bytes):
        text = text.decode("utf-8")
    if not isinstance(text, str):
        raise ValueError(f"expert: expected JSON text, got {type(text).__name__}")
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"expert: not valid JSON ({exc})") from None
    if not isinstance(value, dict) or not isinstance(value.get("name"), str):
        raise ValueError("expert: expected a JSON object with a string 'name'")
    value.setdefault("parameters", {})
    return value


def _int_attr(meta: Mapping, key: str, minimum: int) -> int:
    value = meta.get(key)
    if isinstance(value, np.integer):
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{key}: expected an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{key}: expected an integer >= {minimum}, got {value}")
    return value


def _str_attr(meta: Mapping, key: str) -> str:
    value = meta.get(key)
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    if not isinstance(value, str) or not value:
        raise ValueError(f"{key}: expected a non-empty string, got {value!r}")
    return value


def validate_metadata(meta: Mapping[str, Any]) -> dict[str, Any]:
    """Check a complete set of root attributes and return it normalised.

    ``expert`` may be a dict or its JSON text; the result holds the dict. Extra keys must be scalars
    (str, int, float, bool).
    """
    missing = [k for k in ROOT_ATTRS if k not in meta]
    if missing:
        raise ValueError(f"missing metadata: {', '.join(missing)}")
    out: dict[str, Any] = {}
    fmt = _str_attr(meta, "format")
    if fmt != FORMAT:
        raise ValueError(f"format: expected {FORMAT!r}, got {fmt!r}")
    out["format"] = fmt
    version = _int_attr(meta, "format_version", 1)
    if version > FORMAT_VERSION:
        raise ValueError(
            f"format_version {version} is newer than this reader supports "
            f"(format_version {FORMAT_VERSION}); upgrade kcpo-gym"
        )
    out["format_version"] = version
    out["dataset_id"] = validate_dataset_id(_str_attr(meta, "dataset_id"))
    out["env_id"] = _str_attr(meta, "env_id")
    out["horizon"] = _int_attr(meta, "horizon", 1)
    out["n_state"] = _int_attr(meta, "n_state", 1)
    out["n_ctrl"] = _int_attr(meta, "n_ctrl", 1)
    expert = meta["expert"]
    out["expert"] = decode_expert(encode_expert(expert))
    out["seed"] = _int_attr(meta, "seed", 0)
    out["kcpo_gym_version"] = _str_attr(meta, "kcpo_gym_version")
    created = _str_attr(meta, "created")
    if not _ISO8601.fullmatch(created):
        raise ValueError(
            "created: expected a UTC ISO 8601 time stamp like '2026-01-01T00:00:00Z', "
            f"got {created!r}"
        )
    out["created"] = created
    if meta.get("plan_horizon") is not None:
        out["plan_horizon"] = _int_attr(meta, "plan_horizon", out["horizon"])
    _check_id_matches(out)
    for key, value in meta.items():
        if key in out or (key == "plan_horizon" and value is None):
            continue
        if isinstance(value, bytes):
            value = value.decode("utf-8")
        elif isinstance(value, np.generic):
            value = value.item()
        if not isinstance(value, (str, int, float, bool)):
            raise ValueError(
                f"{key}: extra metadata must be a str, int, float or bool, "
                f"got {type(value).__name__} "
                "(put structured information into expert['parameters'])"
            )
        out[key] = value
    return out


def _check_id_matches(meta: Mapping[str, Any]) -> None:
    """An id of the expert grammar names its horizon and seed (and plan horizon): the
    attributes must agree."""
    try:
        name = parse_dataset_id(meta["dataset_id"])
    except ValueError:
        return
    for key in ("horizon", "seed"):
        if meta[key] != getattr(name, key):
            raise ValueError(f"{key}: {meta[key]} does not match dataset_id "
                             f"{meta['dataset_id']!r} ({key} {getattr(name, key)})")
    if name.plan_horizon is not None and meta.get("plan_horizon") != name.plan_horizon:
        raise ValueError(f"plan_horizon: {meta.get('plan_horizon')} does not match dataset_id "
                         f"{meta['dataset_id']!r} (H {name.plan_horizon})")


def _as_array(value: Any, where: str) -> np.ndarray:
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # torch tensor, without importing torch
        value = value.detach().cpu().numpy()
    try:
        arr = np.asarray(value)
    except Exception as exc:  # noqa: BLE001 - anything that is not array-like
        raise ValueError(f"{where}: not an array ({exc})") from None
    if arr.dtype == object:
        raise ValueError(f"{where}: not a numeric array (dtype object)")
    return arr


def validate_split(
    name: str,
    fields: Mapping[str, Any],
    *,
    horizon: int,
    n_state: int,
    n_ctrl: int,
    plan_horizon: int | None = None,
) -> dict[str, np.ndarray]:
    """Check one split's arrays against the schema and return them with their stored dtypes.

    Float fields may come in any real floating or integer dtype (they are converted to float64);
    ``converged`` must be boolean, ``iterations``, ``episode`` and ``t`` non-negative integers.
    ``plan_horizon`` is H, the length of ``u_plan [N, H, m]`` (required when the split has it).
    Raises ``ValueError`` naming the split and field for a missing or unknown field, a wrong shape
    or dtype, a non-finite value, ``u_lower >= u_upper``, a control outside its bounds,
    ``x[:, 0] != x_init``, some but not all of ``u_plan``/``episode``/``t``, or
    ``u != u_plan[:, :T]``.
    """
    if name not in SPLITS:
        raise ValueError(f"split {name!r}: unknown split; splits are {', '.join(SPLITS)}")
    if not isinstance(fields, Mapping):
        raise ValueError(f"split {name!r}: expected a dict of arrays, got {type(fields).__name__}")
    unknown = sorted(set(fields) - set(ALL_FIELDS))
    if unknown:
        raise ValueError(
            f"split {name!r}: unknown field(s) {', '.join(map(repr, unknown))}; "
            f"fields are {', '.join(ALL_FIELDS)}"
        )
    missing = [f for f in REQUIRED_FIELDS if f not in fields]
    if missing:
        raise ValueError(f"split {name!r}: missing field(s) {', '.join(missing)}")
    plan = [f for f in PLAN_FIELDS if f in fields]
    if plan and len(plan) != len(PLAN_FIELDS):
        absent = [f for f in PLAN_FIELDS if f not in fields]
        raise ValueError(f"split {name!r}: field(s) {', '.join(absent)} missing beside "
                         f"{', '.join(plan)} ({', '.join(PLAN_FIELDS)} come together)")
    if plan and plan_horizon is None:
        raise ValueError(f"split {name!r}, field 'u_plan': no plan_horizon (H) given for it")
    if plan and plan_horizon < horizon:
        raise ValueError(f"split {name!r}, field 'u_plan': plan_horizon {plan_horizon} is "
                         f"shorter than the horizon T={horizon}")

    arrays: dict[str, np.ndarray] = {}
    n_samples: int | None = None
    for field in ALL_FIELDS:
        if field not in fields:
            continue
        where = f"split {name!r}, field {field!r}"
        arr = _as_array(fields[field], where)
        if arr.ndim == 0:
            raise ValueError(f"{where}: expected an array with a sample axis, got a scalar")
        if n_samples is None:
            n_samples = arr.shape[0]
            if n_samples < 1:
                raise ValueError(f"{where}: a split needs at least one sample, got 0")
        want = field_shape(field, n_samples, horizon, n_state, n_ctrl, plan_horizon)
        if arr.shape != want:
            plan_part = f", H={plan_horizon}" if field == "u_plan" else ""
            raise ValueError(
                f"{where}: expected shape {list(want)} (N={n_samples}, T={horizon}, n={n_state}, "
                f"m={n_ctrl}{plan_part}), got {list(arr.shape)}"
            )
        dtype = field_dtype(field)
        kind = arr.dtype.kind
        if dtype.kind == "f":
            if kind not in "fiu":
                raise ValueError(f"{where}: expected a real float array, got dtype {arr.dtype}")
            arr = np.ascontiguousarray(arr, dtype=np.float64)
            if not np.isfinite(arr).all():
                bad = int((~np.isfinite(arr)).sum())
                raise ValueError(f"{where}: {bad} non-finite value(s) (NaN or inf)")
        elif dtype.kind == "b":
            if kind != "b":
                raise ValueError(f"{where}: expected a bool array, got dtype {arr.dtype}")
            arr = np.ascontiguousarray(arr, dtype=np.bool_)
        else:
            if kind not in "iu":
                raise ValueError(f"{where}: expected an integer array, got dtype {arr.dtype}")
            if arr.size and (arr.min() < 0 or (kind == "u" and arr.max() > np.iinfo(np.int64).max)):
                what = "iteration counts" if field == "iterations" else "integers"
                raise ValueError(f"{where}: expected non-negative {what}")
            arr = np.ascontiguousarray(arr, dtype=np.int64)
        arrays[field] = arr

    lo, hi, u = arrays["u_lower"], arrays["u_upper"], arrays["u"]
    check_box(lo, hi, n_ctrl, shape=(lo.shape[0],), name="u_lower/u_upper",
              where=f"split {name!r}")
    tol_lo = BOUND_TOLERANCE * (1.0 + np.abs(lo))[:, None, :]
    tol_hi = BOUND_TOLERANCE * (1.0 + np.abs(hi))[:, None, :]
    outside = (u < lo[:, None, :] - tol_lo) | (u > hi[:, None, :] + tol_hi)
    if outside.any():
        i, t, j = (int(v) for v in np.argwhere(outside)[0])
        raise ValueError(
            f"split {name!r}, field 'u': {int(outside.sum())} control(s) outside "
            f"[u_lower, u_upper] (first: sample {i}, step {t}, component {j}: "
            f"{u[i, t, j]!r} not in [{lo[i, j]!r}, {hi[i, j]!r}])"
        )
    if "u_plan" in arrays:
        up = arrays["u_plan"]
        outside = (up < lo[:, None, :] - tol_lo) | (up > hi[:, None, :] + tol_hi)
        if outside.any():
            i, t, j = (int(v) for v in np.argwhere(outside)[0])
            raise ValueError(
                f"split {name!r}, field 'u_plan': {int(outside.sum())} control(s) outside "
                f"[u_lower, u_upper] (first: sample {i}, step {t}, component {j})"
            )
        if not np.array_equal(u, up[:, :horizon]):
            i = int(np.argwhere((u != up[:, :horizon]).any(axis=(1, 2)))[0, 0])
            raise ValueError(f"split {name!r}, field 'u': u must equal u_plan[:, :T] (T={horizon}; "
                             f"first difference at sample {i})")
    x0, xi = arrays["x"][:, 0], arrays["x_init"]
    if not (np.abs(x0 - xi) <= BOUND_TOLERANCE * (1.0 + np.abs(xi))).all():
        raise ValueError(f"split {name!r}, field 'x': x[:, 0] must equal x_init")
    return arrays


def validate_splits(
    splits: Mapping[str, Mapping[str, Any]],
    *,
    horizon: int,
    n_state: int,
    n_ctrl: int,
    plan_horizon: int | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """Validate every split (see :func:`validate_split`); ``goal`` and the plan fields
    (``u_plan``, ``episode``, ``t``) must each be in all splits or none."""
    if not isinstance(splits, Mapping) or not splits:
        raise ValueError(f"splits: expected a non-empty dict of splits ({', '.join(SPLITS)})")
    unknown = sorted(set(splits) - set(SPLITS))
    if unknown:
        raise ValueError(
            f"splits: unknown split(s) {', '.join(map(repr, unknown))}; "
            f"splits are {', '.join(SPLITS)}"
        )
    out = {
        name: validate_split(name, splits[name], horizon=horizon, n_state=n_state, n_ctrl=n_ctrl,
                             plan_horizon=plan_horizon)
        for name in SPLITS
        if name in splits
    }
    for field, what in (("goal", "a goal"), ("u_plan", "plans (u_plan, episode, t)")):
        having = {name for name, arrays in out.items() if field in arrays}
        if having and having != set(out):
            without = sorted(set(out) - having)
            raise ValueError(
                f"split {without[0]!r}, field {field!r}: missing, but other splits have {what} "
                f"({field} must be present in every split or in none)"
            )
    return out
