"""Input canonicalisation and broadcasting shared by :func:`box_lq` and :func:`box_ddp`.

Canonical internal layouts (all float64, on one device):

- matrices over time: ``[NB, TB, r, c]`` with ``NB ∈ {1, N}`` and ``TB ∈ {1, T}``;
- vectors over time: ``[NB, TB, r]``;
- per-problem matrices / vectors (``C_final``, ``c_final``, ``x0``): ``[NB, r, c]`` / ``[NB, r]``.

Nothing is expanded (copied) to ``N`` or ``T`` here; the solvers broadcast lazily.
"""

from __future__ import annotations

from numbers import Number
from typing import Any

import numpy as np
import torch
from torch import Tensor

# The project's one finite check (box_ddp calls it as ``_inputs.check_finite``).
from kcpo_gym.core.validation import check_finite

__all__ = [
    "batch_last", "batch_matrix", "batch_vector", "bound", "check_finite", "common_batch",
    "common_horizon", "numpy_f64", "result_dtype", "time_matrix", "time_vector", "to_tensor",
]

def to_tensor(name: str, value: Any, device: torch.device | None = None) -> Tensor:
    """Convert ``value`` (tensor, numpy array, number, nested sequence) to a real tensor.

    Raises TypeError for anything that is not real numeric data.
    """
    if isinstance(value, Tensor):
        t = value
    elif isinstance(value, (np.ndarray, np.generic, Number, list, tuple)) and not isinstance(
        value, bool
    ):
        try:
            t = torch.as_tensor(np.asarray(value))
        except (TypeError, ValueError, RuntimeError) as exc:
            raise TypeError(
                f"{name} must be a real tensor or array, got {type(value).__name__}"
            ) from exc
    else:
        raise TypeError(f"{name} must be a torch.Tensor (or array), got {type(value).__name__}")
    if t.dtype == torch.bool or t.is_complex() or not (t.is_floating_point() or _is_int(t)):
        raise TypeError(f"{name} must have a real floating dtype, got {t.dtype}")
    if device is not None and t.device != device:
        if isinstance(value, Tensor):
            raise ValueError(f"{name} is on {t.device}, expected {device} (the device of x0)")
        t = t.to(device)
    return t


def _is_int(t: Tensor) -> bool:
    return t.dtype in (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)


def result_dtype(*tensors: Tensor | None) -> torch.dtype:
    """float64 if any floating input is float64, else float32."""
    for t in tensors:
        if t is not None and t.dtype == torch.float64:
            return torch.float64
    return torch.float32


def time_matrix(name: str, t: Tensor, rows: int, cols: int) -> Tensor:
    """``[r,c]`` / ``[N,r,c]`` / ``[N,T,r,c]`` → ``[NB, TB, r, c]``."""
    if t.ndim not in (2, 3, 4):
        raise ValueError(
            f"{name} must have shape [{rows},{cols}], [N,{rows},{cols}] or [N,T,{rows},{cols}], "
            f"got {list(t.shape)}"
        )
    if tuple(t.shape[-2:]) != (rows, cols):
        raise ValueError(
            f"{name} must end in [{rows},{cols}] (state n={rows if rows != cols else rows}), "
            f"got {list(t.shape)}"
        )
    if t.ndim == 2:
        return t.reshape(1, 1, rows, cols)
    if t.ndim == 3:
        return t.unsqueeze(1)
    return t


def time_vector(name: str, t: Tensor, size: int) -> Tensor:
    """``[r]`` / ``[N,r]`` / ``[N,T,r]`` → ``[NB, TB, r]``."""
    if t.ndim not in (1, 2, 3) or t.shape[-1] != size:
        raise ValueError(
            f"{name} must have shape [{size}], [N,{size}] or [N,T,{size}], got {list(t.shape)}"
        )
    if t.ndim == 1:
        return t.reshape(1, 1, size)
    if t.ndim == 2:
        return t.unsqueeze(1)
    return t


