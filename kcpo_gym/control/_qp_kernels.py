"""Compiled kernels of the box-LQ layer and of the exact batched box QP (numba, CPU, float64).

Two kinds, both one compiled loop over the batch (no Python loop over it):

- *batch-last sweeps* (:func:`riccati_factor_kernel`, :func:`rollout_kernel`,
  :func:`sensitivity_rhs_kernel`, :func:`lq_gradients_kernel`): the batch is the last axis of
  every array, so each inner loop is one contiguous vector operation over the batch; the
  recursion over time is the only other loop.  Every sum is accumulated term by term in a fixed
  order (fused multiply-add, no reassociation), so skipping a term that is an exact zero (the
  sparsity of ``A``, which is taken over the whole batch) leaves every bit of every element's
  result unchanged: an element's answer does not depend on its batch mates;
- *per-element kernels* (:func:`pdas_kernel`, :func:`projected_newton_kernel`,
  :func:`finish_kernel`, :func:`gram_kernel`, and :func:`free_solve_kernel` after its
  batch-last first step): each element's active set differs, so the loop over the batch is
  outside and everything inside is small dense linear algebra on ``M = T·m`` variables, with
  the element's own tolerances.

Compiled code is used because the active-set iterations are a few dozen tiny operations per
element, which as batched torch ops cost their dispatch overhead (≈10 µs each) many times over.

Box QP: ``min ½ uᵀ H u + qᵀ u  s.t. lo ≤ u ≤ hi`` with ``H = L Lᵀ`` given by its lower
Cholesky factor ``L [N, M, M]`` (row-major; from :func:`riccati_factor_kernel` or LAPACK); the dense
``H`` is formed from ``L`` only on the rare paths that need its entries.  ``state`` is ``int8``,
``+1`` at the upper bound, ``−1`` at the lower bound, ``0`` free.  Tolerances are relative to
each control's own scale ``sᵢ = 1 + max(|loᵢ|, |hiᵢ|)``.  The algorithm and the tolerances are
documented in :mod:`kcpo_gym.control.boxqp`, which calls these kernels.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Reassociation and fused multiply-add let LLVM vectorise the dot products; NaN/inf semantics are
# kept (no "nnan"/"ninf"), since the kernels test for them. error_model="numpy": a division by zero
# gives inf/NaN (caught by the KKT check) instead of a per-division Python exception check.
_FAST = {"reassoc", "contract"}
# Batch-last sweeps: fused multiply-add only; each sum keeps its written order (see above).
_EXACT = {"contract"}
_SCHUR_MAX = 8  # Schur complement (cached columns of H⁻¹) up to this many actives


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _chol(A, L, idx, f):  # pragma: no cover - compiled
    """Lower Cholesky of ``A[idx[:f]][:, idx[:f]]`` into ``L[:f, :f]``; False if not PD."""
    for i in range(f):
        ii = idx[i]
        for j in range(i + 1):
            s = A[ii, idx[j]]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = np.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    return True


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _chol_solve(L, b, x, f, start=0):  # pragma: no cover - compiled
    """``x[:f] = (L Lᵀ)⁻¹ b[:f]`` with ``L [:f, :f]`` lower; ``b[:start]`` is zero (skipped)."""
    for i in range(start):
        x[i] = 0.0
    for i in range(start, f):
        s = b[i]
        for k in range(start, i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    # Lᵀ x = y column by column: row i of L is contiguous (an axpy, not a strided dot).
    for i in range(f - 1, -1, -1):
        xi = x[i] / L[i, i]
        x[i] = xi
        for k in range(i):
            x[k] -= xi * L[i, k]


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def regularised_costs_kernel(C, n, rho, Cs, ok):  # pragma: no cover - compiled
    """``Cs[k] = ½(C[k] + C[k]ᵀ) + ε_k I_u`` (``C [K, n+m, n+m]``; ``I_u`` the control block,
    ``ε_k = rho·max_ij |R_k,ij|`` with ``R_k`` the control block of ``½(C[k] + C[k]ᵀ)``) and
    ``ok[k]``: the regularised control block is positive definite."""
    K, d, _ = C.shape
    m = d - n
    Lk = np.empty((m, m))
    idx = np.arange(n, d)
    for k in range(K):
        big = 0.0
        for i in range(d):
            for j in range(d):
                v = 0.5 * (C[k, i, j] + C[k, j, i])
                Cs[k, i, j] = v
                if i >= n and j >= n:
                    big = max(big, abs(v))
        for i in range(n, d):
            Cs[k, i, i] += rho * big
        ok[k] = _chol(Cs[k], Lk, idx, m)


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _free_block_solve(H, q, b, st, u, lam, idx, Lf, rhs, y):  # pragma: no cover - compiled
    """``u`` minimising ½uᵀHu + qᵀu with ``u_A = b_A`` by a Cholesky of ``H_FF``; ``lam`` the
    multipliers ``−(Hu + q)`` on ``A`` (0 on ``F``).  False if ``H_FF`` is not PD."""
    M = q.shape[0]
    f = 0
    for i in range(M):
        if st[i] == 0:
            idx[f] = i
            f += 1
        else:
            u[i] = b[i]
    for a in range(f):
        i = idx[a]
        s = -q[i]
        for j in range(M):
            if st[j] != 0:
                s -= H[i, j] * b[j]
        rhs[a] = s
    if f > 0:
        if not _chol(H, Lf, idx, f):
            return False
        _chol_solve(Lf, rhs, y, f)
        for a in range(f):
            u[idx[a]] = y[a]
    for i in range(M):
        if st[i] == 0:
            lam[i] = 0.0
        else:
            s = q[i]
            for j in range(M):
                s += H[i, j] * u[j]
            lam[i] = -s
    return True


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _hinv_column(L, j, Z, have, M, ej):  # pragma: no cover - compiled
    """Column ``j`` of ``H⁻¹`` into row ``Z[j]`` (``H⁻¹`` is symmetric; once per ``j``, ``have``
    marks the computed ones; ``ej`` a work vector)."""
    if have[j]:
        return
    ej[:M] = 0.0
    ej[j] = 1.0
    _chol_solve(L, ej, Z[j], M, j)
    have[j] = True


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _gram(L, H):  # pragma: no cover - compiled
    """``H = L Lᵀ`` (the dense matrix, for the rare paths that need its entries)."""
    M = L.shape[0]
    for i in range(M):
        for j in range(i + 1):
            s = 0.0
            for k in range(j + 1):
                s += L[i, k] * L[j, k]
            H[i, j] = s
            H[j, i] = s


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _diag(L, d):  # pragma: no cover - compiled
    """``d = diag(L Lᵀ)``."""
    for i in range(L.shape[0]):
        s = 0.0
        for k in range(i + 1):
            s += L[i, k] * L[i, k]
        d[i] = s


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _hmv(L, u, q, g, y):  # pragma: no cover - compiled
    """``g = L Lᵀ u + q`` (``y`` a work vector)."""
    M = L.shape[0]
    y[:M] = 0.0
    for i in range(M):  # y = Lᵀ u, row by row (contiguous axpys)
        ui = u[i]
        for k in range(i + 1):
            y[k] += L[i, k] * ui
    for i in range(M):
        s = q[i]
        for k in range(i + 1):
            s += L[i, k] * y[k]
        g[i] = s


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _kkt(g, d, lo, hi, u):  # pragma: no cover - compiled
    """Scaled KKT residual ``max_i |u_i − clip(u_i − g_i/d_i, lo_i, hi_i)| / s_i`` (``g = Hu + q``,
    ``d = diag H``, ``s_i = 1 + max(|lo_i|, |hi_i|)``), dimensionless; NaN if any term is NaN."""
    r = 0.0
    for i in range(u.shape[0]):
        t = abs(u[i] - min(max(u[i] - g[i] / d[i], lo[i]), hi[i]))
        t /= 1.0 + max(abs(lo[i]), abs(hi[i]))
        if t != t:
            return np.nan
        r = max(r, t)
    return r


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _snap(u, lo, hi, st, tol):  # pragma: no cover - compiled
    """Tie rule: clip, then controls within ``tol·s_i`` of a bound are put on it (state ±1)."""
    for i in range(u.shape[0]):
        v = min(max(u[i], lo[i]), hi[i])
        ti = tol * (1.0 + max(abs(lo[i]), abs(hi[i])))
        if v <= lo[i] + ti:
            u[i] = lo[i]
            st[i] = -1
        elif v >= hi[i] - ti:
            u[i] = hi[i]
            st[i] = 1
        else:
            u[i] = v
            st[i] = 0


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def pdas_kernel(L, batch_last, perm, q, lo, hi, tol_u, tol_kkt, max_iter, u_out, lo_out, hi_out,
                kkt_out, Z_keep, Z_count):  # pragma: no cover - compiled
    """Primal-dual active set per element, then snap, verify and polish.

    ``tol_u`` (set updates and snapping) and ``tol_kkt`` (accepted residual of :func:`_kkt`) are
    relative to each control's scale ``s_i = 1 + max(|lo_i|, |hi_i|)``.

    ``H[perm][:, perm] = L_e L_eᵀ`` with ``L`` per element ``[N, M, M]`` or, if ``batch_last``,
    ``[M, M, N]`` (each element's factor is then gathered once, eight elements at a time).
    ``q, lo, hi [N, M]`` and the outputs are in the natural order: ``u_out [N, M]``,
    ``lo_out``/``hi_out [N, M]`` bool (at the lower/upper bound, tie rule applied) and
    ``kkt_out [N]``.  Unless ``Z_keep`` has no rows: for the backward, the columns of ``H⁻¹``
    (factor order) of the ``k ≤ _SCHUR_MAX`` active controls of element ``e``, in increasing
    factor order, in ``Z_keep[e, :k] [N, _SCHUR_MAX, M]``, and ``Z_count[e] = k`` (``-1``: more
    active controls, none kept).
    """
    N, M = q.shape
    keep = Z_keep.shape[0] == N
    G = 8  # batch-last factors are gathered for 8 elements at a time (one cache line per entry)
    Lgrp = np.zeros((G, M, M))
    qe = np.empty(M)
    le = np.empty(M)
    he = np.empty(M)
    tu = np.empty(M)
    u0 = np.empty(M)
    u = np.empty(M)
    lam = np.empty(M)
    b = np.empty(M)
    st = np.zeros(M, np.int8)
    new = np.zeros(M, np.int8)
    Z = np.empty((M, M))
    have = np.zeros(M, np.bool_)
    act = np.empty(M, np.int64)
    S = np.empty((_SCHUR_MAX, _SCHUR_MAX))
    Ls = np.empty((_SCHUR_MAX, _SCHUR_MAX))
    r = np.empty(max(M, _SCHUR_MAX))
    nu = np.empty(max(M, _SCHUR_MAX))
    kidx = np.arange(_SCHUR_MAX)
    idx = np.empty(M, np.int64)
    Lf = np.empty((M, M))
    rhs = np.empty(M)
    y = np.empty(M)
    g = np.empty(M)
    dH = np.empty(M)
    He = np.empty((M, M))
    for e in range(N):
        if batch_last:
            if e % G == 0:
                ng = min(G, N - e)
                for a in range(M):
                    for c in range(a + 1):
                        for w in range(ng):
                            Lgrp[w, a, c] = L[a, c, e + w]
            Le = Lgrp[e % G]
        else:
            Le = L[e]
        for i in range(M):
            qe[i] = q[e, perm[i]]
            le[i] = lo[e, perm[i]]
            he[i] = hi[e, perm[i]]
            tu[i] = tol_u * (1.0 + max(abs(le[i]), abs(he[i])))
        _diag(Le, dH)
        dense = False  # He = L Lᵀ formed (only for large active sets and the polish)
        for i in range(M):
            r[i] = -qe[i]
        _chol_solve(Le, r, u0, M)
        nact = 0
        for i in range(M):
            st[i] = 1 if u0[i] > he[i] else (-1 if u0[i] < le[i] else 0)
            nact += st[i] != 0
            u[i] = u0[i]
        have[:] = False
        it = 0
        while nact > 0 and it < max_iter:
            it += 1
            k = 0
            for i in range(M):
                b[i] = he[i] if st[i] > 0 else le[i]
                if st[i] != 0:
                    act[k] = i
                    k += 1
            if k <= _SCHUR_MAX:
                # u = u0 − H⁻¹E_A ν with (E_Aᵀ H⁻¹ E_A) ν = (u0 − b)_A; λ = E_A ν.
                for a in range(k):
                    _hinv_column(Le, act[a], Z, have, M, y)
                for a in range(k):
                    r[a] = u0[act[a]] - b[act[a]]
                    for c in range(k):
                        S[a, c] = Z[act[a], act[c]]
                if not _chol(S, Ls, kidx, k):
                    break
                _chol_solve(Ls, r, nu, k)
                for i in range(M):
                    u[i] = u0[i]
                    lam[i] = 0.0
                for a in range(k):
                    za, na = Z[act[a]], nu[a]
                    for i in range(M):
                        u[i] -= za[i] * na
                for a in range(k):
                    u[act[a]] = b[act[a]]
                    lam[act[a]] = nu[a]
            else:
                if not dense:
                    _gram(Le, He)
                    dense = True
                if not _free_block_solve(He, qe, b, st, u, lam, idx, Lf, rhs, y):
                    break
            # PDAS update with c = 1/H_ii: the predicted point u + λ/H_ii decides the set.
            changed = False
            nact = 0
            for i in range(M):
                p = u[i] + lam[i] / dH[i]
                new[i] = 1 if p > he[i] + tu[i] else (-1 if p < le[i] - tu[i] else 0)
                changed |= new[i] != st[i]
                nact += new[i] != 0
                st[i] = new[i]
            if not changed:
                break
        _snap(u, le, he, st, tol_u)
        _hmv(Le, u, qe, g, rhs)
        res = _kkt(g, dH, le, he, u)
        if not res <= tol_kkt:
            # Polish: one exact solve on the snapped active set.
            if not dense:
                _gram(Le, He)
            for i in range(M):
                b[i] = he[i] if st[i] > 0 else le[i]
            if _free_block_solve(He, qe, b, st, y, lam, idx, Lf, rhs, r):
                _snap(y, le, he, new, tol_u)
                _hmv(Le, y, qe, g, rhs)
                res2 = _kkt(g, dH, le, he, y)
                if res2 <= tol_kkt or not res2 >= res:
                    res = res2
                    u[:] = y
                    st[:] = new
        for i in range(M):
            u_out[e, perm[i]] = u[i]
            lo_out[e, perm[i]] = st[i] < 0
            hi_out[e, perm[i]] = st[i] > 0
        kkt_out[e] = res
        if keep:
            k = 0
            for i in range(M):
                k += st[i] != 0
            if k > _SCHUR_MAX:
                Z_count[e] = -1
            else:
                Z_count[e] = k
                k = 0
                for i in range(M):
                    if st[i] != 0:
                        _hinv_column(Le, i, Z, have, M, y)
                        Z_keep[e, k] = Z[i]
                        k += 1


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def gram_kernel(L, H):  # pragma: no cover - compiled
    """``H[e] = L[e] L[e]ᵀ`` for every element."""
    for e in range(L.shape[0]):
        _gram(L[e], H[e])


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _dense_kkt(H, q, lo, hi, u, g, d):  # pragma: no cover - compiled
    M = q.shape[0]
    for i in range(M):
        s = q[i]
        for j in range(M):
            s += H[i, j] * u[j]
        g[i] = s
        d[i] = H[i, i]
    return _kkt(g, d, lo, hi, u)


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def finish_kernel(H, q, lo, hi, u, st, kkt, tol_u):  # pragma: no cover - compiled
    """Tie rule and KKT residual for every element (after the projected-Newton fallback)."""
    M = q.shape[1]
    g = np.empty(M)
    d = np.empty(M)
    for e in range(q.shape[0]):
        _snap(u[e], lo[e], hi[e], st[e], tol_u)
        kkt[e] = _dense_kkt(H[e], q[e], lo[e], hi[e], u[e], g, d)


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def projected_newton_kernel(H, q, lo, hi, u_io, tol_kkt, max_iter):  # pragma: no cover - compiled
    """Projected Newton with an Armijo search along the projection arc (Bertsekas 1982), per
    element, from ``u_io`` (overwritten with the result); stops at the scaled residual
    ``tol_kkt`` of :func:`_kkt`."""
    N, M = q.shape
    g = np.empty(M)
    d = np.empty(M)
    cand = np.empty(M)
    st = np.zeros(M, np.int8)
    b = np.zeros(M)
    lam = np.empty(M)
    idx = np.empty(M, np.int64)
    Lf = np.empty((M, M))
    rhs = np.empty(M)
    y = np.empty(M)
    gk = np.empty(M)
    dk = np.empty(M)
    for e in range(N):
        He, qe, le, he, u = H[e], q[e], lo[e], hi[e], u_io[e]
        for i in range(M):
            u[i] = min(max(u[i], le[i]), he[i])
        for _ in range(max_iter):
            res = _dense_kkt(He, qe, le, he, u, gk, dk)
            if res <= tol_kkt:
                break
            for i in range(M):
                s = qe[i]
                for j in range(M):
                    s += He[i, j] * u[j]
                g[i] = s
                eps = min(res, 1e-3) * (1.0 + max(abs(le[i]), abs(he[i])))
                binding = (u[i] <= le[i] + eps and s > 0) or (u[i] >= he[i] - eps and s < 0)
                st[i] = 1 if binding else 0
            # Newton step on the free set, scaled gradient step on the ε-binding set (the
            # projection then puts those controls exactly on their bound).
            if not _free_block_solve(He, g, b, st, d, lam, idx, Lf, rhs, y):
                break
            for i in range(M):
                if st[i] != 0:
                    d[i] = -g[i] / He[i, i]
            alpha = 1.0
            for _k in range(40):
                for i in range(M):
                    cand[i] = min(max(u[i] + alpha * d[i], le[i]), he[i]) - u[i]
                dJ = 0.0
                lin = 0.0
                for i in range(M):
                    hs = 0.0
                    for j in range(M):
                        hs += He[i, j] * cand[j]
                    dJ += cand[i] * (g[i] + 0.5 * hs)
                    lin += cand[i] * g[i]
                if dJ <= 1e-4 * lin:
                    break
                alpha *= 0.5
            for i in range(M):
                u[i] += cand[i]


@njit(cache=True, fastmath=_EXACT, error_model="numpy")
def _batch_chol_solve(L, z):  # pragma: no cover - compiled
    """``z ← (L Lᵀ)⁻¹ z`` for every element at once: ``L [M, M, N]`` lower (batch-last),
    ``z [M, N]``; each row operation is one vector operation over the batch."""
    M, N = z.shape
    for i in range(M):  # L y = z, four terms per pass
        zi = z[i]
        k = 0
        while k + 4 <= i:
            L0, L1, L2, L3 = L[i, k], L[i, k + 1], L[i, k + 2], L[i, k + 3]
            z0, z1, z2, z3 = z[k], z[k + 1], z[k + 2], z[k + 3]
            for e in range(N):
                acc = zi[e]
                acc -= L0[e] * z0[e]
                acc -= L1[e] * z1[e]
                acc -= L2[e] * z2[e]
                acc -= L3[e] * z3[e]
                zi[e] = acc
            k += 4
        while k < i:
            Lk, zk = L[i, k], z[k]
            for e in range(N):
                zi[e] -= Lk[e] * zk[e]
            k += 1
        Li = L[i, i]
        for e in range(N):
            zi[e] /= Li[e]
    for i in range(M - 1, -1, -1):  # Lᵀ x = y, row i of L once per i
        zi = z[i]
        Li = L[i, i]
        for e in range(N):
            zi[e] /= Li[e]
        for k in range(i):
            Lk, zk = L[i, k], z[k]
            for e in range(N):
                zk[e] -= Lk[e] * zi[e]


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def free_solve_kernel(L, perm, rhs, act, Z_keep, Z_count, out):  # pragma: no cover - compiled
    """``out`` with ``out_A = 0`` and ``H_FF out_F = rhs_F``, per element.

    ``L [M, M, N]``: batch-last lower factors of ``H[perm][:, perm]`` (as from
    :func:`riccati_factor_kernel`); ``rhs`` and ``out`` batch-last in the natural order,
    ``[m, T, N]`` (control ``a`` at time ``t`` of element ``e`` at ``[a, t, e]``, ``M = T·m``);
    ``act [N, M]`` bool, natural order; ``Z_keep``, ``Z_count``: the columns of ``H⁻¹`` on the
    active set kept by :func:`pdas_kernel` (``Z_count[e] = -1``: none kept).

    First ``z = H⁻¹ r̃`` (``r̃ = rhs`` with the active controls zeroed) for the whole batch at
    once; an element with no active control is then done.  With kept columns, the Schur
    complement on the active set, ``out = z − H⁻¹E_A (E_Aᵀ H⁻¹ E_A)⁻¹ z_A``; otherwise a
    Cholesky of the element's free block.
    """
    M, _, N = L.shape
    m = rhs.shape[0]
    z = np.empty((M, N))
    for i in range(M):
        p = perm[i]
        for e in range(N):
            z[i, e] = 0.0 if act[e, p] else rhs[p % m, p // m, e]
    _batch_chol_solve(L, z)
    aidx = np.empty(M, np.int64)
    kidx = np.arange(_SCHUR_MAX)
    S = np.empty((_SCHUR_MAX, _SCHUR_MAX))
    Ls = np.empty((_SCHUR_MAX, _SCHUR_MAX))
    nu = np.empty(_SCHUR_MAX)
    w = np.empty(_SCHUR_MAX)
    Le = np.zeros((M, M))
    r = np.empty(M)
    idx = np.empty(M, np.int64)
    Lf = np.empty((M, M))
    y = np.empty(M)
    He = np.empty((M, M))
    for e in range(N):
        k = 0
        for i in range(M):
            if act[e, perm[i]]:
                aidx[k] = i
                k += 1
        if k == 0:
            continue
        if Z_count[e] == k:
            Ze = Z_keep[e]
            for a in range(k):
                nu[a] = z[aidx[a], e]
                for c in range(a + 1):
                    S[a, c] = Ze[a, aidx[c]]
                    S[c, a] = S[a, c]
            _chol(S, Ls, kidx, k)
            _chol_solve(Ls, nu, w, k)
            for a in range(k):
                za, wa = Ze[a], w[a]
                for i in range(M):
                    z[i, e] -= za[i] * wa
        else:
            for a in range(M):
                for c in range(a + 1):
                    Le[a, c] = L[a, c, e]
            f = 0
            for i in range(M):
                z[i, e] = 0.0
                if not act[e, perm[i]]:
                    p = perm[i]
                    idx[f] = i
                    r[f] = rhs[p % m, p // m, e]
                    f += 1
            if f > 0:
                _gram(Le, He)
                _chol(He, Lf, idx, f)
                _chol_solve(Lf, r, y, f)
                for a in range(f):
                    z[idx[a], e] = y[a]
    for i in range(M):
        p = perm[i]
        o = out[p % m, p // m]
        zi = z[i]
        for e in range(N):
            o[e] = 0.0 if act[e, p] else zi[e]


# ---------------------------------------------------------------------------------------------
# Condensing of the box-LQ problem and rollouts (broadcast inputs: leading dims NB ∈ {1, N},
# TB ∈ {1, T} are indexed modulo their size, so nothing is expanded).
# ---------------------------------------------------------------------------------------------


@njit(cache=True, fastmath=_EXACT, error_model="numpy", inline="always")
def _dot_acc(out, X, i, Y, j, ks, kn):  # pragma: no cover - compiled
    """``out[e] += Σ_{k ∈ ks[:kn]} X[k, i, e] Y[k, j, e]`` for C-contiguous ``X, Y [·, ·, N]``.

    Four terms per pass over ``e`` (``out`` loaded and stored once per four multiply-adds), by
    direct indexing (array views in the inner loop cost more than the arithmetic at N ≈ 100),
    added one after the other in the order of ``ks`` (so that leaving out an exact-zero term
    changes no bit).  ``ks`` lists the ``k`` whose terms can be nonzero (all of them for dense
    operands).
    """
    N = out.shape[0]
    a = 0
    while a + 4 <= kn:
        k0, k1, k2, k3 = ks[a], ks[a + 1], ks[a + 2], ks[a + 3]
        for e in range(N):
            acc = out[e]
            acc += X[k0, i, e] * Y[k0, j, e]
            acc += X[k1, i, e] * Y[k1, j, e]
            acc += X[k2, i, e] * Y[k2, j, e]
            acc += X[k3, i, e] * Y[k3, j, e]
            out[e] = acc
        a += 4
    while a < kn:
        k0 = ks[a]
        for e in range(N):
            out[e] += X[k0, i, e] * Y[k0, j, e]
        a += 1


@njit(cache=True, fastmath=_EXACT, error_model="numpy", inline="always")
def _dot22(o00, o01, o10, o11, X, i0, i1, Y, j0, j1, ks, kn):  # pragma: no cover - compiled
    """A 2×2 block of :func:`_dot_acc` (``o_ab += Σ_k X[k, i_a] Y[k, j_b]``, the terms in the
    order of ``ks``): every loaded vector serves two products."""
    N = o00.shape[0]
    a = 0
    while a + 2 <= kn:
        k, kk = ks[a], ks[a + 1]
        for e in range(N):
            xa0, xa1, xb0, xb1 = X[k, i0, e], X[k, i1, e], X[kk, i0, e], X[kk, i1, e]
            ya0, ya1, yb0, yb1 = Y[k, j0, e], Y[k, j1, e], Y[kk, j0, e], Y[kk, j1, e]
            s00 = o00[e] + xa0 * ya0
            s01 = o01[e] + xa0 * ya1
            s10 = o10[e] + xa1 * ya0
            s11 = o11[e] + xa1 * ya1
            o00[e] = s00 + xb0 * yb0
            o01[e] = s01 + xb0 * yb1
            o10[e] = s10 + xb1 * yb0
            o11[e] = s11 + xb1 * yb1
        a += 2
    if a < kn:
        k = ks[a]
        for e in range(N):
            x0, x1, y0, y1 = X[k, i0, e], X[k, i1, e], Y[k, j0, e], Y[k, j1, e]
            o00[e] += x0 * y0
            o01[e] += x0 * y1
            o10[e] += x1 * y0
            o11[e] += x1 * y1


@njit(cache=True, fastmath=_EXACT, error_model="numpy", inline="always")
def _prod(out, X, Y, I, J, upper, kl, kn, by_x):  # pragma: no cover - compiled
    """``out[i, j] += Σ_k X[k, i] Y[k, j]`` (vectors over the batch) for ``i < I, j < J``, in
    2×2 blocks; ``upper``: only blocks on or above the diagonal (symmetric results).  The ``k``
    of block ``(i//2, j//2)`` are ``kl[p, :kn[p]]`` with ``p = i//2`` if ``by_x`` else ``j//2``
    (see :func:`_sparsity`)."""
    for i in range(0, I - 1, 2):
        for j in range(i if upper else 0, J - 1, 2):
            p = i // 2 if by_x else j // 2
            _dot22(out[i, j], out[i, j + 1], out[i + 1, j], out[i + 1, j + 1], X, i, i + 1, Y,
                   j, j + 1, kl[p], kn[p])
        if J % 2:
            p = i // 2 if by_x else J // 2
            _dot_acc(out[i, J - 1], X, i, Y, J - 1, kl[p], kn[p])
            _dot_acc(out[i + 1, J - 1], X, i + 1, Y, J - 1, kl[p], kn[p])
    if I % 2:
        for j in range(I - 1 if upper else 0, J):
            p = I // 2 if by_x else j // 2
            _dot_acc(out[I - 1, j], X, I - 1, Y, j, kl[p], kn[p])


@njit(cache=True, error_model="numpy")
def _sparsity(X, K, J):  # pragma: no cover - compiled
    """For the column pairs ``(2p, 2p+1)`` of ``X [T, K, J, N]``: ``kl[p, :kn[p]]`` the rows
    ``k`` where either column is nonzero at some time for some element (a zero-size ``X`` gives
    every ``k``: the dense lists).  Lets the products skip the exact zeros of a structured ``A``
    (the KCPO Koopman operator is 2×2-block diagonal)."""
    npair = (J + 1) // 2
    kl = np.zeros((npair, K), np.int64)
    kn = np.zeros(npair, np.int64)
    for p in range(npair):
        for k in range(K):
            nz = X.shape[0] == 0
            for t in range(X.shape[0]):
                for j in range(2 * p, min(2 * p + 2, J)):
                    for e in range(X.shape[3]):
                        if X[t, k, j, e] != 0.0:
                            nz = True
                            break
                    if nz:
                        break
                if nz:
                    break
            if nz:
                kl[p, kn[p]] = k
                kn[p] += 1
    return kl, kn


@njit(cache=True, fastmath=_EXACT, error_model="numpy")
def riccati_factor_kernel(x0, A, AT, B, f, C, c, Cf, cf, L, q, ok):  # pragma: no cover - compiled
    """Cholesky factor of the condensed box-QP Hessian by a Riccati sweep, and ``q = ∇J(0)``.

    Batch-last layout (every inner loop is a contiguous vector operation over the batch):
    ``x0 [n, N]``, ``A, AT [TA, n, n, N]`` (``AT`` the transposes), ``B [TB, n, m, N]``,
    ``f [TF, n, N]``, ``C [TC, n+m, n+m, N]`` (symmetric), ``c [Tc, n+m, N]``,
    ``Cf [n, n, N]`` (symmetric), ``cf [n, N]`` (time axes of size 1 or T).  Writes
    ``q [Tm, N]`` (natural order ``(t, a)``), ``ok [N]`` (False where the Hessian is not positive
    definite) and the lower triangle (only; the entries above it are left as they were) of
    ``L [Tm, Tm, N]`` with ``H_π = L Lᵀ`` for the Hessian in the order ``π`` of
    :func:`kcpo_gym.control._condense.riccati_order` (time reversed, ``(t, a) ↦ (T−1−t)·m + a``).

    Eliminating ``u_{T-1}, …, u_0`` in turn is the Riccati recursion (``P_T = C_f``):
    ``Q_uu = R + BᵀPB``, ``Q_ux = S + BᵀPA``, ``Λ = chol(Q_uu)``, ``K̃ = Λ⁻¹Q_ux``,
    ``P ← Q + AᵀPA − K̃ᵀK̃``; the pivot block of ``u_t`` is ``Λ_t`` and its column below holds
    ``(K̃_t Φ(t, s+1) B_s)ᵀ`` for ``s < t`` (the coupling of ``u_t`` and ``u_s`` through ``x_t``).
    The free response ``x̄`` and its costate ``λ̄`` give ``q_t = r_t + S_t x̄_t + B_tᵀ λ̄_{t+1}``.
    Every product is written ``Σ_k X[k, i] Y[k, j]`` (symmetric and transposed operands chosen
    so), the form :func:`_dot_acc` vectorises.
    """
    n, N = x0.shape
    m = B.shape[2]
    T = q.shape[0] // m
    invariant = A.shape[0] == 1 and B.shape[0] == 1
    xb = np.empty((n, T + 1, N))  # x̄_t[k] at [k, t]
    lam = np.empty((n, 1, N))  # λ̄[k] at [k, 0]
    lnew = np.empty((n, N))
    P = np.empty((n, n, N))
    PA = np.empty((n, n, N))
    PB = np.empty((n, m, N))
    Quu = np.empty((m, m, N))
    Qux = np.empty((m, n, N))
    Lam = np.zeros((m, m, N))
    Kt = np.empty((T, m, n, N))  # K̃_t[a, j]
    KtT = np.empty((T, n, m, N))  # K̃_t[a, j] at [j, a]
    NKt = np.empty((m, n, N))  # −K̃_t
    Pw = np.empty((max(T - 1, 1), n, m, N))
    V = np.empty((n, m, N))
    Vn = np.empty((n, m, N))
    rinv = np.empty(N)
    pd = np.ones(N, np.bool_)
    none = np.empty((0, n, n, N))
    dn = _sparsity(none, n, max(n, m))  # dense: every k ≤ n
    dm = _sparsity(none, m, n)  # dense: every k ≤ m
    ac = _sparsity(A, n, n)  # nonzero rows of A's column pairs
    ar = _sparsity(AT, n, n)  # ... of Aᵀ's (A's rows)
    for k in range(n):
        xb[k, 0] = x0[k]
    for t in range(T):  # free response (U = 0)
        ATt = AT[t % AT.shape[0]]
        for i in range(n):
            xb[i, t + 1] = f[t % f.shape[0], i]
            _dot_acc(xb[i, t + 1], ATt, i, xb, t, ar[0][i // 2], ar[1][i // 2])
    P[:] = Cf
    for i in range(n):
        lam[i, 0] = cf[i]
        _dot_acc(lam[i, 0], Cf, i, xb, T, dn[0][0], n)
    for t in range(T - 1, -1, -1):
        At = A[t % A.shape[0]]
        Bt = B[t % B.shape[0]]
        Ct = C[t % C.shape[0]]
        ct = c[t % c.shape[0]]
        PA[:] = 0.0  # P A_t, P B_t (P symmetric), Q_uu, Q_ux
        PB[:] = 0.0
        _prod(PA, P, At, n, n, False, ac[0], ac[1], False)
        _prod(PB, P, Bt, n, m, False, dn[0], dn[1], False)
        Quu[:] = Ct[n:, n:]
        Qux[:] = Ct[n:, :n]
        _prod(Quu, Bt, PB, m, m, False, dn[0], dn[1], False)
        _prod(Qux, Bt, PA, m, n, False, dn[0], dn[1], False)
        for a in range(m):
            qa = q[t * m + a]
            qa[:] = ct[n + a]
            _dot_acc(qa, Ct, n + a, xb, t, dn[0][0], n)
            _dot_acc(qa, Bt, a, lam, 0, dn[0][0], n)
        # Λ = chol(Q_uu) and K̃ = Λ⁻¹ Q_ux, elementwise over the batch (branch-free loops).
        for a in range(m):
            for b in range(a + 1):
                Lab = Lam[a, b]
                Lab[:] = Quu[a, b]
                for k in range(b):
                    for e in range(N):
                        Lab[e] -= Lam[a, k, e] * Lam[b, k, e]
                if a == b:
                    for e in range(N):
                        v = Lab[e]
                        good = v > 0.0
                        pd[e] &= good
                        Lab[e] = np.sqrt(v if good else 1.0)
                        rinv[e] = 1.0 / Lab[e]
                else:
                    for e in range(N):
                        Lab[e] /= Lam[b, b, e]
            for j in range(n):
                Ka = Kt[t, a, j]
                Ka[:] = Qux[a, j]
                for k in range(a):
                    for e in range(N):
                        Ka[e] -= Lam[a, k, e] * Kt[t, k, j, e]
                for e in range(N):
                    Ka[e] *= rinv[e]
                    KtT[t, j, a, e] = Ka[e]
                    NKt[a, j, e] = -Ka[e]
        r0 = (T - 1 - t) * m
        for a in range(m):
            for b in range(a + 1):
                L[r0 + a, r0 + b] = Lam[a, b]
        if t > 0:
            for i in range(n):  # λ̄_t = Q_t x̄_t + c_x + A_tᵀ λ̄_{t+1}
                lnew[i] = ct[i]
                _dot_acc(lnew[i], Ct, i, xb, t, dn[0][0], n)
                _dot_acc(lnew[i], At, i, lam, 0, ac[0][i // 2], ac[1][i // 2])
            for i in range(n):
                lam[i, 0] = lnew[i]
            # P_t = Q_t + A_tᵀ (P_{t+1} A_t) − K̃_tᵀ K̃_t: symmetric, the upper half mirrored.
            P[:] = Ct[:n, :n]
            _prod(P, At, PA, n, n, True, ac[0], ac[1], True)
            _prod(P, Kt[t], NKt, n, n, True, dm[0], dm[1], False)
            for i in range(n):
                for j in range(i + 1, n):
                    P[j, i] = P[i, j]
    # Column of u_t below its pivot: rows u_s (s < t) hold (K̃_t Φ(t, s+1) B_s)ᵀ.
    if invariant and T > 1:
        Pw[0] = B[0]
        for j in range(1, T - 1):
            for i in range(n):
                for b in range(m):
                    Pw[j, i, b] = 0.0
                    _dot_acc(Pw[j, i, b], AT[0], i, Pw[j - 1], b, ar[0][i // 2], ar[1][i // 2])
    for s0 in range(T - 1):
        if not invariant:
            V[:] = B[s0 % B.shape[0]]
        for t in range(s0 + 1, T):
            G = Pw[t - s0 - 1] if invariant else V
            rs, cs = (T - 1 - s0) * m, (T - 1 - t) * m
            for b in range(m):
                for a in range(m):
                    L[rs + b, cs + a] = 0.0
            for b in range(0, m - 1, 2):  # 2×2 blocks: every loaded vector serves two products
                for a in range(0, m - 1, 2):
                    _dot22(L[rs + b, cs + a], L[rs + b, cs + a + 1], L[rs + b + 1, cs + a],
                           L[rs + b + 1, cs + a + 1], G, b, b + 1, KtT[t], a, a + 1, dn[0][0], n)
            for b in range(m):  # the odd row / column
                for a in range(m):
                    if (m % 2 == 1) and (b == m - 1 or a == m - 1):
                        _dot_acc(L[rs + b, cs + a], G, b, KtT[t], a, dn[0][0], n)
            if not invariant and t < T - 1:
                ATt = AT[t % AT.shape[0]]
                for i in range(n):
                    for b in range(m):
                        Vn[i, b] = 0.0
                        _dot_acc(Vn[i, b], ATt, i, V, b, ar[0][i // 2], ar[1][i // 2])
                V[:] = Vn
    ok[:] = pd


@njit(cache=True, fastmath=_EXACT, error_model="numpy")
def rollout_kernel(x0, AT, B, f, U, x):  # pragma: no cover - compiled
    """States of ``x_{t+1} = A_t x_t + B_t u_t + f_t``, batch-last like
    :func:`riccati_factor_kernel`:
    ``x0 [n, N]``, ``AT [TA, n, n, N]`` (the transposes of ``A``), ``B [TB, n, m, N]``,
    ``f [TF, n, N]``, ``U [m, T, N]``; writes ``x [n, T+1, N]`` (``x_t[k]`` at ``[k, t]``)."""
    n, N = x0.shape
    m, T, _ = U.shape
    ar = _sparsity(AT, n, n)
    for k in range(n):
        x[k, 0] = x0[k]
    for t in range(T):
        ATt = AT[t % AT.shape[0]]
        Bt = B[t % B.shape[0]]
        for i in range(n):
            xi = x[i, t + 1]
            xi[:] = f[t % f.shape[0], i]
            _dot_acc(xi, ATt, i, x, t, ar[0][i // 2], ar[1][i // 2])
            for b in range(m):
                for e in range(N):
                    xi[e] += Bt[i, b, e] * U[b, t, e]


# ---------------------------------------------------------------------------------------------
# The backward of the box-LQ layer (batch-last, like the forward sweeps).
# ---------------------------------------------------------------------------------------------


@njit(cache=True, fastmath=_EXACT, error_model="numpy")
def sensitivity_rhs_kernel(A, B, gx, gU, rhs):  # pragma: no cover - compiled
    """``rhs = ū + Gᵀ x̄``: the cotangent of the controls plus the adjoint of the control-to-state
    map applied to the cotangent of the states, by the recursion ``μ_T = x̄_T``,
    ``rhs_s = ū_s + B_sᵀ μ_{s+1}``, ``μ_s = x̄_s + A_sᵀ μ_{s+1}``.

    ``A [TA, n, n, N]``, ``B [TB, n, m, N]`` (time axes of size 1 or T), ``gx [n, T+1, N]``
    (``x̄_t[k]`` at ``[k, t]``), ``gU [m, T, N]``; writes ``rhs [m, T, N]``.
    """
    n, _, N = gx.shape
    m, T, _ = gU.shape
    mu = np.empty((n, 1, N))
    mnew = np.empty((n, N))
    none = np.empty((0, n, n, N))
    dn = _sparsity(none, n, max(n, m))
    ac = _sparsity(A, n, n)
    for k in range(n):
        mu[k, 0] = gx[k, T]
    for s in range(T - 1, -1, -1):
        Bs = B[s % B.shape[0]]
        for b in range(m):
            r = rhs[b, s]
            r[:] = gU[b, s]
            _dot_acc(r, Bs, b, mu, 0, dn[0][0], n)
        if s > 0:
            As = A[s % A.shape[0]]
            for i in range(n):
                mnew[i] = gx[i, s]
                _dot_acc(mnew[i], As, i, mu, 0, ac[0][i // 2], ac[1][i // 2])
            for i in range(n):
                mu[i, 0] = mnew[i]


@njit(cache=True, fastmath=_EXACT, error_model="numpy")
def lq_gradients_kernel(A, AT, B, C, c, Cf, cf, x, U, gx, gU, wu, at_lo, at_hi, need, g_x0,
                        g_A, g_B, g_f, g_C, g_c, g_Cf, g_cf, g_lo, g_hi):  # pragma: no cover
    """Gradients of the box-LQ layer from the sensitivity controls ``w_u`` (batch-last).

    Inputs as in :func:`riccati_factor_kernel` (``C``, ``Cf`` the symmetric costs solved),
    the solution ``x [n, T+1, N]``, ``U [m, T, N]``, the cotangents ``gx [n, T+1, N]``,
    ``gU [m, T, N]``, ``wu [m, T, N]`` (the sensitivity controls, zero on the active set),
    ``at_lo``, ``at_hi [N, T, m]`` bool.  With ``w_x`` the states of ``w_u`` from ``w_x,0 = 0``
    (``w_x,t+1 = A_t w_x,t + B_t w_u,t``), ``τ = (x, u)``, ``wτ = (w_x, w_u)`` and the costates
    ``λ_T = C_f x_T + c_f``, ``λ_t = (C_t τ_t + c_t)_x + A_tᵀ λ_{t+1}``,
    ``wλ_T = C_f w_x,T + x̄_T``, ``wλ_t = (C_t wτ_t)_x + x̄_t + A_tᵀ wλ_{t+1}``, writes (where
    ``need[k]``, in the order ``x0, A, B, f, C, c, C_final, c_final, u_lower, u_upper``)::

        g_x0 = wλ_0                             [n, N]
        g_A[t] = λ_{t+1} w_x,tᵀ + wλ_{t+1} x_tᵀ   [TA, n, n, N]
        g_B[t] = λ_{t+1} w_u,tᵀ + wλ_{t+1} u_tᵀ   [TB, n, m, N]
        g_f[t] = wλ_{t+1}                       [TF, n, N]
        g_C[t] = ½(wτ_t τ_tᵀ + τ_t wτ_tᵀ)        [TC, n+m, n+m, N]
        g_c[t] = wτ_t                           [Tc, n+m, N]
        g_Cf = ½(w_x,T x_Tᵀ + x_T w_x,Tᵀ)        [n, n, N]
        g_cf = w_x,T                            [n, N]
        g_lo, g_hi [T, m, N]: r = (C_t wτ_t)_u + ū_t + B_tᵀ wλ_{t+1} on the controls at
            that bound, 0 elsewhere (the multipliers of the sensitivity problem)

    A time axis of size 1 (shared over time) receives the sum over ``t``.
    """
    n, T1, N = x.shape
    T = T1 - 1
    m = U.shape[0]
    d = n + m
    wx = np.empty((n, T + 1, N))
    lam = np.empty((n, 1, N))
    wlam = np.empty((n, 1, N))
    lnew = np.empty((n, N))
    wnew = np.empty((n, N))
    Ct_tau = np.empty((d, N))
    Ct_wtau = np.empty((d, N))
    tau = np.empty((d, N))
    wtau = np.empty((d, N))
    r = np.empty(N)
    none = np.empty((0, n, n, N))
    dn = _sparsity(none, n, max(n, m))
    ac = _sparsity(A, n, n)
    ar = _sparsity(AT, n, n)
    if need[1]:
        g_A[:] = 0.0
    if need[2]:
        g_B[:] = 0.0
    if need[3]:
        g_f[:] = 0.0
    if need[4]:
        g_C[:] = 0.0
    if need[5]:
        g_c[:] = 0.0
    # States of the sensitivity controls.
    wx[:, 0] = 0.0
    for t in range(T):
        ATt = AT[t % AT.shape[0]]
        Bt = B[t % B.shape[0]]
        for i in range(n):
            xi = wx[i, t + 1]
            xi[:] = 0.0
            _dot_acc(xi, ATt, i, wx, t, ar[0][i // 2], ar[1][i // 2])
            for b in range(m):
                for e in range(N):
                    xi[e] += Bt[i, b, e] * wu[b, t, e]
    # Terminal costates, then backward in time: the outer products at t use λ_{t+1}, wλ_{t+1}.
    for i in range(n):
        lam[i, 0] = cf[i]
        wlam[i, 0] = gx[i, T]
        _dot_acc(lam[i, 0], Cf, i, x, T, dn[0][0], n)
        _dot_acc(wlam[i, 0], Cf, i, wx, T, dn[0][0], n)
    for t in range(T - 1, -1, -1):
        At = A[t % A.shape[0]]
        Bt = B[t % B.shape[0]]
        Ct = C[t % C.shape[0]]
        ct = c[t % c.shape[0]]
        for i in range(n):
            tau[i] = x[i, t]
            wtau[i] = wx[i, t]
        for b in range(m):
            tau[n + b] = U[b, t]
            wtau[n + b] = wu[b, t]
        for i in range(d):  # C_t τ and C_t wτ (C_t symmetric: column i = row i)
            Ct_tau[i] = 0.0
            Ct_wtau[i] = 0.0
            for k in range(d):
                Cki = Ct[k, i]
                tk = tau[k]
                wk = wtau[k]
                for e in range(N):
                    Ct_tau[i, e] += Cki[e] * tk[e]
                    Ct_wtau[i, e] += Cki[e] * wk[e]
        if need[1]:
            gA = g_A[t % g_A.shape[0]]
            for i in range(n):
                for j in range(n):
                    for e in range(N):
                        gA[i, j, e] += lam[i, 0, e] * wx[j, t, e] + wlam[i, 0, e] * x[j, t, e]
        if need[2]:
            gB = g_B[t % g_B.shape[0]]
            for i in range(n):
                for b in range(m):
                    for e in range(N):
                        gB[i, b, e] += lam[i, 0, e] * wu[b, t, e] + wlam[i, 0, e] * U[b, t, e]
        if need[3]:
            gf = g_f[t % g_f.shape[0]]
            for i in range(n):
                for e in range(N):
                    gf[i, e] += wlam[i, 0, e]
        if need[4]:  # ½(wτ τᵀ + τ wτᵀ): the upper triangle, mirrored below
            gC = g_C[t % g_C.shape[0]]
            for i in range(d):
                for j in range(i, d):
                    for e in range(N):
                        gC[i, j, e] += 0.5 * (wtau[i, e] * tau[j, e] + tau[i, e] * wtau[j, e])
        if need[5]:
            gc = g_c[t % g_c.shape[0]]
            for i in range(d):
                for e in range(N):
                    gc[i, e] += wtau[i, e]
        if need[8] or need[9]:
            for b in range(m):
                r[:] = Ct_wtau[n + b]
                for e in range(N):
                    r[e] += gU[b, t, e]
                _dot_acc(r, Bt, b, wlam, 0, dn[0][0], n)
                for e in range(N):
                    if need[8]:
                        g_lo[t, b, e] = r[e] if at_lo[e, t, b] else 0.0
                    if need[9]:
                        g_hi[t, b, e] = r[e] if at_hi[e, t, b] else 0.0
        # λ_t, wλ_t from λ_{t+1}, wλ_{t+1}.
        for i in range(n):
            for e in range(N):
                lnew[i, e] = Ct_tau[i, e] + ct[i, e]
                wnew[i, e] = Ct_wtau[i, e] + gx[i, t, e]
            _dot_acc(lnew[i], At, i, lam, 0, ac[0][i // 2], ac[1][i // 2])
            _dot_acc(wnew[i], At, i, wlam, 0, ac[0][i // 2], ac[1][i // 2])
        for i in range(n):
            lam[i, 0] = lnew[i]
            wlam[i, 0] = wnew[i]
    if need[0]:
        for i in range(n):
            g_x0[i] = wlam[i, 0]
    if need[4]:
        for s in range(g_C.shape[0]):
            for i in range(d):
                for j in range(i):
                    g_C[s, i, j] = g_C[s, j, i]
    if need[6]:
        for i in range(n):
            for j in range(n):
                for e in range(N):
                    g_Cf[i, j, e] = 0.5 * (wx[i, T, e] * x[j, T, e] + x[i, T, e] * wx[j, T, e])
    if need[7]:
        for i in range(n):
            g_cf[i] = wx[i, T]
