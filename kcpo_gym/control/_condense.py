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
:func:`rollout_states` gives the states of a control sequence.

:class:`Trajectory` holds the batched torch linear maps ``U ↦ G U`` (:meth:`Trajectory.response`),
its adjoint ``v ↦ Gᵀ v`` (:meth:`Trajectory.adj`) and the costate recursion
(:meth:`Trajectory.costates`) that the backward of ``box_lq`` uses.  For time-invariant ``A, B``
the maps are Toeplitz/Hankel products with ``P_j = A^j B`` (computed by doubling, no Python loop
over T); otherwise T-step recursions.

Shapes (``NB ∈ {1, N}``, ``TB ∈ {1, T}`` broadcast): ``x0 [N, n]``; ``A [NB, TB, n, n]``;
``B [NB, TB, n, m]``; ``f [NB, TB, n]`` or None; ``C [NB, TB, n+m, n+m]`` (symmetric);
``c [NB, TB, n+m]``; ``Cf [NB, n, n]``; ``cf [NB, n]``; controls ``U [N, T, m]``.
"""

from __future__ import annotations

import threading
from functools import lru_cache
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from kcpo_gym.control import _qp_kernels
from kcpo_gym.control._inputs import batch_last


def _at(X: Tensor, t: int) -> Tensor:
    """Time ``t`` of a ``[NB, TB, ...]`` tensor that may be shared over time (``TB == 1``)."""
    return X[:, 0] if X.shape[1] == 1 else X[:, t]


@lru_cache(maxsize=64)
def _roll_index(T: int, m: int, device: torch.device) -> Tensor:
    """Index ``[(T+1)·T·m]`` into ``[U_flat | 0]``: position ``(t, j, b)`` takes ``u_{t-1-j}[b]``
    (the zero slot ``T·m`` where ``j ≥ t``), so that row ``t`` times ``[P_0; …; P_{T-1}]`` is
    ``x_t − x̄_t`` and the state map is one gather and one matmul."""
    t = torch.arange(T + 1).view(T + 1, 1, 1)
    j = torch.arange(T).view(1, T, 1)
    b = torch.arange(m).view(1, 1, m)
    idx = torch.where(j < t, (t - 1 - j) * m + b, torch.full_like(t - j + b, T * m))
    return idx.reshape(-1).to(device)


@lru_cache(maxsize=64)
def _shift_adj(T: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """0/1 ``[T·T, T]``: sums ``Π[j, k]`` over ``k = s + j`` into ``s``."""
    j = torch.arange(T).view(T, 1, 1)
    k = torch.arange(T).view(1, T, 1)
    s = torch.arange(T).view(1, 1, T)
    return (k == s + j).to(dtype).reshape(T * T, T).to(device)


class Trajectory:
    """The control-to-state map ``U ↦ G U`` of one batch of linear systems and its adjoint.

    Batched torch operations (the backward of ``box_lq`` uses them).

    Attributes:
        P: ``[N, T, n, m]`` with ``P_j = A^j B`` (time-invariant ``A, B`` only, else None).
        rows: list of ``[N, n, (t+1) m]`` rows of ``G`` (time-varying ``A`` or ``B`` only).
    """

    def __init__(self, A: Tensor, B: Tensor, N: int, T: int):
        self.N, self.n, self.m, self.T = N, A.shape[-1], B.shape[-1], T
        self.A, self.B = A, B
        self.invariant = A.shape[1] == 1 and B.shape[1] == 1
        if self.invariant:
            self._init_invariant()
        else:
            self._init_general()

    # -- time-invariant A, B --------------------------------------------------------------
    def _init_invariant(self) -> None:
        N, n, m, T = self.N, self.n, self.m, self.T
        A = self.A[:, 0].expand(N, n, n)
        # Powers applied to B by doubling: blocks[:, :, (j, b)] = (A^j B)[:, b].
        blocks = self.B[:, 0].expand(N, n, m)
        Ak = A
        count = 1
        while count < T:
            blocks = torch.cat([blocks, torch.bmm(Ak, blocks[..., : (T - count) * m])], -1)
            count *= 2
            if count < T:
                Ak = torch.bmm(Ak, Ak)
        pw = blocks.view(N, n, T, m)
        self.P = pw.permute(0, 2, 1, 3)  # [N, T, n, m]
        self.rows = None
        # Layouts for the Toeplitz (response) and Hankel (adj) products.
        self._Pt = self.P.transpose(-1, -2).reshape(N, T * m, n)  # rows (j, b): P_jᵀ
        self._Pbj = pw.permute(0, 3, 2, 1).reshape(N, m * T, n)  # rows (b, j)
        self._ridx = _roll_index(T, m, A.device)
        self._Sa = _shift_adj(T, A.dtype, A.device)

    # -- time-varying A or B --------------------------------------------------------------
    def _init_general(self) -> None:
        N, n, m, T = self.N, self.n, self.m, self.T
        rows: list[Tensor] = []
        G = None
        for t in range(T):
            At = _at(self.A, t).expand(N, n, n)
            Bt = _at(self.B, t).expand(N, n, m)
            G = Bt if G is None else torch.cat([torch.bmm(At, G), Bt], -1)
            rows.append(G)  # rows[t]: the row of x_{t+1}, width (t+1) m
        self.rows = rows
        self.P = None

    def response(self, U: Tensor) -> Tensor:
        """``G U`` as ``[N, T+1, n]`` (row 0 zero) for ``U [N, T, m]``."""
        N, n, m, T = self.N, self.n, self.m, self.T
        if self.invariant:
            Upad = torch.cat([U.reshape(N, T * m), U.new_zeros(N, 1)], 1)
            Ug = torch.gather(Upad, 1, self._ridx.expand(N, -1)).view(N, T + 1, T * m)
            return torch.bmm(Ug, self._Pt)  # Σ_j P_j u_{t-1-j}
        dxs = [
            torch.bmm(self.rows[t], U[:, : t + 1].reshape(N, (t + 1) * m, 1)).squeeze(-1)
            for t in range(T)
        ]
        return torch.cat([U.new_zeros(N, 1, n), torch.stack(dxs, 1)], 1)

    def adj(self, v: Tensor) -> Tensor:
        """``y_s = Σ_{k>s} G[k, s]ᵀ v_k`` → ``[N, T, m]``; ``v [N, T, n]``, ``v[:, k-1] = v_k``."""
        N, n, m, T = self.N, self.n, self.m, self.T
        if self.invariant:
            Pi = torch.bmm(self._Pbj, v.transpose(1, 2))  # [(b, j), k] = (P_jᵀ v_k)[b]
            y = Pi.reshape(N * m, T * T) @ self._Sa  # Σ_j P_jᵀ v_{s+1+j}
            return y.view(N, m, T).transpose(1, 2)
        # Costate recursion λ_t = v_t + A_tᵀ λ_{t+1}; y_s = B_sᵀ λ_{s+1}.
        ys: list[Tensor] = [v[:, 0, :m]] * T
        lam = v[:, T - 1]
        for s in range(T - 1, -1, -1):
            ys[s] = torch.bmm(
                _at(self.B, s).expand(N, n, m).transpose(-1, -2), lam.unsqueeze(-1)
            ).squeeze(-1)
            if s > 0:
                lam = v[:, s - 1] + torch.bmm(
                    _at(self.A, s).expand(N, n, n).transpose(-1, -2), lam.unsqueeze(-1)
                ).squeeze(-1)
        return torch.stack(ys, 1)

    def costates(self, v: Tensor) -> Tensor:
        """Costates ``λ_T = v_T``, ``λ_t = v_t + A_tᵀ λ_{t+1}``: ``v, λ [N, T+1, n, r]``."""
        N, n, T = self.N, self.n, self.T
        lam = v[:, T]
        out = [lam] * (T + 1)
        for t in range(T - 1, -1, -1):
            lam = torch.baddbmm(v[:, t], _at(self.A, t).expand(N, n, n).transpose(-1, -2), lam)
            out[t] = lam
        return torch.stack(out, 1)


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
    batch-last, in a per-thread work array that the next call overwrites; ``q`` is in the natural
    order.  Computed by the compiled Riccati sweep :func:`kcpo_gym.control._qp_kernels.
    riccati_factor`, vectorised over the batch, ``O(T n² (n+m) + T² n m²)`` per element.

    Raises:
        torch.linalg.LinAlgError: the Hessian of some element is not positive definite.
    """
    n, N = p.x0.shape
    m = p.B.shape[2]
    L = _scratch("L_batch_last", (T * m, T * m, N))
    q = np.empty((T * m, N))
    ok = np.empty(N, np.bool_)
    _qp_kernels.riccati_factor(*p, L, q, ok)
    if not ok.all():
        bad = np.flatnonzero(~ok)[:5].tolist()
        raise torch.linalg.LinAlgError(f"Hessian not positive definite for batch elements {bad}")
    return L, np.ascontiguousarray(q.T)


_WORK = threading.local()


def _scratch(name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A per-thread float64 work array, reused across calls of the same shape.

    Large temporaries allocated and freed on every call make glibc map and unmap their pages
    each time; the page faults cost more than the kernels that fill them (measured: 0.7 ms per
    call at T=20, N=100, M=40).
    """
    buf = getattr(_WORK, name, None)
    if buf is None or buf.shape != shape:
        buf = np.empty(shape)
        setattr(_WORK, name, buf)
    return buf


def rollout_states(p: BatchLastLQ, U: np.ndarray) -> np.ndarray:
    """States ``x [N, T+1, n]`` of controls ``U [N, T, m]`` (numpy, compiled, no autograd)."""
    n, N = p.x0.shape
    x = np.empty((n, U.shape[1] + 1, N))
    _qp_kernels.rollout(p.x0, p.AT, p.B, p.f, np.ascontiguousarray(U.transpose(2, 1, 0)), x)
    return np.ascontiguousarray(x.transpose(2, 1, 0))
