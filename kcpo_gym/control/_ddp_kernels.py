"""Compiled kernels of the compiled Box-DDP (numba, CPU, float64; internal).

One Box-DDP solve per batch element, each with its own data, state and stopping test: the loop
over the batch is outside, and everything inside is the algorithm of
:mod:`kcpo_gym.control.ddp` on small dense arrays (its module docstring is the specification:
the linearisation, the certificate, the Gauss–Newton backward pass with the exact box QP per
step, the parallel line search over ``α ∈ {1, ½, …, 2⁻⁹}``, the Levenberg–Marquardt ``μ``
schedule and the stop rules). The dynamics enter as two first-class function values, ``step``
and ``step_jac`` (numba ``cfunc``\\ s of the signatures in :mod:`kcpo_gym.envs.compiled`), so
these kernels are compiled once (and cached on disk) for every env.

No fast-math flag is set: every floating operation is IEEE in its written order, so an
element's answer is the same bits whether it is solved alone, in a batch or on any thread.

numba's on-disk cache keys a function on its own file only: after an edit of
:mod:`kcpo_gym.control._qp_kernels` (whose box-QP kernels the ``m > 2`` step calls), delete the
cached ``_ddp_kernels`` entries in ``__pycache__`` (or touch this file).

Array layout (C-contiguous float64 unless stated): ``x0 [N, n]``; ``U [N, T, m]`` (in: the
snapped initial plan, out: the plan); ``C``/``Cm`` the true and the regularised stage cost
``[NC, TC, d, d]`` (``d = n + m``; ``NC``/``TC`` 1 when shared over the batch/time); ``c [Nc,
Tc, d]``; ``Cf [NF, n, n]``, ``cf [Nf, n]``; ``lo, hi [N, T, m]``. Outputs: ``X [N, T+1, n]``,
``J [N]``, ``kkt [N]``, ``iters [N]`` int64, ``flags [N, 3]`` bool (converged, stuck,
initial rollout not finite). :func:`solve_kernel` solves the rows it is given and releases the
GIL: :mod:`kcpo_gym.control.compiled_ddp` deals the rows of a batch to threads.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from kcpo_gym.control import _qp_kernels

_S = 10  # line-search step sizes 2^-s, s < _S
_ARMIJO = 1e-4
_MU_MAX = 1e10
_MU_MIN = 1e-6
_QP_TOL_U = 1e-10  # boxqp._TOL_U
_QP_TOL_KKT = 1e-9  # boxqp._TOL_KKT
_QP_PDAS_MAX_ITER = 12  # boxqp.PDAS_MAX_ITER
_QP_PN_MAX_ITER = 200  # boxqp.PN_MAX_ITER


@njit(cache=True, error_model="numpy")
def _snap(v, lo, hi):  # pragma: no cover - compiled
    """ddp._snap on one control: clip (NaN stays NaN), then onto a bound within 1e-10·s."""
    if v < lo:
        v = lo
    if v > hi:
        v = hi
    tol = 1e-10 * (1.0 + max(abs(lo), abs(hi)))
    if v <= lo + tol:
        return lo
    if v >= hi - tol:
        return hi
    return v


@njit(cache=True, error_model="numpy")
def _rollout(step, x0, u, x, T):  # pragma: no cover - compiled
    x[0, :] = x0
    for t in range(T):
        step(x[t], u[t], x[t + 1])


@njit(cache=True, error_model="numpy")
def _cost(x, u, C, c, Cf, cf, tau, T, n, m):  # pragma: no cover - compiled
    """J of the plan; ``C [TC, d, d]``, ``c [Tc, d]`` (one element's), ``Cf [n, n]``, ``cf [n]``."""
    d = n + m
    J = 0.0
    for t in range(T):
        Ct = C[t if C.shape[0] > 1 else 0]
        ct = c[t if c.shape[0] > 1 else 0]
        for a in range(n):
            tau[a] = x[t, a]
        for a in range(m):
            tau[n + a] = u[t, a]
        for a in range(d):
            s = 0.0
            for b in range(d):
                s += Ct[a, b] * tau[b]
            J += tau[a] * (0.5 * s + ct[a])
    for a in range(n):
        s = 0.0
        for b in range(n):
            s += Cf[a, b] * x[T, b]
        J += x[T, a] * (0.5 * s + cf[a])
    return J


@njit(cache=True, error_model="numpy")
def _linearize(step_jac, x, u, A, B, scratch, T):  # pragma: no cover - compiled
    for t in range(T):
        step_jac(x[t], u[t], scratch, A[t], B[t])


@njit(cache=True, error_model="numpy")
def _certificate(A, B, x, u, C, c, Cf, cf, lo, hi, g, h, lam, lam2, W, W2, AW, tau, T, n, m
                 ):  # pragma: no cover - compiled
    """ddp._certificate for one element: the scaled projected-gradient residual (NaN if any
    term is NaN)."""
    d = n + m
    for a in range(n):
        s = 0.0
        for b in range(n):
            s += Cf[a, b] * x[T, b]
        lam[a] = s + cf[a]
        for b in range(n):
            W[a, b] = Cf[a, b]
    for t in range(T - 1, -1, -1):
        Ct = C[t if C.shape[0] > 1 else 0]
        ct = c[t if c.shape[0] > 1 else 0]
        At, Bt = A[t], B[t]
        for a in range(n):
            tau[a] = x[t, a]
        for a in range(m):
            tau[n + a] = u[t, a]
        # g_t = ∇_u ℓ + Bᵀλ;  h_t = diag(C_uu) + diag(Bᵀ W B)
        for j in range(m):
            s = 0.0
            for b in range(d):
                s += Ct[n + j, b] * tau[b]
            gs = s + ct[n + j]
            s2 = 0.0
            for a in range(n):
                s2 += Bt[a, j] * lam[a]
            g[t, j] = gs + s2
            hs = 0.0
            for a in range(n):
                wb = 0.0
                for b in range(n):
                    wb += W[a, b] * Bt[b, j]
                hs += Bt[a, j] * wb
            h[t, j] = Ct[n + j, n + j] + hs
        # λ ← ∇_x ℓ + Aᵀλ;  W ← C_xx + Aᵀ W A
        for a in range(n):
            s = 0.0
            for b in range(d):
                s += Ct[a, b] * tau[b]
            gs = s + ct[a]
            s2 = 0.0
            for b in range(n):
                s2 += At[b, a] * lam[b]
            lam2[a] = gs + s2
        for a in range(n):
            lam[a] = lam2[a]
        for a in range(n):  # AW = Aᵀ W
            for b in range(n):
                s = 0.0
                for k in range(n):
                    s += At[k, a] * W[k, b]
                AW[a, b] = s
        for a in range(n):
            for b in range(n):
                s = 0.0
                for k in range(n):
                    s += AW[a, k] * At[k, b]
                W2[a, b] = Ct[a, b] + s
        for a in range(n):
            for b in range(n):
                W[a, b] = W2[a, b]
    res = 0.0
    for t in range(T):
        for j in range(m):
            uu, lj, hj = u[t, j], lo[t, j], hi[t, j]
            v = uu - g[t, j] / h[t, j]
            if v < lj:
                v = lj
            if v > hj:
                v = hj
            r = abs(uu - v) / (1.0 + max(abs(lj), abs(hj)))
            if r != r:
                return np.nan
            if r > res:
                res = r
    return res


@njit(cache=True, error_model="numpy")
def _qp1(Quu, Qu, lo, hi, k, Kinv):  # pragma: no cover - compiled
    a = Quu[0, 0]
    d0 = -Qu[0] / a
    free = d0 > lo[0] and d0 < hi[0]
    dd = d0
    if dd < lo[0]:
        dd = lo[0]
    if dd > hi[0]:
        dd = hi[0]
    k[0] = dd
    Kinv[0, 0] = (1.0 if free else 0.0) / a


@njit(cache=True, error_model="numpy")
def _qp2(Quu, Qu, lo, hi, k, Kinv, c0, c1):  # pragma: no cover - compiled
    """boxqp.small_box_qp for m = 2: the best feasible of the nine candidate active sets."""
    a, b, dd = Quu[0, 0], 0.5 * (Quu[0, 1] + Quu[1, 0]), Quu[1, 1]
    g0, g1 = Qu[0], Qu[1]
    l0, l1, h0, h1 = lo[0], lo[1], hi[0], hi[1]
    det = a * dd - b * b
    c0[0], c1[0] = (b * g1 - dd * g0) / det, (b * g0 - a * g1) / det
    c0[1], c1[1] = -(g0 + b * l1) / a, l1
    c0[2], c1[2] = -(g0 + b * h1) / a, h1
    c0[3], c1[3] = l0, -(g1 + b * l0) / dd
    c0[4], c1[4] = h0, -(g1 + b * h0) / dd
    c0[5], c1[5] = l0, l1
    c0[6], c1[6] = l0, h1
    c0[7], c1[7] = h0, l1
    c0[8], c1[8] = h0, h1
    tol0 = 1e-12 * (1.0 + abs(h0) + abs(l0))
    tol1 = 1e-12 * (1.0 + abs(h1) + abs(l1))
    best = 0
    bestJ = np.inf
    for s in range(9):
        x0, x1 = c0[s], c1[s]
        feas = (x0 >= l0 - tol0) and (x0 <= h0 + tol0) and (x1 >= l1 - tol1) \
            and (x1 <= h1 + tol1)
        if feas:
            J = 0.5 * (a * x0 * x0 + 2 * b * x0 * x1 + dd * x1 * x1) + g0 * x0 + g1 * x1
        else:
            J = np.inf
        if J != J:  # torch's argmin takes the first NaN
            best = s
            break
        if s == 0 or J < bestJ:  # the first minimum, as torch's argmin
            best = s
            bestJ = J
    v0, v1 = c0[best], c1[best]
    if v0 < l0:
        v0 = l0
    if v0 > h0:
        v0 = h0
    if v1 < l1:
        v1 = l1
    if v1 > h1:
        v1 = h1
    k[0], k[1] = v0, v1
    both = (1.0 if best == 0 else 0.0) / det
    only0 = (1.0 if (best == 1 or best == 2) else 0.0) / a
    only1 = (1.0 if (best == 3 or best == 4) else 0.0) / dd
    Kinv[0, 0] = both * dd + only0
    Kinv[0, 1] = -both * b
    Kinv[1, 0] = -both * b
    Kinv[1, 1] = both * a + only1


@njit(cache=True, error_model="numpy")
def _qp_general(Quu, Qu, lo, hi, k, Kinv):  # pragma: no cover - compiled
    """boxqp.small_box_qp for m > 2: the exact box QP of :mod:`kcpo_gym.control.boxqp` (PDAS,
    then projected Newton where it fails), Kinv the inverse of the free block."""
    m = Qu.shape[0]
    idx = np.arange(m)
    L = np.zeros((1, m, m))
    if not _qp_kernels._chol(Quu, L[0], idx, m):
        for j in range(m):
            k[j] = np.nan
            for i in range(m):
                Kinv[i, j] = np.nan
        return
    q = Qu.reshape(1, m).copy()
    lo2 = lo.reshape(1, m).copy()
    hi2 = hi.reshape(1, m).copy()
    u = np.empty((1, m))
    at_lo = np.empty((1, m), np.bool_)
    at_hi = np.empty((1, m), np.bool_)
    kkt = np.empty(1)
    Z = np.empty((0, _qp_kernels._SCHUR_MAX, m))
    count = np.empty(0, np.int64)
    _qp_kernels.pdas_kernel(L, False, idx, q, lo2, hi2, _QP_TOL_U, _QP_TOL_KKT,
                            _QP_PDAS_MAX_ITER, u, at_lo, at_hi, kkt, Z, count)
    if not kkt[0] <= _QP_TOL_KKT:
        H = np.empty((1, m, m))
        _qp_kernels.gram_kernel(L, H)
        for j in range(m):
            if not np.isfinite(u[0, j]):
                u[0, j] = 0.5 * (lo2[0, j] + hi2[0, j])
        _qp_kernels.projected_newton_kernel(H, q, lo2, hi2, u, _QP_TOL_KKT, _QP_PN_MAX_ITER)
        st = np.empty((1, m), np.int8)
        _qp_kernels.finish_kernel(H, q, lo2, hi2, u, st, kkt, _QP_TOL_U)
        finite = np.isfinite(kkt[0])
        for j in range(m):
            if not finite:
                u[0, j] = 0.5 * (lo2[0, j] + hi2[0, j])
            at_lo[0, j] = st[0, j] < 0
            at_hi[0, j] = st[0, j] > 0
    # Kinv = (Quu_FF)⁻¹ on the free set, zero elsewhere (Gauss–Jordan on the free block)
    free = np.empty(m, np.int64)
    f = 0
    for j in range(m):
        k[j] = u[0, j]
        if not (at_lo[0, j] or at_hi[0, j]):
            free[f] = j
            f += 1
    M = np.zeros((f, 2 * f))
    for i in range(f):
        for j in range(f):
            M[i, j] = Quu[free[i], free[j]]
        M[i, f + i] = 1.0
    for col in range(f):
        piv = col
        for r in range(col + 1, f):
            if abs(M[r, col]) > abs(M[piv, col]):
                piv = r
        if piv != col:
            for j in range(2 * f):
                M[col, j], M[piv, j] = M[piv, j], M[col, j]
        p = M[col, col]
        for j in range(2 * f):
            M[col, j] /= p
        for r in range(f):
            if r != col:
                fac = M[r, col]
                for j in range(2 * f):
                    M[r, j] -= fac * M[col, j]
    for i in range(m):
        for j in range(m):
            Kinv[i, j] = 0.0
    for i in range(f):
        for j in range(f):
            Kinv[free[i], free[j]] = M[i, f + j]


@njit(cache=True, error_model="numpy")
def _backward(A, B, x, u, C, c, Cf, cf, lo, hi, mu, kff, Kg, Vx, Vx2, Vxx, Vxx2, Qtt, Qt, FV,
              Quu, Qu, dlo, dhi, kt, Kinv, kQ, gq, tau, c0, c1, T, n, m
              ):  # pragma: no cover - compiled
    """ddp._backward_pass for one element (``C`` the regularised model cost); fills ``kff [T,
    m]``, ``Kg [T, m, n]``; returns ``(dV1, dV2)``."""
    d = n + m
    for a in range(n):
        s = 0.0
        for b in range(n):
            s += Cf[a, b] * x[T, b]
        Vx[a] = s + cf[a]
        for b in range(n):
            Vxx[a, b] = Cf[a, b]
    dv1 = 0.0
    dv2 = 0.0
    for t in range(T - 1, -1, -1):
        Ct = C[t if C.shape[0] > 1 else 0]
        ct = c[t if c.shape[0] > 1 else 0]
        At, Bt = A[t], B[t]
        for a in range(n):
            tau[a] = x[t, a]
        for a in range(m):
            tau[n + a] = u[t, a]
        # FV = Fᵀ Vxx [d, n], F = [A B]
        for a in range(d):
            for b in range(n):
                s = 0.0
                for k in range(n):
                    fka = At[k, a] if a < n else Bt[k, a - n]
                    s += fka * Vxx[k, b]
                FV[a, b] = s
        # Qtt = C + FV F;  Qt = (C τ + c) + Fᵀ Vx
        for a in range(d):
            for b in range(d):
                s = 0.0
                for k in range(n):
                    fkb = At[k, b] if b < n else Bt[k, b - n]
                    s += FV[a, k] * fkb
                Qtt[a, b] = Ct[a, b] + s
            s = 0.0
            for b in range(d):
                s += Ct[a, b] * tau[b]
            lt = s + ct[a]
            s2 = 0.0
            for k in range(n):
                fka = At[k, a] if a < n else Bt[k, a - n]
                s2 += fka * Vx[k]
            Qt[a] = lt + s2
        for i in range(m):
            for j in range(m):
                Quu[i, j] = Qtt[n + i, n + j] + (mu if i == j else 0.0)
            Qu[i] = Qt[n + i]
            dlo[i] = lo[t, i] - u[t, i]
            dhi[i] = hi[t, i] - u[t, i]
        if m == 1:
            _qp1(Quu, Qu, dlo, dhi, kt, Kinv)
        elif m == 2:
            _qp2(Quu, Qu, dlo, dhi, kt, Kinv, c0, c1)
        else:
            _qp_general(Quu, Qu, dlo, dhi, kt, Kinv)
        # Kg = −Kinv Qux
        for i in range(m):
            kff[t, i] = kt[i]
            for b in range(n):
                s = 0.0
                for j in range(m):
                    s += Kinv[i, j] * Qtt[n + j, b]
                Kg[t, i, b] = -s
        s1 = 0.0
        s2 = 0.0
        for i in range(m):
            s = 0.0
            for j in range(m):
                s += Quu[i, j] * kt[j]
            kQ[i] = s
            s1 += kt[i] * Qu[i]
            s2 += kt[i] * kQ[i]
            gq[i] = kQ[i] + Qu[i]
        dv1 = dv1 + s1
        dv2 = dv2 + 0.5 * s2
        # Vx = Qx + Quxᵀ k + Kgᵀ g;  Vxx = sym(Qxx + Quxᵀ Kg)
        for a in range(n):
            s = 0.0
            for i in range(m):
                s += Qtt[n + i, a] * kt[i]
            s2 = 0.0
            for i in range(m):
                s2 += Kg[t, i, a] * gq[i]
            Vx2[a] = Qt[a] + s + s2
        for a in range(n):
            Vx[a] = Vx2[a]
            for b in range(n):
                s = 0.0
                for i in range(m):
                    s += Qtt[n + i, a] * Kg[t, i, b]
                Vxx2[a, b] = Qtt[a, b] + s
        for a in range(n):
            for b in range(n):
                Vxx[a, b] = 0.5 * (Vxx2[a, b] + Vxx2[b, a])
    return dv1, dv2


@njit(cache=True, error_model="numpy")
def _solve_one(step, step_jac, x0, U, C, Cm, c, Cf, cf, lo, hi, max_iter, tol, use_decrease,
               decrease_tol, X, T, n, m):  # pragma: no cover - compiled
    """Box-DDP on one element (``C``, ``Cm``, ``c`` its own ``[TC, d, d]``/``[Tc, d]`` slices);
    ``U [T, m]`` in/out, ``X [T+1, n]`` out. Returns ``(J, kkt, iters, conv, stuck, bad)``."""
    d = n + m
    S = _S
    A = np.empty((T, n, n))
    B = np.empty((T, n, m))
    kff = np.empty((T, m))
    Kg = np.empty((T, m, n))
    g = np.empty((T, m))
    h = np.empty((T, m))
    xs = np.empty((S, T + 1, n))
    us = np.empty((S, T, m))
    Jn = np.empty(S)
    scratch = np.empty(n)
    lam = np.empty(n)
    lam2 = np.empty(n)
    W = np.empty((n, n))
    W2 = np.empty((n, n))
    AW = np.empty((n, n))
    tau = np.empty(d)
    Vx2 = np.empty(n)
    Vxx2 = np.empty((n, n))
    Qtt = np.empty((d, d))
    Qt = np.empty(d)
    FV = np.empty((d, n))
    Quu = np.empty((m, m))
    Qu = np.empty(m)
    dlo = np.empty(m)
    dhi = np.empty(m)
    kt = np.empty(m)
    Kinv = np.empty((m, m))
    kQ = np.empty(m)
    gq = np.empty(m)
    c0 = np.empty(9)
    c1 = np.empty(9)
    ut = np.empty(m)

    _rollout(step, x0, U, X, T)
    for t in range(T + 1):
        for a in range(n):
            if not np.isfinite(X[t, a]):
                return np.inf, np.inf, 0, False, False, True
    J = _cost(X, U, C, c, Cf, cf, tau, T, n, m)
    mu = 0.0
    conv = False
    stuck = False
    kkt = np.inf
    iters = 0
    for it in range(max_iter + 1):
        _linearize(step_jac, X, U, A, B, scratch, T)
        kkt = _certificate(A, B, X, U, C, c, Cf, cf, lo, hi, g, h, lam, lam2, W, W2, AW, tau,
                           T, n, m)
        certified = kkt <= tol
        if use_decrease and certified:
            d1, d2 = _backward(A, B, X, U, Cm, c, Cf, cf, lo, hi, 0.0, kff, Kg, lam, Vx2, W,
                               Vxx2, Qtt, Qt, FV, Quu, Qu, dlo, dhi, kt, Kinv, kQ, gq, tau, c0,
                               c1, T, n, m)
            certified = -(d1 + d2) <= decrease_tol
        conv = certified
        if it == max_iter or certified:
            break
        iters += 1
        dv1, dv2 = _backward(A, B, X, U, Cm, c, Cf, cf, lo, hi, mu, kff, Kg, lam, Vx2, W, Vxx2,
                             Qtt, Qt, FV, Quu, Qu, dlo, dhi, kt, Kinv, kQ, gq, tau, c0, c1, T, n,
                             m)
        # parallel line search: every step size rolled out, the cheapest Armijo one taken
        best = -1
        bestJ = np.inf
        for s in range(S):
            al = 2.0 ** -s
            xc = xs[s]
            uc = us[s]
            xc[0, :] = x0
            for t in range(T):
                for i in range(m):
                    v = U[t, i] + al * kff[t, i]
                    s2 = 0.0
                    for b in range(n):
                        s2 += Kg[t, i, b] * (xc[t, b] - X[t, b])
                    ut[i] = _snap(v + s2, lo[t, i], hi[t, i])
                    uc[t, i] = ut[i]
                step(xc[t], uc[t], xc[t + 1])
            Jn[s] = _cost(xc, uc, C, c, Cf, cf, tau, T, n, m)
            model = al * dv1 + al * al * dv2
            ok = np.isfinite(Jn[s]) and Jn[s] <= J + _ARMIJO * model and Jn[s] < J
            if ok and (best < 0 or Jn[s] < bestJ):
                best = s
                bestJ = Jn[s]
        if best >= 0:
            X[:, :] = xs[best]
            U[:, :] = us[best]
            J = Jn[best]
            mu = 0.0 if mu / 10 < _MU_MIN else mu / 10
        else:
            mu = max(mu * 10, _MU_MIN)
            if mu > _MU_MAX:
                stuck = True
                break
    finite = np.isfinite(J)
    for t in range(T + 1):
        for a in range(n):
            if not np.isfinite(X[t, a]):
                finite = False
    conv = conv and finite and not stuck
    return J, kkt, iters, conv, stuck, False


@njit(cache=True, error_model="numpy")
def _element(step, step_jac, e, x0, U, C, Cm, c, Cf, cf, lo, hi, max_iter, tol, use_decrease,
             decrease_tol, X, J, kkt, iters, flags):  # pragma: no cover - compiled
    T, m = U.shape[1], U.shape[2]
    n = x0.shape[1]
    iC = e if C.shape[0] > 1 else 0
    ic = e if c.shape[0] > 1 else 0
    iF = e if Cf.shape[0] > 1 else 0
    iff = e if cf.shape[0] > 1 else 0
    Je, ke, it, cv, st, bad = _solve_one(step, step_jac, x0[e], U[e], C[iC], Cm[iC], c[ic],
                                         Cf[iF], cf[iff], lo[e], hi[e], max_iter, tol,
                                         use_decrease, decrease_tol, X[e], T, n, m)
    J[e] = Je
    kkt[e] = ke
    iters[e] = it
    flags[e, 0] = cv
    flags[e, 1] = st
    flags[e, 2] = bad


@njit(cache=True, nogil=True, error_model="numpy")
def solve_kernel(step, step_jac, rows, x0, U, C, Cm, c, Cf, cf, lo, hi, max_iter, tol,
                 use_decrease, decrease_tol, X, J, kkt, iters, flags):  # pragma: no cover
    """The elements ``rows`` (int64) in turn (module docstring for the layout); releases the GIL,
    so that threads may solve disjoint rows at once."""
    for r in range(rows.shape[0]):
        _element(step, step_jac, rows[r], x0, U, C, Cm, c, Cf, cf, lo, hi, max_iter, tol,
                 use_decrease, decrease_tol, X, J, kkt, iters, flags)
