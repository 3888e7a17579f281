"""Exact batched box-constrained QP: the solver under ``box_lq`` and ``box_ddp`` (internal).

Solves, for each of ``N`` independent problems,

    min_u  ½ uᵀ H u + qᵀ u      s.t.  lo ≤ u ≤ hi,

with ``H`` symmetric positive definite.  Shapes: ``H [N, M, M]``, ``q, lo, hi [N, M]``; float64
(callers validate and convert: nothing here checks its inputs).  The per-element work runs in
compiled kernels (:mod:`kcpo_gym.control._qp_kernels`, numba): one compiled loop over the batch
per stage, no Python loop over the batch.  Tensors on another device are solved on the CPU and
moved back.  :func:`small_box_qp` is the per-step QP of Box-DDP (closed form for ``M ≤ 2``).

Algorithm (per element)
-----------------------
1. Cholesky ``H = L Lᵀ`` and the unconstrained solution ``u₀ = −H⁻¹q``.  If ``u₀`` lies inside
   the box the element is done.
2. Primal-dual active set (PDAS, Hintermüller–Ito–Kunisch 2002) warm-started from the clipped
   ``u₀``: fix the active controls at their bounds, solve exactly for the free ones, take the
   multipliers ``λ = −(H u + q)`` and update the sets (the predicted point ``u + λ/Hᵢᵢ`` more
   than ``1e-10·sᵢ`` outside the box makes a control active at that bound, otherwise it is
   free).  The element is finished when its sets do not change.  At most ``PDAS_MAX_ITER``
   sweeps.  Each fixed-set solve is exact: with ``k ≤ 8`` active controls the Schur complement
   ``u = u₀ − H⁻¹E_A (E_Aᵀ H⁻¹ E_A)⁻¹ (u₀ − b)_A`` (columns of ``H⁻¹`` from ``L``, each computed
   once per element), otherwise a Cholesky of the free block ``H_FF``.
3. Verification with the true gradient ``g = H u + q``.  An element that fails (PDAS cycling,
   seen on strongly coupled, heavily saturated problems, or round-off) is polished with one
   free-block solve on its current set and, if still failing, solved by projected Newton with an
   Armijo search along the projection arc (Bertsekas 1982), which converges globally and
   identifies the active set finitely.

Scales and convergence (``converged``)
--------------------------------------
Every tolerance is the element's own, per control: ``sᵢ = 1 + max(|loᵢ|, |hiᵢ|)``.  The KKT
residual is dimensionless,

    kkt_residual = maxᵢ |uᵢ − clip(uᵢ − gᵢ/Hᵢᵢ, loᵢ, hiᵢ)| / sᵢ,      g = H u + q,

zero exactly at the optimum, and an element is converged iff ``kkt_residual ≤ 1e-9``.  Nothing
is taken over the batch, so an element's answer does not depend on the other elements.

Tie rule
--------
After convergence a control within ``1e-10·sᵢ`` of a bound is snapped exactly onto it and
treated as **active**, whatever its multiplier (so a control exactly at a bound with zero
multiplier is active).  Its derivative is the one-sided derivative in which that control stays
at its bound: its gradient flows to the bound.

The backward of ``box_lq`` solves ``H_FF d_F = r_F``, ``d_A = 0`` with :func:`free_solve`: the
factor ``L`` for the whole batch, then for an element with active controls the Schur complement
on its active set with the columns of ``H⁻¹`` that the forward computed (up to 8 active
controls), else a Cholesky of its ``H_FF``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from kcpo_gym.control import _qp_kernels
from kcpo_gym.control._inputs import numpy_f64

__all__ = ["small_box_qp", "solve_box_qp", "solve_factored", "free_solve"]

PDAS_MAX_ITER = 12
PN_MAX_ITER = 200
_TOL_U = 1e-10  # snapping / set-update tolerance on control i, relative to s_i
_TOL_KKT = 1e-9  # accepted KKT residual (dimensionless: each term divided by s_i)


def _projected_newton(
    H: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, u: np.ndarray, tol_kkt: float
) -> np.ndarray:
    """Projected-Newton fallback on the elements given (numpy ``[K, M, M]``, ``[K, M]``)."""
    u = np.ascontiguousarray(u)
    _qp_kernels.projected_newton_kernel(H, q, lo, hi, u, tol_kkt, PN_MAX_ITER)
    return u


def _cholesky(H: Tensor) -> Tensor:
    """Lower Cholesky factor ``L [N, M, M]`` (row-major) of ``H``; LinAlgError if not PD."""
    # LAPACK's factor is column-major, so the transpose of the upper one is a row-major L.
    U, info = torch.linalg.cholesky_ex(H.detach().to("cpu", torch.float64), upper=True)
    info = info.numpy()
    if info.any():
        bad = np.flatnonzero(info)[:5].tolist()
        raise torch.linalg.LinAlgError(f"Hessian not positive definite for batch elements {bad}")
    return U.mT


def solve_factored(
    L: np.ndarray,
    q: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    perm: np.ndarray | None = None,
    batch_last: bool = False,
    keep_columns: bool = False,
) -> tuple[np.ndarray, ...]:
    """Solve the batched box QP with ``H`` given by a lower Cholesky factor (numpy, float64).

    ``H[perm][:, perm] = L_e L_eᵀ`` (``perm=None``: the identity), with ``L [N, M, M]`` or, if
    ``batch_last``, ``[M, M, N]``.  ``q, lo, hi [N, M]`` and the results are in the natural
    order.  Returns ``(u, at_lower, at_upper, converged, kkt_residual, columns)``, the first five
    as in :func:`solve_box_qp`; ``columns`` (for :func:`free_solve`; None unless
    ``keep_columns``) is ``(Z [N, 8, M], count [N])``: the columns of ``H⁻¹`` on each element's
    active set (factor order) when it has at most 8 active controls (``count[e] = -1``: none).
    """
    N, M = q.shape
    perm = np.arange(M) if perm is None else perm
    tol, tol_kkt = _TOL_U, _TOL_KKT
    u = np.empty((N, M))
    at_lo = np.empty((N, M), np.bool_)
    at_hi = np.empty((N, M), np.bool_)
    kkt = np.empty(N)
    rows = N if keep_columns else 0
    Z = np.empty((rows, _qp_kernels._SCHUR_MAX, M))
    count = np.empty(rows, np.int64)
    _qp_kernels.pdas_kernel(L, batch_last, perm, q, lo, hi, tol, tol_kkt, PDAS_MAX_ITER, u, at_lo,
                            at_hi, kkt, Z, count)
    bad = np.flatnonzero(~(kkt <= tol_kkt))
    if bad.size:  # projected-Newton fallback, in the factor's order
        Lb = np.ascontiguousarray(L[:, :, bad].transpose(2, 0, 1) if batch_last else L[bad])
        Hb = np.empty((bad.size, M, M))
        _qp_kernels.gram_kernel(Lb, Hb)
        qb, lb, hb = q[bad][:, perm], lo[bad][:, perm], hi[bad][:, perm]
        ub = u[bad][:, perm]
        ub = np.where(np.isfinite(ub), ub, 0.5 * (lb + hb))
        ub = _projected_newton(Hb, qb, lb, hb, ub, tol_kkt)
        sb, kb = np.empty((bad.size, M), np.int8), np.empty(bad.size)
        _qp_kernels.finish_kernel(Hb, qb, lb, hb, ub, sb, kb, tol)
        finite = np.isfinite(kb)
        # Never hand back NaN: box midpoint, flagged unconverged.
        ub = np.where(finite[:, None], ub, 0.5 * (lb + hb))
        kb = np.where(finite, kb, np.inf)
        inv = np.argsort(perm)
        u[bad], at_lo[bad], at_hi[bad] = ub[:, inv], (sb < 0)[:, inv], (sb > 0)[:, inv]
        kkt[bad] = kb
        if keep_columns:
            count[bad] = -1  # the fallback's active set: the backward factors its free block
    return u, at_lo, at_hi, kkt <= tol_kkt, kkt, (Z, count) if keep_columns else None


def solve_box_qp(
    H: Tensor, q: Tensor, lo: Tensor, hi: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Solve the batched box QP exactly (no autograd).

    Args:
        H: ``[N, M, M]`` symmetric positive definite (float64).
        q, lo, hi: ``[N, M]``; ``lo < hi``.

    Returns:
        ``(u, at_lower, at_upper, converged, kkt_residual, L)``: ``u [N, M]``; bool masks ``[N, M]``
        of the controls at their lower/upper bound (the active set, tie rule applied);
        ``converged [N]``; ``kkt_residual [N]``; ``L [N, M, M]`` the lower Cholesky factor of
        ``H``.

    Raises:
        torch.linalg.LinAlgError: if some ``H`` is not positive definite (callers translate).
    """
    L = _cholesky(H)
    out = solve_factored(numpy_f64(L), numpy_f64(q), numpy_f64(lo), numpy_f64(hi))[:5]
    return (*(torch.from_numpy(a).to(H.device) for a in out), L.to(H.device))