def bound(name: str, t: Tensor, m: int) -> Tensor:
    """scalar / ``[m]`` / ``[N,m]`` / ``[N,T,m]`` → ``[NB, TB, m or 1]``."""
    if t.ndim == 0:
        return t.reshape(1, 1, 1)
    if t.ndim > 3 or t.shape[-1] not in (m, 1):
        raise ValueError(
            f"{name} must be a scalar or have shape [{m}], [N,{m}] or [N,T,{m}], "
            f"got {list(t.shape)}"
        )
    if t.ndim == 1:
        return t.reshape(1, 1, -1)
    if t.ndim == 2:
        return t.unsqueeze(1)
    return t


def batch_matrix(name: str, t: Tensor, rows: int, cols: int) -> Tensor:
    """``[r,c]`` / ``[N,r,c]`` → ``[NB, r, c]``."""
    if t.ndim not in (2, 3) or tuple(t.shape[-2:]) != (rows, cols):
        raise ValueError(
            f"{name} must have shape [{rows},{cols}] or [N,{rows},{cols}], got {list(t.shape)}"
        )
    return t.unsqueeze(0) if t.ndim == 2 else t


def batch_vector(name: str, t: Tensor, size: int) -> Tensor:
    """``[r]`` / ``[N,r]`` → ``[NB, r]``."""
    if t.ndim not in (1, 2) or t.shape[-1] != size:
        raise ValueError(f"{name} must have shape [{size}] or [N,{size}], got {list(t.shape)}")
    return t.unsqueeze(0) if t.ndim == 1 else t


def common_batch(named: dict[str, Tensor | None], x0_batch: int) -> int:
    """Broadcast batch size over the leading dim of canonical tensors (x0 first)."""
    N = x0_batch
    owner = "x0"
    for name, t in named.items():
        if t is None:
            continue
        b = t.shape[0]
        if b == 1:
            continue
        if N == 1:
            N, owner = b, name
        elif b != N:
            raise ValueError(f"{name} has batch size {b} but {owner} has batch size {N}")
    return N


def common_horizon(named: dict[str, tuple[Tensor | None, bool]], horizon: int | None) -> int:
    """Horizon T from the time dims of canonical tensors (dim 1) and ``horizon``."""
    if horizon is not None:
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)):
            raise TypeError(f"horizon must be an int, got {type(horizon).__name__}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        T = int(horizon)
        owner = "horizon"
    else:
        T = None
        owner = ""
    for name, (t, explicit) in named.items():
        if t is None or not explicit:
            continue
        s = t.shape[1]
        if T is None:
            T, owner = s, name
        elif s == T or s == 1:
            continue
        elif T == 1 and owner != "horizon":
            T, owner = s, name
        else:
            raise ValueError(f"{name} has horizon {s} but {owner} gives horizon {T}")
    if T is None:
        raise ValueError(
            "horizon: cannot infer the horizon T from the arguments (all are shared over time); "
            "pass horizon=T"
        )
    return T


def numpy_f64(t: Tensor) -> np.ndarray:
    """C-contiguous float64 numpy view (a copy only where needed) of ``t`` on the CPU."""
    t = t.detach()
    if t.dtype != torch.float64 or t.device.type != "cpu":
        t = t.to("cpu", torch.float64)
    return np.ascontiguousarray(t.numpy())


def batch_last(t: Tensor, N: int) -> np.ndarray:
    """``[NB, *rest]`` (``NB ∈ {1, N}``) → C-contiguous float64 ``[*rest, N]`` (the layout of the
    compiled batch-last sweeps)."""
    a = t.detach()
    if a.dtype != torch.float64 or a.device.type != "cpu":
        a = a.to("cpu", torch.float64)
    a = a.numpy()
    out = np.empty(a.shape[1:] + (N,))
    out[...] = a[0, ..., None] if a.shape[0] == 1 else a.transpose(tuple(range(1, a.ndim)) + (0,))
    return out
