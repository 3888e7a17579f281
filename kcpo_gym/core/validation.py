"""The one validator of control boxes, the box helpers, and the one finite-value check.

Every place that takes a box from a user (env kwargs and reset options, vector envs, the batched
rollout, the solvers, the expert, policies, the dataset schema and manifest) calls
:func:`check_box`; every place that takes arrays checks them with :func:`check_finite`. A box
rounded towards its inside in a lower precision (float32 observations and actions, a float32
network) is :func:`round_box_inward`; a box that must lie inside another (an episode's box in the
action space) is :func:`box_inside`.
"""

from __future__ import annotations

from collections.abc import Sequence
from numbers import Integral
from typing import Any

import numpy as np

__all__ = ["FLOAT32_MAX", "as_float_array", "box_inside", "check_box", "check_finite",
           "check_int", "round_box_inward", "split_pair"]

#: The largest finite float32: a box bound beyond it is refused (float32 would make it ±inf).
FLOAT32_MAX = float(np.finfo(np.float32).max)


def as_float_array(name: str, value: Any) -> np.ndarray:
    """``value`` (number, sequence, numpy array or torch tensor) as a float64 numpy array
    (detached, on the CPU). ``TypeError`` naming ``name`` for non-numeric data."""
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # a torch tensor (no torch import)
        if value.dtype.is_complex or str(value.dtype) == "torch.bool":
            raise TypeError(f"{name} must be real numeric data, got dtype {value.dtype}")
        value = value.detach().to("cpu").double().numpy()
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be numeric, got {value!r}")
    try:
        a = np.asarray(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be numeric, got {value!r}") from None
    if a.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be real numeric data, got {value!r} (dtype {a.dtype})")
    return a.astype(np.float64, copy=False)


def check_finite(name: str, value: Any) -> None:
    """``ValueError`` naming ``name`` if ``value`` (array-like or tensor) holds NaN or inf."""
    if hasattr(value, "detach") and hasattr(value, "cpu") and value.device.type == "cpu" \
            and str(value.dtype) in ("torch.float32", "torch.float64"):
        a = value.detach().numpy()  # a view: no copy, no conversion
    elif isinstance(value, np.ndarray) and value.dtype.kind == "f":
        a = value
    else:
        a = as_float_array(name, value)
    # Fast path: a sum is finite iff no term is NaN/inf, barring overflow of huge finite values
    # (then the elementwise test below decides).
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(a.sum(dtype=np.float64)):
            return
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))
        where = f" at index {bad[0].tolist()}" if a.ndim else ""
        raise ValueError(f"{name} must be finite, got NaN or inf{where}")


def check_int(name: str, value: Any, minimum: int | None = None) -> int:
    """``value`` as a Python int (numpy integers accepted, bools refused); ``TypeError`` for a
    non-integer, ``ValueError`` below ``minimum``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, Integral):
        raise TypeError(f"{name} must be an int, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def split_pair(value: Any, name: str = "u_bounds", where: str = "") -> tuple[Any, Any]:
    """A ``(lo, hi)`` pair given as one argument (``u_bounds=(lo, hi)``) -> ``(lo, hi)``."""
    prefix = f"{where}: " if where else ""
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)) \
            or len(value) != 2:
        raise ValueError(f"{prefix}{name} must be a pair (lo, hi), got {value!r}")
    return value[0], value[1]


def check_box(lo: Any, hi: Any, m: int, *, shape: tuple[int, ...] | None = None,
              name: str = "u_bounds", where: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Validate a control box and return it as float64 numpy arrays.

    Args:
        lo, hi: scalars, ``[m]`` or any leading batch shape ``[..., m]`` (numbers, sequences,
            numpy arrays or torch tensors; a trailing size 1 broadcasts to ``m``).
        m: the number of controls.
        shape: the leading shape to broadcast to (e.g. ``(B,)`` or ``(N, T)``); ``None`` keeps
            the broadcast of ``lo`` and ``hi`` with a trailing ``m`` (``[m]`` for scalars).
        name: the argument's name in error messages; ``where``: what it belongs to (an env id).

    Returns ``(lo, hi)`` of shape ``shape + (m,)`` (new arrays, safe to modify).

    Raises:
        TypeError: non-numeric data.
        ValueError: a wrong shape, NaN/inf, a bound that float32 cannot hold (``|b| >``
            :data:`FLOAT32_MAX`: the float32 action space and observations would be ±inf), or
            ``lo >= hi`` somewhere (the message names the argument and the first bad index).
    """
    prefix = f"{where}: " if where else ""
    out = []
    for side, v in (("lo", lo), ("hi", hi)):
        a = as_float_array(f"{prefix}{name} {side}", v)
        if a.ndim == 0:
            a = a.reshape(1)
        if a.shape[-1] not in (1, m):
            raise ValueError(f"{prefix}{name} {side} must be a scalar or end in length {m}, "
                             f"got shape {list(a.shape)}")
        out.append(a)
    try:
        lead = np.broadcast_shapes(out[0].shape[:-1], out[1].shape[:-1])
        if shape is not None:
            lead = np.broadcast_shapes(lead, tuple(shape))
            if lead != tuple(shape):
                raise ValueError
    except ValueError:
        want = "[m]" if shape is None else str(list(shape) + [m])
        raise ValueError(f"{prefix}{name}: shapes {list(out[0].shape)} and {list(out[1].shape)} "
                         f"do not broadcast to {want}") from None
    lo_a, hi_a = (np.array(np.broadcast_to(a, lead + (m,))) for a in out)
    for side, a in (("lo", lo_a), ("hi", hi_a)):
        if not np.isfinite(a).all():
            raise ValueError(f"{prefix}{name} {side} must be finite, got "
                             f"{_show(a)}")
        if (np.abs(a) > FLOAT32_MAX).any():  # an action space or observation of ±inf
            raise ValueError(f"{prefix}{name} {side} must be within float32's range "
                             f"(|bound| <= {FLOAT32_MAX:.6g}), got {_show(a)}")
    if not (lo_a < hi_a).all():
        i = tuple(np.argwhere(~(lo_a < hi_a))[0].tolist())
        at = f" at index {list(i)}" if lo_a.ndim > 1 else ""
        raise ValueError(f"{prefix}{name} needs lo < hi elementwise{at}, got lo="
                         f"{_show(lo_a[i[:-1]])}, hi={_show(hi_a[i[:-1]])}")
    return lo_a, hi_a