def free_solve(L: np.ndarray, perm: np.ndarray, rhs: np.ndarray, active: np.ndarray,
               columns: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """``d`` with ``d_A = 0`` and ``H_FF d_F = rhs_F`` for every element (numpy, float64).

    ``L [M, M, N]`` the batch-last lower factors of ``H[perm][:, perm]`` (as from
    :func:`kcpo_gym.control._condense.factored_qp`); ``rhs [m, T, N]`` batch-last in the natural
    order (``M = T·m``, control ``a`` at time ``t`` at ``[a, t, e]``); ``active [N, M]`` bool,
    natural order; ``columns`` from :func:`solve_factored` (``keep_columns=True``).
    Returns ``d [m, T, N]``.
    """
    out = np.empty(rhs.shape)
    _qp_kernels.free_solve_kernel(L, perm, rhs, active, columns[0], columns[1], out)
    return out


def small_box_qp(Quu: Tensor, Qu: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Exact ``min ½δᵀQuuδ + Quᵀδ, lo ≤ δ ≤ hi`` for ``Quu [K, m, m]``, ``Qu, lo, hi [K, m]``
    (float64 torch tensors, ``Quu`` symmetric positive definite, ``lo < hi``).

    Returns ``(δ [K, m], Kinv [K, m, m])``: ``Kinv`` is ``Q_uu,FF⁻¹`` on the free set, zero
    elsewhere (so that the feedback gain of Box-DDP is ``−Kinv Q_ux``).  Closed form for
    ``m ≤ 2`` (for ``m = 2`` the best feasible of the nine candidate active sets), the batched
    box-QP solver (:func:`solve_box_qp`) otherwise.
    """
    K, m = Qu.shape
    if m == 1:
        a = Quu[:, 0, 0]
        g = Qu[:, 0]
        d0 = -g / a
        free = (d0 > lo[:, 0]) & (d0 < hi[:, 0])
        d = torch.minimum(torch.maximum(d0, lo[:, 0]), hi[:, 0])
        return d.unsqueeze(-1), (free.to(a.dtype) / a).view(K, 1, 1)
    if m == 2:
        a, b, dd = Quu[:, 0, 0], 0.5 * (Quu[:, 0, 1] + Quu[:, 1, 0]), Quu[:, 1, 1]
        g0, g1 = Qu[:, 0], Qu[:, 1]
        l0, l1, h0, h1 = lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]
        det = a * dd - b * b
        # Candidates: [free, free], [free, l1], [free, h1], [l0, free], [h0, free], 4 corners.
        c0 = torch.stack(
            [(b * g1 - dd * g0) / det, -(g0 + b * l1) / a, -(g0 + b * h1) / a, l0, h0, l0, l0,
             h0, h0],
            1,
        )
        c1 = torch.stack(
            [(b * g0 - a * g1) / det, l1, h1, -(g1 + b * l0) / dd, -(g1 + b * h0) / dd, l1, h1,
             l1, h1],
            1,
        )
        tol0 = 1e-12 * (1.0 + h0.abs() + l0.abs()).unsqueeze(1)
        tol1 = 1e-12 * (1.0 + h1.abs() + l1.abs()).unsqueeze(1)
        feas = (
            (c0 >= l0.unsqueeze(1) - tol0)
            & (c0 <= h0.unsqueeze(1) + tol0)
            & (c1 >= l1.unsqueeze(1) - tol1)
            & (c1 <= h1.unsqueeze(1) + tol1)
        )
        J = (
            0.5
            * (a.unsqueeze(1) * c0 * c0 + 2 * b.unsqueeze(1) * c0 * c1 + dd.unsqueeze(1) * c1 * c1)
            + g0.unsqueeze(1) * c0
            + g1.unsqueeze(1) * c1
        )
        J = torch.where(feas, J, torch.full_like(J, float("inf")))
        best = J.argmin(1, keepdim=True)
        d = torch.stack([c0.gather(1, best).squeeze(1), c1.gather(1, best).squeeze(1)], 1)
        d = torch.minimum(torch.maximum(d, lo), hi)
        best = best.squeeze(1)
        both = (best == 0).to(a.dtype) / det
        only0 = ((best == 1) | (best == 2)).to(a.dtype) / a
        only1 = ((best == 3) | (best == 4)).to(a.dtype) / dd
        Kinv = torch.stack(
            [
                torch.stack([both * dd + only0, -both * b], -1),
                torch.stack([-both * b, both * a + only1], -1),
            ],
            -2,
        )
        return d, Kinv
    d, at_lo, at_hi, _, _, _ = solve_box_qp(Quu, Qu, lo, hi)
    free = ~(at_lo | at_hi)
    ff = free.unsqueeze(-1) & free.unsqueeze(-2)
    Mm = Quu * ff.to(Quu.dtype)
    Mm.diagonal(0, -2, -1).add_((~free).to(Quu.dtype))
    Kinv = torch.linalg.inv(Mm) * ff.to(Quu.dtype)
    return d, Kinv
