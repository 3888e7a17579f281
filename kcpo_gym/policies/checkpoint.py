"""Policy checkpoints: one safetensors file, weights plus JSON metadata.

Layout: the policy's ``state_dict`` weights, each stored in one of three encodings (chosen per
weight with ``weights_dtype``; float32 by default):

* ``float32`` — tensor ``<name>`` as is;
* ``float16`` — tensor ``<name>`` rounded to float16;
* ``int16`` — tensors ``<name>::int16`` (int16, the weight's shape) and ``<name>::scale``
  (float32, one per row of the first axis; one for a vector): ``w = q · scale`` with
  ``scale = max|row| / 32767`` — two bytes a weight like float16, with 15 bits of resolution
  per row instead of float16's 11;
* ``int24`` — the same with ``q = 256·hi + lo`` in ``<name>::int24hi`` (int16) and
  ``<name>::int24lo`` (uint8) and ``scale = max|row| / (2²³ − 1)``: three bytes a weight, 23
  bits of resolution per row (the zoo uses ``int16`` or ``int24`` where the plans allow);

and, in the safetensors header's metadata, one key ``"kcpo_gym"`` holding a JSON object::

    {"format": "kcpo-gym-policy", "format_version": 1, "policy": "kcpo",
     "class": "kcpo_gym.policies.kcpo:KCPOPolicy", "env_id": "KCPO/Pendulum-v0", "horizon": 10,
     "config": {...}, "dataset_id": "pendulum/boxddp-T10-v0" | null, "seed": 0 | null,
     "weights_dtype": "float32" | "float16" | "int16" | "int24" | "mixed",
     "weights_sha256": "<hex>",
     "versions": {"kcpo_gym": "...", "torch": "..."}}

``weights_sha256`` is the sha256 of the stored tensors (names, dtypes, shapes and bytes, by
sorted name), so flipped bytes are caught. Loading reads tensors only (safetensors never
executes code from a file), rebuilds the policy with its registered class's constructor
(``cls(env_id, horizon=horizon, **config)``), decodes the weights into the networks' dtype and
loads them. A file that is not a safetensors file, a foreign safetensors file, a newer
``format_version``, a checksum mismatch or weights that do not fit the class raise
:class:`CheckpointError` (a ``ValueError``) naming the file. Files are written atomically
(:func:`kcpo_gym.core.files.atomic_path`); the same weights and metadata give the same bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from kcpo_gym.core.files import atomic_path
from kcpo_gym.policies.base import Policy

__all__ = ["ENCODINGS", "FORMAT", "FORMAT_VERSION", "CheckpointError", "decode", "encode", "load",
           "read_metadata", "save", "stored_value", "weights_sha256"]

FORMAT = "kcpo-gym-policy"
FORMAT_VERSION = 1
_META_KEY = "kcpo_gym"
#: The per-weight storage encodings (see the module docstring).
ENCODINGS = ("float32", "float16", "int16", "int24")
_INT16, _HI, _LO, _SCALE = "::int16", "::int24hi", "::int24lo", "::scale"
_LEVELS = {"int16": 32767, "int24": 2**23 - 1}


class CheckpointError(ValueError):
    """A file that is not a valid kcpo-gym policy checkpoint (the message names it)."""


def _versions() -> dict[str, str]:
    from kcpo_gym import __version__

    return {"kcpo_gym": str(__version__), "torch": torch.__version__}


def weights_sha256(tensors: dict[str, torch.Tensor]) -> str:
    """sha256 of named tensors: name, dtype, shape and bytes of each, by sorted name."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(f"{name}|{str(t.dtype)}|{list(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def encode(name: str, weight: torch.Tensor, encoding: str) -> dict[str, torch.Tensor]:
    """The stored tensors of one weight in ``encoding`` (see the module docstring)."""
    w = weight.detach().to("cpu", torch.float32).contiguous()
    if encoding == "float32" or not weight.is_floating_point():
        return {name: weight.detach().cpu().contiguous().clone()}
    if encoding == "float16":
        return {name: w.to(torch.float16)}
    levels = _LEVELS[encoding]
    rows = w.reshape(1 if w.ndim < 2 else w.shape[0], -1)
    scale = rows.abs().amax(dim=1) / levels
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    # float32 resolves the int16 range; the int24 range needs float64
    if encoding == "int16":
        ratio = rows / scale[:, None]
    else:
        ratio = rows.double() / scale.double()[:, None]
    q = torch.round(ratio).clamp(-levels, levels).to(torch.int32).reshape(w.shape)
    if encoding == "int16":
        return {name + _INT16: q.to(torch.int16).contiguous(), name + _SCALE: scale.contiguous()}
    hi = torch.div(q, 256, rounding_mode="floor")
    return {name + _HI: hi.to(torch.int16).contiguous(),
            name + _LO: (q - 256 * hi).to(torch.uint8).contiguous(),
            name + _SCALE: scale.contiguous()}


def decode(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The weights (float32 for the lossy encodings) from stored tensors; ``ValueError`` for
    integer values without their scale (or one of the wrong size)."""
    out: dict[str, torch.Tensor] = {}
    for key, t in tensors.items():
        if key.endswith((_SCALE, _LO)):
            continue
        if key.endswith((_INT16, _HI)):
            suffix = _INT16 if key.endswith(_INT16) else _HI
            name = key[: -len(suffix)]
            q = t.to(torch.int32)
            if suffix == _HI:
                lo = tensors.get(name + _LO)
                if lo is None or lo.shape != t.shape:
                    raise ValueError(f"weight {name!r}: int24 values without their low bytes")
                q = 256 * q + lo.to(torch.int32)
            scale = tensors.get(name + _SCALE)
            rows = q.reshape(1 if q.ndim < 2 else q.shape[0], -1)
            if scale is None or scale.shape != (rows.shape[0],):
                raise ValueError(f"weight {name!r}: integer values without a matching scale")
            out[name] = (rows.to(torch.float32) * scale[:, None]).reshape(t.shape)
        else:
            out[key] = t.to(torch.float32) if t.dtype == torch.float16 else t
    return out


def stored_value(weight: torch.Tensor, encoding: str) -> torch.Tensor:
    """What loading returns for ``weight`` stored in ``encoding`` (in the weight's dtype)."""
    return decode(encode("w", weight, encoding))["w"].to(weight.dtype)


def save(policy: Policy, path: str | os.PathLike[str],
         weights_dtype: str | Mapping[str, str] = "float32") -> Path:
    """Write ``policy`` to ``path`` (see the module docstring); returns the path.

    ``weights_dtype``: an encoding of :data:`ENCODINGS` for every weight, or a mapping from
    weight names to encodings (unnamed weights stay float32).
    """
    from safetensors.torch import save_file

    if not isinstance(policy, Policy):
        raise TypeError(f"policy must be a kcpo_gym.policies.Policy, got {type(policy).__name__}")
    state = policy.state_dict()
    if isinstance(weights_dtype, Mapping):
        unknown = sorted(set(weights_dtype) - set(state))
        if unknown:
            raise ValueError(f"weights_dtype names weights the policy lacks: {unknown[:4]}")
        per_tensor = {k: weights_dtype.get(k, "float32") for k in state}
    else:
        per_tensor = {k: weights_dtype for k in state}
    bad = sorted({d for d in per_tensor.values() if d not in ENCODINGS})
    if bad:
        raise ValueError(f"weights_dtype must be one of {list(ENCODINGS)}, got {bad[0]!r}")
    tensors: dict[str, torch.Tensor] = {}
    for k, v in state.items():
        tensors.update(encode(k, v, per_tensor[k]))
    kinds = sorted(set(per_tensor.values()))
    meta = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "policy": policy.name,
        "class": f"{type(policy).__module__}:{type(policy).__qualname__}",
        "env_id": policy.env_id, "horizon": policy.horizon, "config": policy.config,
        "dataset_id": policy.dataset_id, "seed": policy.seed,
        "weights_dtype": kinds[0] if len(kinds) == 1 else "mixed",
        "weights_sha256": weights_sha256(tensors), "versions": _versions(),
    }
    try:
        header = json.dumps(meta, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{policy.name}: config must be JSON-serialisable ({exc})") from None
    path = Path(os.fspath(path))
    with atomic_path(path, suffix=path.suffix) as tmp:
        save_file(tensors, str(tmp), metadata={_META_KEY: header})
    return path


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checked metadata of a checkpoint (no weights read)."""
    meta, _ = _open(Path(os.fspath(path)), read_tensors=False)
    return meta


def _open(path: Path, read_tensors: bool) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    from safetensors import safe_open

    if not path.exists():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    if path.is_dir():
        raise CheckpointError(f"{path}: is a directory, not a checkpoint file")
    tensors: dict[str, torch.Tensor] = {}
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
            if read_tensors:
                tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as exc:  # noqa: BLE001 - safetensors raises assorted errors on bad bytes
        raise CheckpointError(f"{path}: not a kcpo-gym policy checkpoint (unreadable as "
                              f"safetensors: {exc})") from None
    if _META_KEY not in header:
        raise CheckpointError(f"{path}: not a kcpo-gym policy checkpoint (a safetensors file "
                              f"without kcpo-gym metadata)")
    try:
        meta = json.loads(header[_META_KEY])
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: corrupt checkpoint metadata ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a kcpo-gym policy checkpoint (format "
                              f"{meta.get('format') if isinstance(meta, dict) else meta!r})")
    version = meta.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise CheckpointError(f"{path}: format_version must be an integer, got {version!r}")
    if version > FORMAT_VERSION:
        raise CheckpointError(f"{path}: format_version {version} is newer than this kcpo-gym "
                              f"reads ({FORMAT_VERSION}); upgrade kcpo-gym to load it")
    for key, kind in (("policy", str), ("env_id", str), ("horizon", int), ("config", dict),
                      ("weights_dtype", str), ("weights_sha256", str)):
        if not isinstance(meta.get(key), kind):
            raise CheckpointError(f"{path}: corrupt checkpoint metadata ({key!r} missing or "
                                  f"not a {kind.__name__})")
    if read_tensors and weights_sha256(tensors) != meta["weights_sha256"]:
        raise CheckpointError(f"{path}: corrupt checkpoint (the weights do not match their "
                              f"sha256)")
    return meta, tensors


def load(path: str | os.PathLike[str]) -> Policy:
    """Rebuild the policy saved at ``path`` (float32 networks, whatever the stored dtype)."""
    from kcpo_gym.policies.registry import policy_class

    path = Path(os.fspath(path))
    meta, tensors = _open(path, read_tensors=True)
    try:
        cls = policy_class(meta["policy"])
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: cannot rebuild policy {meta['policy']!r}: {exc}") from None
    try:
        policy = cls(meta["env_id"], horizon=meta["horizon"], **meta["config"])
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: cannot rebuild {cls.__name__} from its metadata: "
                              f"{exc}") from None
    try:
        tensors = decode(tensors)
    except ValueError as exc:
        raise CheckpointError(f"{path}: corrupt checkpoint ({exc})") from None
    own = policy.state_dict()
    if set(own) != set(tensors):
        missing, extra = sorted(set(own) - set(tensors)), sorted(set(tensors) - set(own))
        raise CheckpointError(f"{path}: the weights do not fit {cls.__name__} (missing "
                              f"{missing[:4]}, unexpected {extra[:4]})")
    for k, v in own.items():
        if tuple(v.shape) != tuple(tensors[k].shape):
            raise CheckpointError(f"{path}: weight {k!r} has shape {list(tensors[k].shape)}, "
                                  f"{cls.__name__} expects {list(v.shape)}")
        tensors[k] = tensors[k].to(v.dtype)
    policy.load_state_dict(tensors)
    policy.dataset_id = meta.get("dataset_id")
    policy.seed = meta.get("seed")
    policy.eval()
    return policy