def _show(a: np.ndarray) -> str:
    return str(a.tolist()) if a.size <= 8 else f"an array of shape {list(a.shape)}"


def round_box_inward(lo: Any, hi: Any, dtype: Any = np.float32, *, name: str = "u_bounds",
                     where: str = "") -> tuple[np.ndarray, np.ndarray]:
    """The box ``[lo, hi]`` (float64, any matching shape) in ``dtype`` (a numpy float dtype),
    each bound rounded towards the inside: every ``dtype`` value of the result lies in the
    float64 box exactly, and ``lo < hi`` holds in the result.

    Raises:
        ValueError: naming ``name``, where the box holds no two ``dtype`` values (it is narrower
            than the resolution of ``dtype`` there, e.g. ``[1, 1 + 1e-9]`` in float32).
    """
    lo64, hi64 = np.broadcast_arrays(np.asarray(lo, np.float64), np.asarray(hi, np.float64))
    dt = np.dtype(dtype)
    lo_r, hi_r = lo64.astype(dt), hi64.astype(dt)
    lo_r = np.where(lo_r < lo64, np.nextafter(lo_r, dt.type(np.inf)), lo_r).astype(dt)
    hi_r = np.where(hi_r > hi64, np.nextafter(hi_r, dt.type(-np.inf)), hi_r).astype(dt)
    if not (lo_r < hi_r).all():
        i = tuple(np.argwhere(~(lo_r < hi_r))[0].tolist())
        at = f" at index {list(i)}" if lo64.ndim else ""
        prefix = f"{where}: " if where else ""
        raise ValueError(f"{prefix}{name}: the box{at} holds no two {dt.name} values (lo="
                         f"{float(lo64[i])!r}, hi={float(hi64[i])!r} collapse once rounded to "
                         f"{dt.name}); widen it")
    return lo_r, hi_r


def box_inside(lo: np.ndarray, hi: np.ndarray, outer_lo: np.ndarray, outer_hi: np.ndarray, *,
               name: str = "u_bounds", where: str = "", outer: str = "the action space",
               rtol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """A validated box ``lo, hi [..., m]`` checked to lie inside ``[outer_lo, outer_hi]``
    (broadcast against it), returned clamped onto it (new arrays).

    Round-off is tolerated: a bound may lie outside by ``rtol·max(1, |outer bound|)`` (a box read
    back from a float32 observation). ``ValueError`` naming ``name`` and ``outer`` otherwise.
    """
    slack_lo = rtol * np.maximum(1.0, np.abs(outer_lo))
    slack_hi = rtol * np.maximum(1.0, np.abs(outer_hi))
    lo_c, hi_c = np.maximum(lo, outer_lo), np.minimum(hi, outer_hi)
    if (lo < outer_lo - slack_lo).any() or (hi > outer_hi + slack_hi).any() \
            or not (lo_c < hi_c).all():
        prefix = f"{where}: " if where else ""
        raise ValueError(f"{prefix}{name} lo={_show(np.asarray(lo))}, hi={_show(np.asarray(hi))} "
                         f"must lie inside {outer} [{_show(np.asarray(outer_lo))}, "
                         f"{_show(np.asarray(outer_hi))}]")
    return lo_c, hi_c
