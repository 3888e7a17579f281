"""Exact batched box-constrained QP with an implicit-differentiation backward.

Solves, for each of ``N`` independent problems,

    min_u  ½ uᵀ H u + qᵀ u      s.t.  lo ≤ u ≤ hi,

with ``H`` symmetric positive definite.  Shapes: ``H [N, M, M]``, ``q, lo, hi [N, M]``; float64
(callers convert).  The per-element work runs in compiled kernels
(:mod:`kcpo_gym.control._qp_kernels`, numba): one compiled loop over the batch per stage, no
Python loop over the batch.  Tensors on another device are solved on the CPU and moved back.

Algorithm (per element)
-----------------------
1. Cholesky ``H = L Lᵀ`` and the unconstrained solution ``u₀ = −H⁻¹q``.  If ``u₀`` lies inside
   the box the element is done.
2. Primal-dual active set (PDAS, Hintermüller–Ito–Kunisch 2002) warm-started from the clipped
   ``u₀``: fix the active controls at their bounds, solve exactly for the free ones, take the
   multipliers ``λ = −(H u + q)`` and update the sets (the predicted point ``u + λ/Hᵢᵢ`` outside
   the box makes a control active at that bound, inside releases it).  The element is finished
   when its sets do not change; it then satisfies the KKT conditions.  At most
   ``PDAS_MAX_ITER`` sweeps.  Each fixed-set solve is exact: with ``k ≤ 8`` active controls the
   Schur complement ``u = u₀ − H⁻¹E_A (E_Aᵀ H⁻¹ E_A)⁻¹ (u₀ − b)_A`` (columns of ``H⁻¹`` from
   ``L``, each computed once per element), otherwise a Cholesky of the free block ``H_FF``.
3. Verification with the true gradient ``g = H u + q``.  An element that fails (PDAS cycling,
   seen on strongly coupled, heavily saturated problems, or round-off) is polished with one
   free-block solve on its current set and, if still failing, solved by projected Newton with an
   Armijo search along the projection arc (Bertsekas 1982), which converges globally and
   identifies the active set finitely.

Convergence criterion (``converged``): the scaled KKT residual
``r = max_i |uᵢ − clip(uᵢ − gᵢ/Hᵢᵢ, loᵢ, hiᵢ)|`` satisfies ``r ≤ 1e-9·s`` with
``s = 1 + max(|lo|, |hi|)`` over the batch.  ``r`` is returned per element (``kkt_residual``).

Tie rule
--------
After convergence a control that lies at a bound (within ``1e-10·s``) is snapped
exactly onto it and treated as **active**, whatever its multiplier (so a control exactly at a bound
with zero multiplier is active).  Its derivative is the one-sided derivative in which that control
stays at its bound: its gradient flows to the bound, not to ``H``/``q``.

Implicit differentiation (active set fixed)
-------------------------------------------
With free set ``F`` and active set ``A``: ``u_A = bound``, ``H_FF u_F = −(q_F + H_FA u_A)``.
For an output cotangent ``ū``, ``d_F = −H_FF⁻¹ ū_F``, ``d_A = 0``; ``∂/∂q = d``,
``∂/∂H = ½(d uᵀ + u dᵀ)`` (``H`` is used as a symmetric matrix) and ``∂/∂bound = (ū + H d)_A``
for the bound each active control sits on.  ``H_FF⁻¹ v`` (:func:`free_solve`) uses ``L``
(no active control), the Schur complement through ``L`` (up to 3) or a Cholesky of ``H_FF``.
Elements with ``converged == False`` receive **zero** gradient (detached); callers count them.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from kcpo_gym.control import _qp_kernels as K
from kcpo_gym.control._inputs import numpy_f64

__all__ = ["solve_box_qp", "solve_factored", "cholesky", "free_solve", "BoxQPFunction", "box_qp"]

PDAS_MAX_ITER = 12
PN_MAX_ITER = 200
_TOL_U = 1e-10  # snapping / set-update tolerance on controls, relative to 1 + max|bound|
_TOL_KKT = 1e-9  # accepted scaled KKT residual, relative to 1 + max|bound|


def _projected_newton(
    H: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, u: np.ndarray, tol_kkt: float
) -> np.ndarray:
    """Projected-Newton fallback on the elements given (numpy ``[K, M, M]``, ``[K, M]``)."""
    u = np.ascontiguousarray(u)
    K.projected_newton(H, q, lo, hi, u, tol_kkt, PN_MAX_ITER)
    return u


def cholesky(H: Tensor) -> Tensor:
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
    keep_factor: bool = False,
) -> tuple[np.ndarray, ...]:
    """Solve the batched box QP with ``H`` given by a lower Cholesky factor (numpy, float64).

    ``H[perm][:, perm] = L_e L_eᵀ`` (``perm=None``: the identity), with ``L [N, M, M]`` or, if
    ``batch_last``, ``[M, M, N]``.  ``q, lo, hi [N, M]`` and the results are in the natural
    order.  Returns ``(u, at_lower, at_upper, converged, kkt_residual, L_elements)`` as in
    :func:`solve_box_qp`, ``L_elements [N, M, M]`` the per-element factor if ``keep_factor``
    (else None).
    """
    N, M = q.shape
    perm = np.arange(M) if perm is None else perm
    scale = 1.0 + max(float(np.abs(lo).max(initial=0.0)), float(np.abs(hi).max(initial=0.0)))
    tol, tol_kkt = _TOL_U * scale, _TOL_KKT * scale
    u = np.empty((N, M))
    at_lo = np.empty((N, M), np.bool_)
    at_hi = np.empty((N, M), np.bool_)
    kkt = np.empty(N)
    Lk = np.empty((N if keep_factor and batch_last else 0, M, M))
    K.pdas(L, batch_last, perm, q, lo, hi, tol, tol_kkt, PDAS_MAX_ITER, Lk, u, at_lo, at_hi, kkt)
    bad = np.flatnonzero(~(kkt <= tol_kkt))
    if bad.size:  # projected-Newton fallback, in the factor's order
        Lb = np.ascontiguousarray(L[:, :, bad].transpose(2, 0, 1) if batch_last else L[bad])
        Hb = np.empty((bad.size, M, M))
        K.gram(Lb, Hb)
        qb, lb, hb = q[bad][:, perm], lo[bad][:, perm], hi[bad][:, perm]
        ub = u[bad][:, perm]
        ub = np.where(np.isfinite(ub), ub, 0.5 * (lb + hb))
        ub = _projected_newton(Hb, qb, lb, hb, ub, tol_kkt)
        sb, kb = np.empty((bad.size, M), np.int8), np.empty(bad.size)
        K.finish(Hb, qb, lb, hb, ub, sb, kb, tol)
        finite = np.isfinite(kb)
        # Never hand back NaN: box midpoint, flagged unconverged.
        ub = np.where(finite[:, None], ub, 0.5 * (lb + hb))
        kb = np.where(finite, kb, np.inf)
        inv = np.argsort(perm)
        u[bad], at_lo[bad], at_hi[bad] = ub[:, inv], (sb < 0)[:, inv], (sb > 0)[:, inv]
        kkt[bad] = kb
    kept = (Lk if batch_last else L) if keep_factor else None
    return u, at_lo, at_hi, kkt <= tol_kkt, kkt, kept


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
    L = cholesky(H)
    out = solve_factored(numpy_f64(L), numpy_f64(q), numpy_f64(lo), numpy_f64(hi))[:5]
    return (*(torch.from_numpy(a).to(H.device) for a in out), L.to(H.device))


def free_solve(L: Tensor, rhs: Tensor, act: Tensor, perm: np.ndarray | None = None) -> Tensor:
    """``d [N, M]`` with ``d_A = 0`` and ``H_FF d_F = rhs_F`` (``act [N, M]`` bool; ``L`` the
    lower factor of ``H[perm][:, perm]``, as in :func:`solve_factored`)."""
    r, a = numpy_f64(rhs), act.detach().cpu().numpy()
    if perm is not None:
        r, a = r[:, perm], a[:, perm]
    out = np.empty(r.shape)
    K.free_solve(numpy_f64(L), np.ascontiguousarray(r), np.ascontiguousarray(a), out)
    if perm is not None:
        out = out[:, np.argsort(perm)]
    return torch.from_numpy(np.ascontiguousarray(out)).to(rhs.device)


class BoxQPFunction(torch.autograd.Function):
    """``u = argmin_{lo≤u≤hi} ½uᵀHu + qᵀu`` with the implicit-differentiation backward.

    ``forward(H [N,M,M], q [N,M], lo [N,M], hi [N,M])`` (float64) returns
    ``(u, at_lower, at_upper, converged, kkt_residual)``; only ``u`` is differentiable.
    """

    @staticmethod
    def forward(ctx, H, q, lo, hi):  # type: ignore[override]
        u, at_lo, at_hi, conv, kkt, L = solve_box_qp(H, q, lo, hi)
        ctx.save_for_backward(H, u, at_lo, at_hi, conv, L)
        ctx.mark_non_differentiable(at_lo, at_hi, conv, kkt)
        return u, at_lo, at_hi, conv, kkt

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gu, _g1, _g2, _g3, _g4):  # type: ignore[override]
        H, u, at_lo, at_hi, conv, L = ctx.saved_tensors
        if gu is None:
            return None, None, None, None
        act = at_lo | at_hi
        gu = gu * conv.to(gu.dtype).unsqueeze(-1)
        d = -free_solve(L, gu, act)
        gq = d if ctx.needs_input_grad[1] else None
        gH = None
        if ctx.needs_input_grad[0]:
            gH = 0.5 * (d.unsqueeze(-1) * u.unsqueeze(-2) + u.unsqueeze(-1) * d.unsqueeze(-2))
        w = gu + torch.bmm(H, d.unsqueeze(-1)).squeeze(-1)
        glo = w * at_lo.to(w.dtype) if ctx.needs_input_grad[2] else None
        ghi = w * at_hi.to(w.dtype) if ctx.needs_input_grad[3] else None
        return gH, gq, glo, ghi


def box_qp(H: Tensor, q: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Differentiable exact box QP (float64 tensors, shapes as in :func:`solve_box_qp`).

    Returns ``(u [N,M], active [N,M] bool, converged [N] bool, kkt_residual [N])``.
    """
    u, at_lo, at_hi, conv, kkt = BoxQPFunction.apply(H, q, lo, hi)
    return u, at_lo | at_hi, conv, kkt

