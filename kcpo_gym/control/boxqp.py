"""Exact batched box-constrained QP with an implicit-differentiation backward.

Solves, for each of ``N`` independent problems,

    min_u  ½ uᵀ H u + qᵀ u      s.t.  lo ≤ u ≤ hi,

with ``H`` symmetric positive definite.  Shapes: ``H [N, M, M]``, ``q, lo, hi [N, M]``; float64
(callers convert).

Algorithm
---------
1. One batched Cholesky ``H = L Lᵀ`` and the unconstrained solution ``u₀ = −H⁻¹q``.  Elements
   whose ``u₀`` lies inside the box are done.
2. Primal-dual active set (PDAS, Hintermüller–Ito–Kunisch 2002) on the others, warm-started
   from the clipped ``u₀``: fix the active controls at their bounds, solve exactly for the free
   ones, take the multipliers ``λ = −(H u + q)`` and update the sets (a free control that leaves
   the box becomes active; an active control stays while its multiplier has the right sign,
   ``λ ≥ 0`` at the upper bound, ``λ ≤ 0`` at the lower bound, else it is released).  An element
   is finished when its sets do not change; it then satisfies the KKT conditions.  All sets
   are iterated together, finished ones dropping out (at most ``PDAS_MAX_ITER`` sweeps).  Each
   fixed-set solve is small: if every element has at most ``k ≤ max(8, M/2)`` active controls,
   the Schur complement on the active set reusing ``L``,
   ``u = u₀ − H⁻¹E_A (E_Aᵀ H⁻¹ E_A)⁻¹ (u₀ − b)_A`` with multipliers ``λ_A = ν`` (a ``k×k``
   factorisation); otherwise one masked Cholesky of the free block.
3. Verification on all elements with the true gradient ``g = H u + q``.  Elements that fail
   (PDAS cycling, seen on strongly coupled, heavily saturated problems, or round-off) are
   polished with a full masked Cholesky solve and, if still failing, solved by projected Newton
   with an Armijo search along the projection arc (Bertsekas 1982), which converges globally and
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

- :class:`BoxQPFunction` (``box_qp``): for an output cotangent ``ū``, ``d_F = −H_FF⁻¹ ū_F``,
  ``d_A = 0``; ``∂/∂q = d``, ``∂/∂H = ½(d uᵀ + u dᵀ)`` (``H`` is used as a symmetric matrix) and
  ``∂/∂bound = (ū + H d)_A`` for the bound each active control sits on.
- :class:`ImplicitCorrection` (used by ``box_lq``): a zero-valued term whose backward applies
  ``−H_FF⁻¹`` to the cotangent, so that ``u = u_sub + correction(∇J(u_sub; θ))`` carries the
  same derivative for any parameters ``θ`` that ``∇J`` is written in.

The solve ``H_FF⁻¹ v`` in the backward reuses ``L`` through the same Schur complement (a masked
Cholesky for elements with more than ``_KCAP`` active controls).  Elements with
``converged == False`` receive **zero** gradient (detached); callers count them.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["solve_box_qp", "BoxQPFunction", "box_qp", "ImplicitCorrection"]

PDAS_MAX_ITER = 12
PN_MAX_ITER = 200
_TOL_U = 1e-10  # snapping / set-update tolerance on controls, relative to 1 + max|bound|
_TOL_G = 1e-10  # multiplier sign tolerance, relative to the gradient scale
_TOL_KKT = 1e-9  # accepted scaled KKT residual, relative to 1 + max|bound|


def _bmv(H: Tensor, u: Tensor) -> Tensor:
    return torch.bmm(H, u.unsqueeze(-1)).squeeze(-1)


def _chol_solve(L: Tensor, R: Tensor) -> Tensor:
    """``(L Lᵀ)⁻¹ R`` for ``R [K, M, r]`` by two triangular solves."""
    Y = torch.linalg.solve_triangular(L, R, upper=False)
    return torch.linalg.solve_triangular(L.mT, Y, upper=True)


def _kkt_residual(H: Tensor, q: Tensor, lo: Tensor, hi: Tensor, u: Tensor, g: Tensor | None = None):
    if g is None:
        g = _bmv(H, u) + q
    dg = H.diagonal(0, -2, -1)
    r = u - torch.minimum(torch.maximum(u - g / dg, lo), hi)
    return r.abs().amax(-1)


def _bound_scale(lo: Tensor, hi: Tensor) -> Tensor:
    return 1.0 + torch.maximum(lo.abs().amax(-1), hi.abs().amax(-1))


def _first_k(mask: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Indices of the (up to) ``k`` True entries of each row first, and a validity mask."""
    order = torch.argsort(mask.to(torch.int8), dim=-1, descending=True, stable=True)[:, :k]
    valid = torch.gather(mask, 1, order)
    return order, valid


