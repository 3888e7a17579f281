"""The bytes of a policy checkpoint (the layout in :mod:`~kcpo_gym.policies.checkpoint`): the
weight encodings (:func:`encode`, :func:`decode`), the hash (:func:`checkpoint_sha256`), the
atomic write of a policy's weights and metadata (:func:`save_policy`) and the checked read of
a file (:func:`read_metadata`, :func:`_open`).

It knows no policy class: :meth:`Policy.save <kcpo_gym.policies.Policy.save>` writes through it
and :mod:`~kcpo_gym.policies.checkpoint` (which rebuilds the registered class) reads through
it, so the imports run one way: ``checkpoint`` → ``registry`` → ``base`` → ``serialization``.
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
from kcpo_gym.core.platform import versions

__all__ = ["ENCODINGS", "FORMAT", "FORMAT_VERSION", "CheckpointError", "canonical_metadata",
           "checkpoint_sha256", "decode", "encode", "read_metadata", "save_policy",
           "stored_value"]

FORMAT = "kcpo-gym-policy"
#: 2: ``sha256`` covers metadata and tensors (1: ``weights_sha256``, the tensors only; not read).
FORMAT_VERSION = 2
_META_KEY = "kcpo_gym"
_HASH_KEY = "sha256"
#: The per-weight storage encodings (see :mod:`~kcpo_gym.policies.checkpoint`).
ENCODINGS = ("float32", "float16", "int16", "int24")
_INT16, _HI, _LO, _SCALE = "::int16", "::int24hi", "::int24lo", "::scale"
_LEVELS = {"int16": 32767, "int24": 2**23 - 1}


class CheckpointError(ValueError):
    """A file that is not a valid kcpo-gym policy checkpoint (the message names it)."""


def canonical_metadata(meta: Mapping[str, Any]) -> bytes:
    """The metadata bytes the hash covers: every key of ``meta`` but ``"sha256"``, as JSON with
    sorted keys, separators ``","`` and ``":"``, ASCII only; ``ValueError``/``TypeError`` for
    NaN, infinities or values JSON cannot hold."""
    body = {k: v for k, v in meta.items() if k != _HASH_KEY}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=False).encode("ascii")


def checkpoint_sha256(meta: Mapping[str, Any], tensors: Mapping[str, torch.Tensor]) -> str:
    """The checkpoint hash: sha256 of :func:`canonical_metadata`, a newline, then each tensor by
    sorted name as ``<name>|<dtype>|<shape>|`` and its bytes."""
    h = hashlib.sha256(canonical_metadata(meta))
    h.update(b"\n")
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(f"{name}|{str(t.dtype)}|{list(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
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


_PART_DTYPES = {_INT16: torch.int16, _HI: torch.int16, _LO: torch.uint8, _SCALE: torch.float32}


def _split(key: str) -> tuple[str, str]:
    """``"w::int16"`` -> ``("w", "::int16")``; ``"w"`` -> ``("w", "")``."""
    for suffix in _PART_DTYPES:
        if key.endswith(suffix):
            return key[: -len(suffix)], suffix
    return key, ""


def _check_parts(tensors: Mapping[str, torch.Tensor]) -> None:
    """``ValueError`` for encoded parts of the wrong dtype, stray parts (a scale or low bytes
    without their values) or a weight stored twice."""
    values: dict[str, str] = {}
    for key, t in tensors.items():
        name, suffix = _split(key)
        if suffix and t.dtype != _PART_DTYPES[suffix]:
            raise ValueError(f"tensor {key!r} is {t.dtype}, expected {_PART_DTYPES[suffix]}")
        if suffix in ("", _INT16, _HI):
            if name in values:
                raise ValueError(f"weight {name!r} is stored twice ({values[name]!r}, {key!r})")
            values[name] = key
    for key in tensors:
        name, suffix = _split(key)
        wanted = {_SCALE: (_INT16, _HI), _LO: (_HI,)}.get(suffix, ())
        if wanted and values.get(name) not in {name + w for w in wanted}:
            raise ValueError(f"tensor {key!r} without the values it belongs to")


def decode(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The weights (float32 for the lossy encodings) from stored tensors; ``ValueError`` for
    integer values without their scale (or one of the wrong size), parts of the wrong dtype,
    stray parts or a weight stored twice."""
    _check_parts(tensors)
    out: dict[str, torch.Tensor] = {}
    for key, t in tensors.items():
        name, suffix = _split(key)
        if suffix in (_SCALE, _LO):
            continue
        if suffix:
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


