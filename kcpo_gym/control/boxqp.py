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
   is finished when its sets do not change; it then satisfies the KKT conditions.  Only
   unfinished elements are processed.
   Each fixed-set solve is a *small* dense solve: with ``k = min(|active|, |free|)``, either the
   Schur complement on the active set
   (``u = u₀ − H⁻¹E_A (E_Aᵀ H⁻¹ E_A)⁻¹ (u₀ − b)_A``, reusing ``L``)
   or the free block ``H_FF`` itself, so an iteration costs a ``k×k`` factorisation, not ``M×M``.
3. Verification on all elements with the true gradient ``g = H u + q``.  Elements that fail (PDAS
   cycling, which is possible on non-M-matrices, or round-off) are polished with a full masked
   Cholesky solve and, if still failing, solved by projected Newton with an Armijo search along the
   projection arc (Bertsekas 1982), which converges globally and identifies the active set finitely.

Convergence criterion (``converged``): the scaled KKT residual
``r = max_i |uᵢ − clip(uᵢ − gᵢ/Hᵢᵢ, loᵢ, hiᵢ)|`` satisfies ``r ≤ 1e-9·(1 + max|lo|, |hi|)``.
``r`` is returned per element (``kkt_residual``).

Tie rule
--------
After convergence a control that lies at a bound (within ``1e-10·(1 + max|lo|, |hi|)``) is snapped
exactly onto it and treated as **active**, whatever its multiplier (so a control exactly at a bound
with zero multiplier is active).  Its derivative is the one-sided derivative in which that control
stays at its bound: its gradient flows to the bound, not to ``H``/``q``.

Backward (implicit differentiation, active set fixed)
------------------------------------------------------
With free set ``F`` and active set ``A``: ``u_A = bound``, ``H_FF u_F = −(q_F + H_FA u_A)``.  For an
output cotangent ``ū``: ``d_F = −H_FF⁻¹ ū_F``, ``d_A = 0``; ``∂/∂q = d``,
``∂/∂H = ½(d uᵀ + u dᵀ)`` (symmetrised: ``H`` is used as a symmetric matrix) and
``∂/∂bound = (ū + H d)_A`` for the bound each active control sits on.  Elements with
``converged == False`` receive **zero** gradient (detached); callers count them.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["solve_box_qp", "BoxQPFunction", "box_qp"]

PDAS_MAX_ITER = 30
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


def _schur_active(L: Tensor, Z: Tensor, act: Tensor, k: int) -> Tensor:
    """Given ``Z = H⁻¹ r`` (``[K, M, c]``), return ``W = Z − H⁻¹E_A (E_Aᵀ H⁻¹ E_A)⁻¹ Z_A``.

    ``W_A = 0`` and ``(H W)_F = r_F``; uses only ``L`` and a ``k×k`` factorisation (``k ≥ |A|``).
    """
    K, M = act.shape
    idx, valid = _first_k(act, k)
    vf = valid.to(L.dtype)
    E = torch.zeros(K, M, k, dtype=L.dtype, device=L.device)
    E.scatter_(1, idx.unsqueeze(1), vf.unsqueeze(1))
    PA = _chol_solve(L, E)  # [K, M, k] = H⁻¹ E_A
    PAA = torch.gather(PA, 1, idx.unsqueeze(-1).expand(K, k, k))
    PAA = PAA * (vf.unsqueeze(-1) * vf.unsqueeze(-2))
    PAA.diagonal(0, -2, -1).add_(1.0 - vf)
    ZA = torch.gather(Z, 1, idx.unsqueeze(-1).expand(K, k, Z.shape[-1])) * vf.unsqueeze(-1)
    LA, _ = torch.linalg.cholesky_ex(PAA)
    nu = torch.cholesky_solve(ZA, LA)
    W = Z - torch.bmm(PA, nu)
    return W * (~act).to(W.dtype).unsqueeze(-1)


def _solve_free_block(H: Tensor, R: Tensor, act: Tensor, k: int) -> Tensor:
    """``W`` with ``W_A = 0``, ``H_FF W_F = R_F`` via the gathered ``k×k`` block (``k ≥ |F|``)."""
    K, M = act.shape
    free = ~act
    idx, valid = _first_k(free, k)
    vf = valid.to(H.dtype)
    Hr = torch.gather(H, 1, idx.unsqueeze(-1).expand(K, k, M))
    HFF = torch.gather(Hr, 2, idx.unsqueeze(1).expand(K, k, k))
    HFF = HFF * (vf.unsqueeze(-1) * vf.unsqueeze(-2))
    HFF.diagonal(0, -2, -1).add_(1.0 - vf)
    RF = torch.gather(R, 1, idx.unsqueeze(-1).expand(K, k, R.shape[-1])) * vf.unsqueeze(-1)
    LF, _ = torch.linalg.cholesky_ex(HFF)
    WF = torch.cholesky_solve(RF, LF) * vf.unsqueeze(-1)
    W = torch.zeros(K, M, R.shape[-1], dtype=H.dtype, device=H.device)
    W.scatter_add_(1, idx.unsqueeze(-1).expand(K, k, R.shape[-1]), WF)
    return W