def _schur_rhs(L: Tensor, r: Tensor, act: Tensor, k: int) -> Tensor:
    """``w`` with ``w_A = 0`` and ``(H w)_F = r_F`` (``r [K, M]``), via ``L`` and a ``k×k`` solve.

    ``w = z − H⁻¹E_A (E_Aᵀ H⁻¹ E_A)⁻¹ z_A`` with ``z = H⁻¹ r̃`` (``r̃ = r`` on ``F``, 0 on ``A``);
    needs ``|A| ≤ k``.  One pair of triangular solves with ``k + 1`` right-hand sides; padding
    slots get an identity row/column and a zero right-hand side.
    """
    K, M = act.shape
    free = (~act).to(r.dtype)
    idx, valid = _first_k(act, k)
    vf = valid.to(r.dtype)
    R = torch.cat([(r * free).unsqueeze(-1), r.new_zeros(K, M, k)], -1)
    R[:, :, 1:].scatter_(1, idx.unsqueeze(1), vf.unsqueeze(1))
    Z = _chol_solve(L, R)  # [H⁻¹ r̃ | H⁻¹ E_A]
    PA = Z[:, :, 1:]
    PAA = torch.gather(PA, 1, idx.unsqueeze(-1).expand(K, k, k))
    PAA = torch.where(valid.unsqueeze(-1) & valid.unsqueeze(-2), PAA, _eye(k, PAA))
    zA = (torch.gather(Z[:, :, 0], 1, idx) * vf).unsqueeze(-1)
    nu = torch.cholesky_solve(zA, torch.linalg.cholesky_ex(PAA)[0])
    return (Z[:, :, 0] - torch.bmm(PA, nu).squeeze(-1)) * free


_KCAP = 8  # largest active set handled by the Schur-complement path