def save_policy(policy: Any, path: str | os.PathLike[str],
                weights_dtype: str | Mapping[str, str] = "float32") -> Path:
    """Write ``policy`` (a :class:`~kcpo_gym.policies.Policy`: its ``state_dict``, ``name``,
    ``env_id``, ``horizon``, ``config``, ``dataset_id`` and ``seed``) to ``path`` (layout in
    :mod:`~kcpo_gym.policies.checkpoint`); returns the path.

    ``weights_dtype``: an encoding of :data:`ENCODINGS` for every weight, or a mapping from
    weight names to encodings (unnamed weights stay float32).
    """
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
        "weights_dtype": kinds[0] if len(kinds) == 1 else "mixed", "versions": versions(),
    }
    try:
        meta[_HASH_KEY] = checkpoint_sha256(meta, tensors)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{policy.name}: config must be JSON-serialisable ({exc})") from None
    return _write(Path(os.fspath(path)), meta, tensors)


def _write(path: Path, meta: Mapping[str, Any], tensors: dict[str, torch.Tensor]) -> Path:
    """Write ``tensors`` with ``meta`` (hash included) to ``path`` atomically."""
    from safetensors.torch import save_file

    header = json.dumps(meta, sort_keys=True, allow_nan=False)
    with atomic_path(path, suffix=path.suffix) as tmp:
        save_file(tensors, str(tmp), metadata={_META_KEY: header})
    return path


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checked metadata of a checkpoint (the hash verified; no policy built)."""
    meta, _ = _open(Path(os.fspath(path)))
    return meta


def _refuse(path: Path, reason: str) -> CheckpointError:
    return CheckpointError(f"{path}: {reason}")


def _open(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """The checked metadata and the stored tensors (no larger than the file), hash verified."""
    from safetensors import safe_open

    if not path.exists():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    if path.is_dir():
        raise _refuse(path, "is a directory, not a checkpoint file")
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()} if _META_KEY in header else {}
    except Exception as exc:  # noqa: BLE001 - safetensors raises assorted errors on bad bytes
        raise _refuse(path, f"not a kcpo-gym policy checkpoint (unreadable as safetensors: "
                            f"{exc})") from None
    if _META_KEY not in header:
        raise _refuse(path, "not a kcpo-gym policy checkpoint (a safetensors file without "
                            "kcpo-gym metadata)")
    try:
        meta = json.loads(header[_META_KEY])
    except json.JSONDecodeError as exc:
        raise _refuse(path, f"corrupt checkpoint metadata ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise _refuse(path, f"not a kcpo-gym policy checkpoint (format "
                            f"{meta.get('format') if isinstance(meta, dict) else meta!r})")
    version = meta.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise _refuse(path, f"format_version must be an integer, got {version!r}")
    if version > FORMAT_VERSION:
        raise _refuse(path, f"format_version {version} is newer than this kcpo-gym reads "
                            f"({FORMAT_VERSION}); upgrade kcpo-gym to load it")
    if version < FORMAT_VERSION:
        raise _refuse(path, f"format_version {version} is no longer read (its hash does not "
                            f"cover the metadata); this kcpo-gym reads format_version "
                            f"{FORMAT_VERSION}; retrain it")
    for key, kind in (("policy", str), ("env_id", str), ("horizon", int), ("config", dict),
                      ("weights_dtype", str), (_HASH_KEY, str)):
        if not isinstance(meta.get(key), kind) or (kind is int and isinstance(meta[key], bool)):
            raise _refuse(path, f"corrupt checkpoint metadata ({key!r} missing or not a "
                                f"{kind.__name__})")
    try:
        digest = checkpoint_sha256(meta, tensors)
    except (TypeError, ValueError) as exc:
        raise _refuse(path, f"corrupt checkpoint metadata ({exc})") from None
    if digest != meta[_HASH_KEY]:
        raise _refuse(path, "edited or corrupt checkpoint (its metadata and tensors do not "
                            "match its sha256)")
    return meta, tensors
