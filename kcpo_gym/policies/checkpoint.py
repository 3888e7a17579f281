"""Policy checkpoints: one safetensors file, weights plus JSON metadata.

Layout: the policy's ``state_dict`` weights, each stored in one of four encodings (chosen per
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

    {"format": "kcpo-gym-policy", "format_version": 2, "policy": "kcpo",
     "class": "kcpo_gym.policies.kcpo:KCPOPolicy", "env_id": "KCPO/Pendulum-v0", "horizon": 10,
     "config": {...}, "dataset_id": "pendulum/boxddp-T10-v0" | null, "seed": 0 | null,
     "weights_dtype": "float32" | "float16" | "int16" | "int24" | "mixed",
     "versions": {"kcpo_gym": "...", "torch": "...", ...},
     "sha256": "<hex>"}

``sha256`` (:func:`checkpoint_sha256`) covers the metadata and the tensors: the sha256 of
:func:`canonical_metadata` (every key but ``"sha256"``, as JSON with sorted keys, separators
``","``/``":"``, ASCII only, no NaN), a newline, then each stored tensor by sorted name as
``<name>|<dtype>|<shape>|`` and its bytes. An edited (metadata or tensors) or corrupt file is
refused. Format 1 (whose ``weights_sha256`` covered the tensors only) is not read.

Loading never executes code from the file (safetensors reads tensors only) and allocates
nothing the file's size does not bound before the weights are known to fit: it reads the
header, checks the metadata, reads the tensors (no larger than the file) and checks the hash,
builds the policy with its registered class's constructor (``cls(env_id, horizon=horizon,
**config)``) on torch's ``meta`` device, compares the set of weight names and every weight's
shape with the file's, and only then builds the real policy, decodes the weights into the
networks' dtype and loads them. (A policy's constructor must therefore run under
``torch.device("meta")``: no reading tensor values.) A file that is not a safetensors file, a
foreign safetensors file, another ``format_version``, a hash mismatch or weights that do not fit
the class raise :class:`CheckpointError` (a ``ValueError``) naming the file and the reason.
Files are written atomically (:func:`kcpo_gym.core.files.atomic_path`); the same weights and
metadata give the same bytes.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from kcpo_gym.policies.base import Policy
from kcpo_gym.policies.registry import policy_class
from kcpo_gym.policies.serialization import (
    ENCODINGS,
    FORMAT,
    FORMAT_VERSION,
    CheckpointError,
    _open,
    _refuse,
    canonical_metadata,
    checkpoint_sha256,
    decode,
    encode,
    read_metadata,
    save_policy,
    stored_value,
)

__all__ = ["ENCODINGS", "FORMAT", "FORMAT_VERSION", "CheckpointError", "canonical_metadata",
           "checkpoint_sha256", "decode", "encode", "load", "read_metadata", "save",
           "stored_value"]


def save(policy: Policy, path: str | os.PathLike[str],
         weights_dtype: str | Mapping[str, str] = "float32") -> Path:
    """Write ``policy`` to ``path`` (see the module docstring); returns the path.

    ``weights_dtype``: an encoding of :data:`ENCODINGS` for every weight, or a mapping from
    weight names to encodings (unnamed weights stay float32).
    """
    if not isinstance(policy, Policy):
        raise TypeError(f"policy must be a kcpo_gym.policies.Policy, got {type(policy).__name__}")
    return save_policy(policy, path, weights_dtype=weights_dtype)


def _build(path: Path, cls: type[Policy], meta: Mapping[str, Any], device: str | None) -> Policy:
    """``cls(env_id, horizon=horizon, **config)``, on ``device`` (``"meta"``: no storage)."""
    where = "" if device is None else f" on the {device} device"
    try:
        with torch.device(device) if device is not None else contextlib.nullcontext():
            return cls(meta["env_id"], horizon=meta["horizon"], **meta["config"])
    except (ValueError, TypeError, RuntimeError, NotImplementedError) as exc:
        raise _refuse(path, f"cannot rebuild {cls.__name__} from its metadata{where}: "
                            f"{exc}") from None


def load(path: str | os.PathLike[str]) -> Policy:
    """Rebuild the policy saved at ``path`` (float32 networks, whatever the stored dtype).

    The policy is first built on the meta device and its weights' names and shapes compared
    with the file's; only a file that fits gets real networks (see the module docstring)."""
    path = Path(os.fspath(path))
    meta, stored = _open(path)
    try:
        cls = policy_class(meta["policy"])
    except (ValueError, TypeError) as exc:
        raise _refuse(path, f"cannot rebuild policy {meta['policy']!r}: {exc}") from None
    try:
        tensors = decode(stored)
    except ValueError as exc:
        raise _refuse(path, f"corrupt checkpoint ({exc})") from None
    del stored
    skeleton = _build(path, cls, meta, "meta").state_dict()
    if set(skeleton) != set(tensors):
        missing, extra = sorted(set(skeleton) - set(tensors)), sorted(set(tensors) - set(skeleton))
        raise _refuse(path, f"the weights do not fit {cls.__name__} (missing {missing[:4]}, "
                            f"unexpected {extra[:4]})")
    for k, v in skeleton.items():
        if tuple(v.shape) != tuple(tensors[k].shape):
            raise _refuse(path, f"weight {k!r} has shape {list(tensors[k].shape)}, "
                                f"{cls.__name__} built from its metadata expects "
                                f"{list(v.shape)}")
    del skeleton
    policy = _build(path, cls, meta, None)
    own = policy.state_dict()
    try:
        policy.load_state_dict({k: tensors[k].to(v.dtype) for k, v in own.items()})
    except (KeyError, RuntimeError) as exc:  # a constructor that builds other weights for real
        raise _refuse(path, f"the weights do not fit {cls.__name__} ({exc})") from None
    policy.dataset_id = meta.get("dataset_id")
    policy.seed = meta.get("seed")
    policy.eval()
    return policy