_KCAP = 8  # largest Schur / free block solved by the small dense path


def _split(act: Tensor) -> tuple[tuple[Tensor, int], tuple[Tensor, int], Tensor]:
    """Partition elements by the cheaper fixed-set solve.

    Returns ``((idx_A, k_A), (idx_F, k_F), idx_full)``: Schur complement on the active set
    (``|A| ≤ |F|``, ``|A| ≤ _KCAP``), gathered free block (``|F| < |A|``, ``|F| ≤ _KCAP``), and
    the rest (full masked Cholesky).
    """
    nA = act.sum(-1)
    nF = act.shape[-1] - nA
    small = torch.minimum(nA, nF) <= _KCAP
    useA = small & (nA <= nF)
    useF = small & (nA > nF)
    iA = torch.nonzero(useA).flatten()
    iF = torch.nonzero(useF).flatten()
    iR = torch.nonzero(~small).flatten()
    kA = int(nA[iA].max()) if iA.numel() else 0
    kF = int(nF[iF].max()) if iF.numel() else 0
    return (iA, kA), (iF, kF), iR


def _fixed_set_solve(H: Tensor, L: Tensor, q: Tensor, u0: Tensor, b: Tensor, act: Tensor) -> Tensor:
    """Minimiser of ½uᵀHu + qᵀu with ``u_A = b_A`` (``u₀ = −H⁻¹q``, ``H = L Lᵀ``)."""
    u = u0.clone()
    (iA, kA), (iF, kF), iR = _split(act)
    if iA.numel() and kA > 0:
        a = act[iA]
        # u = u0 − H⁻¹E_A ν with (E_AᵀH⁻¹E_A) ν = (u0 − b)_A.
        idx, valid = _first_k(a, kA)
        vf = valid.to(H.dtype)
        K, M = a.shape
        E = torch.zeros(K, M, kA, dtype=H.dtype, device=H.device)
        E.scatter_(1, idx.unsqueeze(1), vf.unsqueeze(1))
        PA = _chol_solve(L[iA], E)
        PAA = torch.gather(PA, 1, idx.unsqueeze(-1).expand(K, kA, kA))
        PAA = PAA * (vf.unsqueeze(-1) * vf.unsqueeze(-2))
        PAA.diagonal(0, -2, -1).add_(1.0 - vf)
        rA = (torch.gather(u0[iA] - b[iA], 1, idx) * vf).unsqueeze(-1)
        LA, _ = torch.linalg.cholesky_ex(PAA)
        nu = torch.cholesky_solve(rA, LA)
        u[iA] = u0[iA] - torch.bmm(PA, nu).squeeze(-1)
    if iF.numel():
        Hs, a, bs = H[iF], act[iF], b[iF]
        bA = bs * a.to(bs.dtype)
        rhs = -(q[iF] + _bmv(Hs, bA))
        w = _solve_free_block(Hs, rhs.unsqueeze(-1), a, max(kF, 1)).squeeze(-1)
        u[iF] = w + bA
    if iR.numel():
        u[iR] = _masked_solve(H[iR], q[iR], b[iR], act[iR])
    return torch.where(act, b, u)


