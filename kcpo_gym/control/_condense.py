"""Linear-dynamics operators and the condensed box QP of the box-LQ problem.

Problem (per batch element)::

    x₀ given,  x_{t+1} = A_t x_t + B_t u_t + f_t  (t < T),
    J = Σ_{t<T} ½ τ_tᵀ C_t τ_t + c_tᵀ τ_t + ½ x_Tᵀ C_f x_T + c_fᵀ x_T,   τ_t = (x_t, u_t).

With the free response ``x̄`` (``u ≡ 0``) and the control-to-state blocks
``G[t, s] = A_{t-1}⋯A_{s+1} B_s`` (``t > s``), ``x = x̄ + G U`` and
``J(U) = ½ Uᵀ H U + qᵀ U + const``.

:func:`factored_qp` gives the lower Cholesky factor ``L`` of ``H`` in the time-reversed order
``π = riccati_order(T, m)`` (``H[π][:, π] = L Lᵀ``) and ``q = ∇J(0)``, per element by one
compiled Riccati sweep (``C_t = [[Q_t, S_tᵀ], [S_t, R_t]]``, ``P_T = C_f``)::

    Q_uu = R_t + B_tᵀ P B_t,  Q_ux = S_t + B_tᵀ P A_t,  Λ_t = chol(Q_uu),  K̃_t = Λ_t⁻¹ Q_ux,
    P ← Q_t + A_tᵀ P A_t − K̃_tᵀ K̃_t,

the pivot of ``u_t`` being ``Λ_t`` and its column below ``(K̃_t G[t, s])ᵀ`` (``s < t``):
``O(T n² (n+m) + T² n m²)`` per element, never the ``O(T³ n² m)`` of forming ``Gᵀ Q G``.
:func:`rollout_states` gives the states of a control sequence.  Both run on
:class:`BatchLastLQ`, the problem data in the batch-last layout of the compiled sweeps, which the
compiled backward of ``box_lq`` reuses.

Shapes (``NB ∈ {1, N}``, ``TB ∈ {1, T}`` broadcast): ``x0 [N, n]``; ``A [NB, TB, n, n]``;
``B [NB, TB, n, m]``; ``f [NB, TB, n]`` or None; ``C [NB, TB, n+m, n+m]`` (symmetric);
``c [NB, TB, n+m]``; ``Cf [NB, n, n]``; ``cf [NB, n]``.
"""

from __future__ import annotations

import sys
import threading
from functools import lru_cache
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from kcpo_gym.control import _qp_kernels
from kcpo_gym.control._inputs import batch_last


@lru_cache(maxsize=64)
def riccati_order(T: int, m: int) -> np.ndarray:
    """The order ``π`` of the factor of :func:`factored_qp`: ``π[(T−1−t)·m + a] = t·m + a``
    (time reversed, the order in which the Riccati recursion eliminates the controls)."""
    return np.arange(T * m).reshape(T, m)[::-1].reshape(-1).copy()


class BatchLastLQ(NamedTuple):
    """The box-LQ data in the batch-last float64 layout of the compiled sweeps (``[..., N]``;
    ``AT`` the transposes of ``A``; ``f`` zeros when absent)."""

    x0: np.ndarray
    A: np.ndarray
    AT: np.ndarray
    B: np.ndarray
    f: np.ndarray
    C: np.ndarray
    c: np.ndarray
    Cf: np.ndarray
    cf: np.ndarray


def batch_last_lq(
    x0: Tensor,
    A: Tensor,
    B: Tensor,
    f: Tensor | None,
    C: Tensor,
    c: Tensor,
    Cf: Tensor,
    cf: Tensor,
) -> BatchLastLQ:
    """Canonical broadcast tensors (module docstring; ``C``, ``Cf`` symmetric) →
    :class:`BatchLastLQ`."""
    N, n = x0.shape
    fz = f if f is not None else x0.new_zeros(1, 1, n)
    ts = (x0, A, A.transpose(-1, -2), B, fz, C, c, Cf, cf)
    return BatchLastLQ(*(batch_last(t, N) for t in ts))


def factored_qp(p: BatchLastLQ, T: int) -> tuple[np.ndarray, np.ndarray]:
    """Factor of the condensed Hessian and ``q = ∇J(0)`` (numpy, float64, no autograd).

    Returns ``(L [Tm, Tm, N], q [N, Tm])``: ``L[..., e]`` is the lower Cholesky factor of the
    Hessian of element ``e`` in the order ``π = riccati_order(T, m)`` (``H[π][:, π] = L Lᵀ``),
    batch-last, in a pooled work array (:func:`_pooled`: reused by a later call only once nothing
    refers to it any more; a pending backward keeps its own); ``q`` is in the natural order.
    Computed by the compiled Riccati sweep :func:`kcpo_gym.control._qp_kernels.
    riccati_factor_kernel`, vectorised over the batch, ``O(T n² (n+m) + T² n m²)`` per element.

    Raises:
        torch.linalg.LinAlgError: the Hessian of some element is not positive definite.
    """
    n, N = p.x0.shape
    m = p.B.shape[2]
    L = _pooled((T * m, T * m, N))
    q = np.empty((T * m, N))
    ok = np.empty(N, np.bool_)
    _qp_kernels.riccati_factor_kernel(*p, L, q, ok)
    if not ok.all():
        bad = np.flatnonzero(~ok)[:5].tolist()
        raise torch.linalg.LinAlgError(f"Hessian not positive definite for batch elements {bad}")
    return L, np.ascontiguousarray(q.T)


_POOL = threading.local()
_POOL_SIZE = 4


def _pooled(shape: tuple[int, ...]) -> np.ndarray:
    """A per-thread float64 work array of ``shape``, reused across calls once nothing else refers
    to it (the caller may keep it, e.g. for a backward pass; then a later call gets another).

    Large temporaries allocated and freed on every call make glibc map and unmap their pages
    each time; the page faults cost more than the kernels that fill them (measured: 0.7 ms per
    call at T=20, N=100, M=40).  At most ``_POOL_SIZE`` arrays are pooled per thread.
    """
    pool = getattr(_POOL, "arrays", None)
    if pool is None:
        pool = _POOL.arrays = []
    for buf in pool:
        # References: the pool list, ``buf`` and getrefcount's argument; more means in use
        # (held by a caller, or by a view of it).
        if buf.shape == shape and sys.getrefcount(buf) == 3:
            return buf
    buf = np.empty(shape)
    pool.append(buf)
    if len(pool) > _POOL_SIZE:
        pool.pop(0)
    return buf


def rollout_states(p: BatchLastLQ, U: np.ndarray) -> np.ndarray:
    """States ``x [n, T+1, N]`` (``x_t[k]`` of element ``e`` at ``[k, t, e]``) of the controls
    ``U [m, T, N]`` (batch-last; numpy, compiled, no autograd)."""
    n, N = p.x0.shape
    x = np.empty((n, U.shape[1] + 1, N))
    _qp_kernels.rollout_kernel(p.x0, p.AT, p.B, p.f, U, x)
    return x
