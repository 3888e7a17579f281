"""Policy checkpoints: one safetensors file, weights plus JSON metadata.

Layout: the policy's ``state_dict`` tensors (float32, or float16 with ``weights_dtype=
"float16"``), and in the safetensors header's metadata one key, ``"kcpo_gym"``, holding a JSON
object::

    {"format": "kcpo-gym-policy", "format_version": 1, "policy": "kcpo",
     "class": "kcpo_gym.policies.kcpo:KCPOPolicy", "env_id": "KCPO/Pendulum-v0", "horizon": 10,
     "config": {...}, "dataset_id": "pendulum/boxddp-T10-v0" | null, "seed": 0 | null,
     "weights_dtype": "float32", "weights_sha256": "<hex>",
     "versions": {"kcpo_gym": "...", "torch": "..."}}

``weights_sha256`` is the sha256 of the tensors (names, dtypes, shapes and bytes, by sorted name),
so flipped bytes are caught. Loading reads tensors only (safetensors never executes code from a
file), rebuilds the policy with its registered class's constructor (``cls(env_id,
horizon=horizon, **config)``) and loads the weights. A file that is not a safetensors file, a
foreign safetensors file, a newer ``format_version``, a checksum mismatch or weights that do not
fit the class raise :class:`CheckpointError` (a ``ValueError``) naming the file. Files are written
atomically (:func:`kcpo_gym.core.files.atomic_path`); the same weights and metadata give the same
bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch

from kcpo_gym.core.files import atomic_path
from kcpo_gym.policies.base import Policy

__all__ = ["FORMAT", "FORMAT_VERSION", "CheckpointError", "load", "read_metadata", "save",
           "weights_sha256"]

FORMAT = "kcpo-gym-policy"
FORMAT_VERSION = 1
_META_KEY = "kcpo_gym"
_DTYPES = {"float32": torch.float32, "float16": torch.float16}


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


def save(policy: Policy, path: str | os.PathLike[str],
                    weights_dtype: str = "float32") -> Path:
    """Write ``policy`` to ``path`` (see the module docstring); returns the path."""
    from safetensors.torch import save_file

    if not isinstance(policy, Policy):
        raise TypeError(f"policy must be a kcpo_gym.policies.Policy, got {type(policy).__name__}")
    if weights_dtype not in _DTYPES:
        raise ValueError(f"weights_dtype must be one of {sorted(_DTYPES)}, got {weights_dtype!r}")
    dtype = _DTYPES[weights_dtype]
    tensors = {k: v.detach().to("cpu", dtype if v.is_floating_point() else v.dtype).contiguous()
               .clone() for k, v in policy.state_dict().items()}
    meta = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "policy": policy.name,
        "class": f"{type(policy).__module__}:{type(policy).__qualname__}",
        "env_id": policy.env_id, "horizon": policy.horizon, "config": policy.config,
        "dataset_id": policy.dataset_id, "seed": policy.seed, "weights_dtype": weights_dtype,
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