def _masked_solve(H: Tensor, q: Tensor, b: Tensor, act: Tensor) -> Tensor:
    """Same as :func:`_fixed_set_solve` by a full masked Cholesky (robust polish)."""
    free = ~act
    ff = free.unsqueeze(-1) & free.unsqueeze(-2)
    Mm = H * ff.to(H.dtype)
    Mm.diagonal(0, -2, -1).add_(act.to(H.dtype))
    bA = b * act.to(b.dtype)
    rhs = -(q + _bmv(H, bA)) * free.to(H.dtype)
    Lm, _ = torch.linalg.cholesky_ex(Mm)
    uF = _chol_solve(Lm, rhs.unsqueeze(-1)).squeeze(-1)
    return torch.where(act, b, uF)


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
        d = _masked_solve(H, g, torch.zeros_like(u), binding)  # Newton step on the free set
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
    L, info = torch.linalg.cholesky_ex(H)
    if bool((info != 0).any()):
        bad = torch.nonzero(info != 0).flatten()[:5].tolist()
        raise torch.linalg.LinAlgError(f"Hessian not positive definite for batch elements {bad}")
    u0 = -_chol_solve(L, q.unsqueeze(-1)).squeeze(-1)
    u = u0.clone()
    su_all = _bound_scale(lo, hi)
    lower = u0 < lo
    upper = u0 > hi
    need = (lower | upper).any(-1)
    if bool(need.any()):
        pending = torch.nonzero(need).flatten()
        Hs, Ls, qs, u0s, los, his = (
            H[pending],
            L[pending],
            q[pending],
            u0[pending],
            lo[pending],
            hi[pending],
        )
        lower, upper = lower[pending], upper[pending]
        tol_u = (_TOL_U * su_all[pending]).unsqueeze(-1)
        dH = Hs.diagonal(0, -2, -1)
        for _ in range(PDAS_MAX_ITER):
            act = lower | upper
            b = torch.where(lower, los, his)
            us = _fixed_set_solve(Hs, Ls, qs, u0s, b, act)
            lam = -(_bmv(Hs, us) + qs)
            tol_g = _TOL_G * (1.0 + qs.abs().amax(-1) + dH.abs().amax(-1) * us.abs().amax(-1))
            tol_g = tol_g.unsqueeze(-1)
            pred = us + lam / dH
            free = ~act
            keep_u = upper & (lam >= -tol_g)
            keep_l = lower & (lam <= tol_g)
            new_upper = (free & (us > his + tol_u)) | keep_u | (lower & ~keep_l & (pred > his))
            new_lower = (free & (us < los - tol_u)) | keep_l | (upper & ~keep_u & (pred < los))
            stable = ((new_upper == upper) & (new_lower == lower)).all(-1)
            u[pending] = us
            if bool(stable.all()):
                break
            keep = torch.nonzero(~stable).flatten()
            pending = pending[keep]
            Hs, Ls, qs, u0s, los, his = (
                Hs[keep],
                Ls[keep],
                qs[keep],
                u0s[keep],
                los[keep],
                his[keep],
            )
            tol_u, dH = tol_u[keep], dH[keep]
            lower, upper = new_lower[keep], new_upper[keep]

    # Tie rule: controls at a bound (within tolerance) are snapped onto it and active.
    tol_u = (_TOL_U * su_all).unsqueeze(-1)
    u = torch.minimum(torch.maximum(u, lo), hi)
    at_lower = u <= lo + tol_u
    at_upper = (u >= hi - tol_u) & ~at_lower
    u = torch.where(at_lower, lo, torch.where(at_upper, hi, u))
    kkt = _kkt_residual(H, q, lo, hi, u)
    ok = kkt <= _TOL_KKT * su_all
    if not bool(ok.all()):
        bad = torch.nonzero(~ok).flatten()
        Hb, qb, lb, hb = H[bad], q[bad], lo[bad], hi[bad]
        ub = u[bad]
        # Polish with a full masked solve on the current set, then projected Newton if needed.
        act_b = at_lower[bad] | at_upper[bad]
        up = _masked_solve(Hb, qb, torch.where(at_lower[bad], lb, hb), act_b)
        up = torch.minimum(torch.maximum(up, lb), hb)
        su_b = su_all[bad]
        if not bool((_kkt_residual(Hb, qb, lb, hb, up) <= _TOL_KKT * su_b).all()):
            up = _projected_newton(
                Hb, qb, lb, hb, torch.where(torch.isfinite(up), up, ub), PN_MAX_ITER
            )
        tb = (_TOL_U * su_b).unsqueeze(-1)
        al = up <= lb + tb
        au = (up >= hb - tb) & ~al
        up = torch.where(al, lb, torch.where(au, hb, up))
        u[bad], at_lower[bad], at_upper[bad] = up, al, au
        kkt[bad] = _kkt_residual(Hb, qb, lb, hb, up)
    finite = torch.isfinite(u).all(-1) & torch.isfinite(kkt)
    if not bool(finite.all()):
        # Never hand back NaN: box midpoint, flagged unconverged.
        u = torch.where(finite.unsqueeze(-1), u, 0.5 * (lo + hi))
        kkt = torch.where(finite, kkt, torch.full_like(kkt, float("inf")))
    converged = finite & (kkt <= _TOL_KKT * su_all)
    return u, at_lower, at_upper, converged, kkt, L


def _free_solve_backward(H: Tensor, L: Tensor, rhs: Tensor, act: Tensor) -> Tensor:
    """``d`` with ``d_A = 0`` and ``H_FF d_F = rhs_F`` for each element (cheaper method each)."""
    d = torch.zeros_like(rhs)
    (iA, kA), (iF, kF), iR = _split(act)
    if iA.numel():
        a = act[iA]
        r = (rhs[iA] * (~a).to(rhs.dtype)).unsqueeze(-1)
        Z = _chol_solve(L[iA], r)
        if kA > 0:
            Z = _schur_active(L[iA], Z, a, kA)
        d[iA] = Z.squeeze(-1)
    if iF.numel():
        d[iF] = _solve_free_block(H[iF], rhs[iF].unsqueeze(-1), act[iF], max(kF, 1)).squeeze(-1)
    if iR.numel():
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