def _schur_solve(L: Tensor, u0: Tensor, b: Tensor, act: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """``u = argmin ½uᵀHu + qᵀu`` s.t. ``u_A = b_A`` via the ``k×k`` Schur complement on ``A``.

    ``u = u₀ − H⁻¹E_A ν`` with ``(E_AᵀH⁻¹E_A) ν = (u₀ − b)_A``; the multipliers are
    ``λ = −(H u + q) = E_A ν``.  Needs ``|A| ≤ k`` for every element.  Returns ``(u, λ)``.
    Padding slots (elements with fewer than ``k`` active controls) get an identity row and
    column and a zero right-hand side, so their ``ν`` is exactly 0.
    """
    K, M = act.shape
    idx, valid = _first_k(act, k)
    vf = valid.to(u0.dtype)
    E = u0.new_zeros(K, M, k).scatter_(1, idx.unsqueeze(1), vf.unsqueeze(1))
    PA = _chol_solve(L, E)  # H⁻¹ E_A, [K, M, k]
    PAA = torch.gather(PA, 1, idx.unsqueeze(-1).expand(K, k, k))
    PAA = torch.where(valid.unsqueeze(-1) & valid.unsqueeze(-2), PAA, _eye(k, PAA))
    r = (torch.gather(u0 - b, 1, idx) * vf).unsqueeze(-1)
    nu = torch.cholesky_solve(r, torch.linalg.cholesky_ex(PAA)[0])  # [K, k, 1]
    u = torch.where(act, b, u0 - torch.bmm(PA, nu).squeeze(-1))
    lam = u0.new_zeros(K, M).scatter_(1, idx, nu.squeeze(-1))  # idx is a permutation slice
    return u, lam


def _eye(k: int, like: Tensor) -> Tensor:
    return torch.eye(k, dtype=like.dtype, device=like.device)


def _kcap(M: int) -> int:
    """Largest active set solved through the Schur complement (beyond it: masked Cholesky)."""
    return max(_KCAP, M // 2)


def _masked_solve(H: Tensor, q: Tensor, b: Tensor, act: Tensor) -> Tensor:
    """Minimiser of ½uᵀHu + qᵀu with ``u_A = b_A``, by one Cholesky of ``H`` masked to the free set.

    ``M = H_FF ⊕ I_A`` and ``M u = (−(q + H b_A)_F ; b_A)`` give ``u_A = b_A`` directly.
    """
    af = act.to(H.dtype)
    ff = 1.0 - af
    Mm = H * (ff.unsqueeze(-1) * ff.unsqueeze(-2))
    Mm.diagonal(0, -2, -1).add_(af)
    bA = b * af
    rhs = torch.where(act, b, -(q + _bmv(H, bA)))
    return _chol_solve(torch.linalg.cholesky_ex(Mm)[0], rhs.unsqueeze(-1)).squeeze(-1)


def _projected_newton(H: Tensor, q: Tensor, lo: Tensor, hi: Tensor, u: Tensor, max_iter: int):
    """Projected Newton with an Armijo arc search (Bertsekas 1982). Returns u."""
    K = H.shape[0]
    su = _bound_scale(lo, hi)
    alphas = 0.5 ** torch.arange(40, dtype=H.dtype, device=H.device)
    rows = torch.arange(K, device=H.device)
    u = torch.minimum(torch.maximum(u, lo), hi)
    for _ in range(max_iter):
        g = _bmv(H, u) + q
        res = _kkt_residual(H, q, lo, hi, u, g)
        done = res <= _TOL_KKT * su
        if bool(done.all()):
            break
        eps = torch.clamp(res, max=1e-3).unsqueeze(-1)
        binding = ((u <= lo + eps) & (g > 0)) | ((u >= hi - eps) & (g < 0))
        # Newton step on the free set, diagonally scaled gradient step on the ε-binding set
        # (the projection then puts those controls exactly on their bound).
        d = _masked_solve(H, g, torch.zeros_like(u), binding)
        d = torch.where(binding, -g / H.diagonal(0, -2, -1), d)
        cand = torch.minimum(
            torch.maximum(u.unsqueeze(1) + alphas.view(1, -1, 1) * d.unsqueeze(1), lo.unsqueeze(1)),
            hi.unsqueeze(1),
        )
        step = cand - u.unsqueeze(1)
        Hs = torch.einsum("kij,ksj->ksi", H, step)
        dJ = (step * (g.unsqueeze(1) + 0.5 * Hs)).sum(-1)  # exact change of the objective
        lin = (step * g.unsqueeze(1)).sum(-1)
        ok = dJ <= 1e-4 * lin
        first = torch.where(ok.any(1), ok.to(torch.int8).argmax(1), torch.full_like(rows, 39))
        unew = cand[rows, first]
        u = torch.where(done.unsqueeze(-1), u, unew)
    return u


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
        ``converged [N]``; ``kkt_residual [N]``; ``L [N, M, M]`` the Cholesky factor of ``H``.

    Raises:
        torch.linalg.LinAlgError: if some ``H`` is not positive definite (callers translate).
    """
    # Upper factor (cheaper in LAPACK's column-major layout); L = Uᵀ is a view.
    U, info = torch.linalg.cholesky_ex(H, upper=True)
    if bool((info != 0).any()):
        bad = torch.nonzero(info != 0).flatten()[:5].tolist()
        raise torch.linalg.LinAlgError(f"Hessian not positive definite for batch elements {bad}")
    L = U.mT
    u0 = -_chol_solve(L, q.unsqueeze(-1)).squeeze(-1)
    u = u0
    scale = 1.0 + float(torch.maximum(lo.abs().amax(), hi.abs().amax()))  # batch bound scale
    tol = _TOL_U * scale
    # Active-set state: +1 at the upper bound, −1 at the lower bound, 0 free.
    st = (u0 > hi).to(torch.int8) - (u0 < lo).to(torch.int8)
    pend = torch.nonzero(st.any(-1)).flatten()
    if pend.numel():
        # Only the unfinished elements are carried (shrunk after every sweep, one index op for
        # all vectors); H and q are indexed only for the (rare) masked-Cholesky solves.
        V = torch.stack([u0, lo, hi, lo - tol, hi + tol, H.diagonal(0, -2, -1)], 1)[pend]
        Ls, st = L[pend], st[pend]
        u = u0.clone()
        kcap = _kcap(H.shape[-1])
        for _ in range(PDAS_MAX_ITER):
            u0s, los, his, lo_t, hi_t, dH = V.unbind(1)
            act = st != 0
            b_ = torch.where(st < 0, los, his)
            kA = int(act.sum(-1).max())
            if kA <= kcap:
                us, lam = _schur_solve(Ls, u0s, b_, act, kA)
            else:
                Hp, qp = H[pend], q[pend]
                us = _masked_solve(Hp, qp, b_, act)
                lam = -(_bmv(Hp, us) + qp)
            # PDAS update with c = 1/Hᵢᵢ: the predicted point u + λ/Hᵢᵢ decides the set (an
            # active control with a multiplier of the wrong sign is released, a free control
            # outside the box becomes active).
            p = us + lam / dH
            new = (p > hi_t).to(torch.int8) - (p < lo_t).to(torch.int8)
            unstable = (new != st).any(-1)
            u.index_copy_(0, pend, us)
            keep = torch.nonzero(unstable).flatten()
            if keep.numel() == 0:
                break
            st = new
            if keep.numel() < unstable.numel():  # carry on with the unfinished elements only
                pend, st, V, Ls = pend[keep], st[keep], V[keep], Ls[keep]
    u, at_lower, at_upper = _snap(u, lo, hi, tol)
    kkt = _kkt_residual(H, q, lo, hi, u)
    tol_kkt = _TOL_KKT * scale
    ok = kkt <= tol_kkt
    if not bool(ok.all()):
        bad = torch.nonzero(~ok).flatten()
        Hb, qb, lb, hb = H[bad], q[bad], lo[bad], hi[bad]
        ub = u[bad]
        # Polish with a full masked solve on the current set, then projected Newton if needed.
        act_b = at_lower[bad] | at_upper[bad]
        up = _masked_solve(Hb, qb, torch.where(at_lower[bad], lb, hb), act_b)
        up = torch.minimum(torch.maximum(up, lb), hb)
        if not bool((_kkt_residual(Hb, qb, lb, hb, up) <= tol_kkt).all()):
            up = _projected_newton(
                Hb, qb, lb, hb, torch.where(torch.isfinite(up), up, ub), PN_MAX_ITER
            )
        up, al, au = _snap(up, lb, hb, tol)
        u[bad], at_lower[bad], at_upper[bad] = up, al, au
        kkt[bad] = _kkt_residual(Hb, qb, lb, hb, up)
        finite = torch.isfinite(kkt)
        if not bool(finite.all()):
            # Never hand back NaN: box midpoint, flagged unconverged.
            u = torch.where(finite.unsqueeze(-1), u, 0.5 * (lo + hi))
            kkt = torch.where(finite, kkt, torch.full_like(kkt, float("inf")))
        ok = kkt <= tol_kkt
    return u, at_lower, at_upper, ok, kkt, L


def _snap(u: Tensor, lo: Tensor, hi: Tensor, tol: float) -> tuple[Tensor, Tensor, Tensor]:
    """Tie rule: clip, then controls within ``tol`` of a bound are put on it and marked active."""
    u = torch.clamp(u, lo, hi)
    at_lower = u <= lo + tol
    at_upper = (u >= hi - tol) & ~at_lower
    return torch.where(at_lower, lo, torch.where(at_upper, hi, u)), at_lower, at_upper


def _free_solve_backward(H: Tensor, L: Tensor, rhs: Tensor, act: Tensor) -> Tensor:
    """``d`` with ``d_A = 0`` and ``H_FF d_F = rhs_F`` for each element.

    Schur complement on the active set reusing ``L``, all elements in one batch with ``k`` the
    largest active set (the usual case: few actives); if some element has more than
    ``max(_KCAP, M/2)`` active controls, the others are split into ``|A| ≤ 4`` and the rest (so a
    few elements with many active controls do not make the whole batch solve with many
    right-hand sides) and those elements use a masked Cholesky of their free block.
    """
    nA = act.sum(-1)
    kmax = int(nA.max())
    kcap = _kcap(act.shape[-1])
    if kmax == 0:
        return _chol_solve(L, rhs.unsqueeze(-1)).squeeze(-1)
    if kmax <= kcap:
        return _schur_rhs(L, rhs, act, kmax)
    d = torch.zeros_like(rhs)
    small = nA <= 4
    big = nA > kcap
    mid = ~small & ~big
    for grp in (small, mid):
        idx = torch.nonzero(grp).flatten()
        if idx.numel():
            k = int(nA[idx].max())
            Lg, rg, ag = L[idx], rhs[idx], act[idx]
            d[idx] = (
                _schur_rhs(Lg, rg, ag, k)
                if k > 0
                else _chol_solve(Lg, rg.unsqueeze(-1)).squeeze(-1)
            )
    iR = torch.nonzero(big).flatten()
    d[iR] = _masked_solve(H[iR], -rhs[iR], torch.zeros_like(rhs[iR]), act[iR])
    return d * (~act).to(d.dtype)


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
        d = -_free_solve_backward(H, L, gu, act)
        gq = d if ctx.needs_input_grad[1] else None
        gH = None
        if ctx.needs_input_grad[0]:
            gH = 0.5 * (d.unsqueeze(-1) * u.unsqueeze(-2) + u.unsqueeze(-1) * d.unsqueeze(-2))
        w = gu + _bmv(H, d)
        glo = w * at_lo.to(w.dtype) if ctx.needs_input_grad[2] else None
        ghi = w * at_hi.to(w.dtype) if ctx.needs_input_grad[3] else None
        return gH, gq, glo, ghi


def box_qp(H: Tensor, q: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Differentiable exact box QP (float64 tensors, shapes as in :func:`solve_box_qp`).

    Returns ``(u [N,M], active [N,M] bool, converged [N] bool, kkt_residual [N])``.
    """
    u, at_lo, at_hi, conv, kkt = BoxQPFunction.apply(H, q, lo, hi)
    return u, at_lo | at_hi, conv, kkt


class ImplicitCorrection(torch.autograd.Function):
    """Zero-valued term carrying the implicit derivative of a box-QP solution.

    For ``u* = argmin_{lo≤u≤hi} J(u; θ)`` with active set ``A`` fixed, the surrogate
    ``u = u_sub + ImplicitCorrection(∇J(u_sub; θ), …)`` with ``u_sub = where(A, bound(θ), u*)`` has
    the value ``u*`` and the derivative of the implicit function theorem:
    ``du_F = −H_FF⁻¹ (H_FA du_A + ∂_θ ∇_F J)``, ``du_A = d bound``.  The forward returns zeros; the
    backward maps ``ū`` to ``−M ū`` with ``M = H_FF⁻¹`` on the free set and 0 on the active set.
    Elements with ``converged == False`` get zero.

    ``forward(g [N,M], H [N,M,M], L [N,M,M] (Cholesky of H), active [N,M] bool, converged [N])``.
    """

    @staticmethod
    def forward(ctx, g, H, L, active, conv):  # type: ignore[override]
        ctx.save_for_backward(H, L, active, conv)
        return torch.zeros_like(g)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gu):  # type: ignore[override]
        H, L, active, conv = ctx.saved_tensors
        gu = gu * conv.to(gu.dtype).unsqueeze(-1)
        return -_free_solve_backward(H, L, gu, active), None, None, None, None
