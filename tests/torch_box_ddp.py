"""The torch Box-DDP: the tests' oracle of the package's one Box-DDP (``kcpo_gym.control.box_ddp``).

This is the batched-torch implementation of the algorithm specified in
:mod:`kcpo_gym.control.ddp`, the one that made every published file up to the mpc v1 sets and
the shipped boxddp files (their recipes record no ``solver``, or
``"kcpo_gym.control.box_ddp"``). It was retired from the package when the compiled solver
(:mod:`kcpo_gym.control.compiled_ddp`) took over every env; it lives on here, unchanged, so that
the tests can compare the two: the same flags, iterations and optimum to round-off
(``tests/test_control_ddp_oracle.py``). It parses its problem with the package's
:func:`~kcpo_gym.control.ddp.parse_ddp_args` and returns its
:class:`~kcpo_gym.control.ddp.BoxDDPResult`.

Batched torch: all elements advance together; the linearisation is one pass over all ``N·T``
(state, control) pairs (autograd, or ``jacobians``), the line search one rollout of every step
size at once.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from kcpo_gym.control.boxqp import small_box_qp
from kcpo_gym.control.ddp import BoxDDPResult, _snap, parse_ddp_args

__all__ = ["torch_box_ddp"]

_ALPHAS = tuple(2.0**-i for i in range(10))
_ARMIJO = 1e-4
_MU_MAX = 1e10
_MU_MIN = 1e-6


def _sel(t: Tensor, idx: Tensor) -> Tensor:
    """Rows ``idx`` of a tensor whose batch dim may be a broadcast 1."""
    return t if t.shape[0] == 1 else t[idx]


def _rollout(dynamics, x0: Tensor, u: Tensor) -> Tensor:
    xs = [x0]
    x = x0
    for t in range(u.shape[1]):
        x = _check_dyn_output(dynamics(x, u[:, t]), *x0.shape)
        xs.append(x)
    return torch.stack(xs, 1)


def _cost(x: Tensor, u: Tensor, C: Tensor, c: Tensor, Cf: Tensor, cf: Tensor) -> Tensor:
    """J for ``x [K, T+1, n]``, ``u [K, T, m]``; ``C [KB, TB, n+m, n+m]`` etc. → ``[K]``."""
    tau = torch.cat([x[:, :-1], u], -1)
    Ct = (C @ tau.unsqueeze(-1)).squeeze(-1)
    stage = (tau * (0.5 * Ct + c)).sum((-1, -2))
    xT = x[:, -1]
    term = (xT * (0.5 * (Cf @ xT.unsqueeze(-1)).squeeze(-1) + cf)).sum(-1)
    return stage + term


def _check_dyn_output(y: Any, K: int, n: int) -> Tensor:
    if not isinstance(y, Tensor):
        raise TypeError(f"dynamics must return a torch.Tensor, got {type(y).__name__}")
    if tuple(y.shape) != (K, n):
        raise ValueError(f"dynamics must return shape [{K},{n}], got {list(y.shape)}")
    return y


def _linearize(dynamics, x: Tensor, u: Tensor, jacobians=None) -> tuple[Tensor, Tensor]:
    """Row Jacobians of ``dynamics`` at ``x [R, n]``, ``u [R, m]`` → ``[R,n,n]``, ``[R,n,m]``.

    By ``jacobians`` when given; else by autograd: one forward and one backward pass on ``n``
    stacked copies (copy ``i`` carries output ``i``).
    """
    R, n = x.shape
    m = u.shape[1]
    if jacobians is not None:
        out = jacobians(x, u)
        if not (isinstance(out, tuple) and len(out) == 2):
            raise TypeError("jacobians must return a pair (A [K,n,n], B [K,n,m])")
        A, B = (torch.as_tensor(a, dtype=x.dtype, device=x.device) for a in out)
        if tuple(A.shape) != (R, n, n) or tuple(B.shape) != (R, n, m):
            raise ValueError(f"jacobians must return A [{R},{n},{n}] and B [{R},{n},{m}], got "
                             f"{list(A.shape)} and {list(B.shape)}")
        if not (bool(torch.isfinite(A).all()) and bool(torch.isfinite(B).all())):
            raise ValueError("jacobians returned NaN or inf")
        return A, B
    with torch.enable_grad():
        xr = x.detach().repeat(n, 1).requires_grad_(True)
        ur = u.detach().repeat(n, 1).requires_grad_(True)
        y = dynamics(xr, ur)
        _check_dyn_output(y, R * n, n)
        sel = y.view(n, R, n).diagonal(0, 0, 2)  # [R, n]: copy i, output i
        gx, gu = torch.autograd.grad(sel.sum(), (xr, ur), allow_unused=True)
    gx = torch.zeros_like(xr) if gx is None else gx
    gu = torch.zeros_like(ur) if gu is None else gu
    return gx.view(n, R, n).transpose(0, 1), gu.view(n, R, m).transpose(0, 1)


def _certificate(A: Tensor, B: Tensor, x: Tensor, u: Tensor, C: Tensor, c: Tensor, Cf: Tensor,
                 cf: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Scaled projected-gradient residual ``[K]`` of the plan ``(x [K,T+1,n], u [K,T,m])`` (module
    docstring), from the exact Jacobians ``A [K,T,n,n]``, ``B [K,T,n,m]`` along it; ``C`` is the
    true (symmetric) stage cost."""
    K, T, n, _ = A.shape
    m = B.shape[-1]
    tau = torch.cat([x[:, :-1], u], -1)
    grad_tau = ((C @ tau.unsqueeze(-1)).squeeze(-1) + c).expand(K, T, n + m)  # ∇ℓ_t
    Cx = C.expand(K, T, n + m, n + m)
    xT = x[:, -1]
    lam = (Cf @ xT.unsqueeze(-1)).squeeze(-1).expand(K, n) + cf  # λ_T
    W = Cf.expand(K, n, n)  # W_T
    g = torch.empty_like(u)
    h = torch.empty_like(u)
    for t in range(T - 1, -1, -1):
        At, Bt = A[:, t], B[:, t]
        BtT = Bt.transpose(-1, -2)
        g[:, t] = grad_tau[:, t, n:] + (BtT @ lam.unsqueeze(-1)).squeeze(-1)
        h[:, t] = Cx[:, t, n:, n:].diagonal(0, -2, -1) + ((BtT @ W) * BtT).sum(-1)
        lam = grad_tau[:, t, :n] + (At.transpose(-1, -2) @ lam.unsqueeze(-1)).squeeze(-1)
        W = Cx[:, t, :n, :n] + At.transpose(-1, -2) @ W @ At
    step = u - torch.minimum(torch.maximum(u - g / h, lo), hi)
    scale = 1.0 + torch.maximum(lo.abs(), hi.abs())
    return (step.abs() / scale).flatten(1).amax(1)


def _backward_pass(
    A: Tensor,
    B: Tensor,
    x: Tensor,
    u: Tensor,
    C: Tensor,
    c: Tensor,
    Cf: Tensor,
    cf: Tensor,
    lo: Tensor,
    hi: Tensor,
    mu: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Box-DDP backward pass on ``K`` elements.

    ``A [K,T,n,n]``, ``B [K,T,n,m]``, ``x [K,T+1,n]``, ``u [K,T,m]``; returns feed-forward
    ``k [K,T,m]``, gains ``Kg [K,T,m,n]`` and the model decrease coefficients ``dV1, dV2 [K]``
    (``ΔJ_model(α) = α dV1 + α² dV2``).
    """
    K, T, n, _ = A.shape
    m = B.shape[-1]
    F = torch.cat([A, B], -1)  # [K, T, n, n+m]
    tau = torch.cat([x[:, :-1], u], -1)
    l_tau = ((C @ tau.unsqueeze(-1)).squeeze(-1) + c).expand(K, T, n + m)  # ∇ℓ_t
    Cx = C.expand(K, T, n + m, n + m)
    xT = x[:, -1]
    Vx = (Cf @ xT.unsqueeze(-1)).squeeze(-1).expand(K, n) + cf
    Vxx = Cf.expand(K, n, n)
    dlo = lo - u
    dhi = hi - u
    eye = torch.eye(m, dtype=A.dtype, device=A.device)
    ks: list[Tensor] = [u] * T
    Ks: list[Tensor] = [u] * T
    dv1 = torch.zeros(K, dtype=A.dtype, device=A.device)
    dv2 = torch.zeros_like(dv1)
    for t in range(T - 1, -1, -1):
        Ft = F[:, t]
        FV = Ft.transpose(-1, -2) @ Vxx  # [K, n+m, n]
        Qtt = torch.baddbmm(Cx[:, t], FV, Ft)
        Qt = l_tau[:, t] + (Ft.transpose(-1, -2) @ Vx.unsqueeze(-1)).squeeze(-1)
        Quu = Qtt[:, n:, n:] + mu.view(K, 1, 1) * eye
        Qux = Qtt[:, n:, :n]
        Qu = Qt[:, n:]
        k, Kinv = small_box_qp(Quu, Qu, dlo[:, t], dhi[:, t])
        Kg = -(Kinv @ Qux)  # [K, m, n]
        ks[t], Ks[t] = k, Kg
        # V = Q-function minimised over δu (exact form for the box-QP solution).
        kQ = (Quu @ k.unsqueeze(-1)).squeeze(-1)
        dv1 = dv1 + (k * Qu).sum(-1)
        dv2 = dv2 + 0.5 * (k * kQ).sum(-1)
        g = kQ + Qu  # zero on the free set
        QuxT = Qux.transpose(-1, -2)
        Vx = (
            Qt[:, :n]
            + (QuxT @ k.unsqueeze(-1)).squeeze(-1)
            + (Kg.transpose(-1, -2) @ g.unsqueeze(-1)).squeeze(-1)
        )
        Vxx = Qtt[:, :n, :n] + QuxT @ Kg
        Vxx = 0.5 * (Vxx + Vxx.transpose(-1, -2))
    return torch.stack(ks, 1), torch.stack(Ks, 1), dv1, dv2


def _line_search(dynamics, x0, x, u, k, Kg, lo, hi, C, c, Cf, cf):
    """Roll out all step sizes at once → candidate ``(x, u, J)`` as ``[S, K, ...]``."""
    K, T, m = u.shape
    n = x0.shape[-1]
    S = len(_ALPHAS)
    al = torch.tensor(_ALPHAS, dtype=u.dtype, device=u.device).view(S, 1, 1)
    xs = [x0.unsqueeze(0).expand(S, K, n).reshape(S * K, n)]
    us = []
    xc = xs[0]
    lo_s = lo.unsqueeze(0)
    hi_s = hi.unsqueeze(0)
    for t in range(T):
        dx = xc.view(S, K, n) - x[:, t].unsqueeze(0)
        ut = (
            u[:, t].unsqueeze(0)
            + al * k[:, t].unsqueeze(0)
            + (Kg[:, t] @ dx.unsqueeze(-1)).squeeze(-1)
        )
        ut = _snap(ut, lo_s[:, :, t], hi_s[:, :, t])
        us.append(ut)
        xc = dynamics(xc, ut.reshape(S * K, m))
        xs.append(xc)
    xn = torch.stack(xs, 1).view(S, K, T + 1, n)
    un = torch.stack(us, 2)  # [S, K, T, m]
    J = _cost(
        xn.reshape(S * K, T + 1, n),
        un.reshape(S * K, T, m),
        C.repeat(S, 1, 1, 1) if C.shape[0] != 1 else C,
        c.repeat(S, 1, 1) if c.shape[0] != 1 else c,
        Cf.repeat(S, 1, 1) if Cf.shape[0] != 1 else Cf,
        cf.repeat(S, 1) if cf.shape[0] != 1 else cf,
    ).view(S, K)
    return xn, un, J


def torch_box_ddp(
    dynamics: Callable[[Tensor, Tensor], Tensor],
    x0: Tensor,
    C: Tensor,
    c: Tensor,
    u_lower: Tensor | float,
    u_upper: Tensor | float,
    horizon: int | None = None,
    C_final: Tensor | None = None,
    c_final: Tensor | None = None,
    u_init: Tensor | None = None,
    max_iter: int = 500,
    tol: float = 1e-4,
    jacobians: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]] | None = None,
    decrease_tol: float | None = None,
) -> BoxDDPResult:
    """Batched Box-DDP on nonlinear dynamics, in torch (the method: :mod:`kcpo_gym.control.ddp`).

    Args:
        dynamics: ``f(x [K, n], u [K, m]) -> [K, n]`` (torch, row-independent; differentiable
            unless ``jacobians`` is given).
        x0: ``[N, n]`` (or ``[n]``) initial states.
        C: ``[N, T, n+m, n+m]`` / ``[N, n+m, n+m]`` / ``[n+m, n+m]`` PSD stage cost, PD control
            block; ``m = C.shape[-1] − n``.
        c: ``[N, T, n+m]`` / ``[N, n+m]`` / ``[n+m]``.
        u_lower, u_upper: scalar, ``[m]``, ``[N, m]`` or ``[N, T, m]``; ``lo < hi``.
        horizon: ``T`` (needed unless an argument has a time dimension).
        C_final, c_final: terminal cost ``[N, n, n]``/``[n, n]``, ``[N, n]``/``[n]`` (default 0).
        u_init: warm start ``[N, T, m]`` / ``[T, m]`` (clipped into the box); default zeros
            (clipped).
        max_iter: cap on the steps per element (≥ 1).
        tol: tolerance of the certificate (> 0): an element is converged when its scaled
            projected-gradient residual is at most ``tol`` (module docstring).
        jacobians: optional ``(x [K, n], u [K, m]) -> (A [K, n, n], B [K, n, m])``, the
            Jacobians of ``dynamics``, used instead of autograd.
        decrease_tol: ``None`` (the residual alone certifies) or a positive bound, in cost
            units, on the decrease that one more full Box-DDP step predicts at a certified plan
            (module docstring).

    Returns:
        :class:`BoxDDPResult` (``x, u, converged, kkt_residual, active, iterations, cost``).
    """
    if not callable(dynamics):
        raise TypeError(f"dynamics must be callable, got {type(dynamics).__name__}")
    if jacobians is not None and not callable(jacobians):
        raise TypeError(f"jacobians must be callable or None, got {type(jacobians).__name__}")
    a = parse_ddp_args(x0, C, c, u_lower, u_upper, horizon, C_final, c_final, u_init,
                       max_iter, tol, decrease_tol)
    with torch.no_grad():
        return _solve(
            dynamics, jacobians, a.x0, a.u, a.C, a.Cm, a.c, a.Cf, a.cf, a.lo, a.hi, max_iter,
            a.tol, a.out_dtype, a.decrease_tol,
        )


def _solve(dynamics, jacobians, X0, U, C, Cm, c, Cf, cf, lo, hi, max_iter, tol, out_dtype,
           decrease_tol=None) -> BoxDDPResult:
    """Box-DDP iterations; ``C`` is the true stage cost, ``Cm`` the regularised model of it."""
    N, T, m = U.shape
    n = X0.shape[-1]
    dev = X0.device
    X = _rollout(dynamics, X0, U)
    if not bool(torch.isfinite(X).all()):
        raise ValueError("x0/u_init: the initial rollout of dynamics is not finite")
    J = _cost(X, U, C, c, Cf, cf)
    mu = torch.zeros(N, dtype=U.dtype, device=dev)
    done = torch.zeros(N, dtype=torch.bool, device=dev)
    conv = torch.zeros(N, dtype=torch.bool, device=dev)
    stuck = torch.zeros(N, dtype=torch.bool, device=dev)
    kkt = torch.full((N,), float("inf"), dtype=U.dtype, device=dev)
    iters = torch.zeros(N, dtype=torch.long, device=dev)
    S = len(_ALPHAS)
    al = torch.tensor(_ALPHAS, dtype=U.dtype, device=dev).view(S, 1)
    for it in range(max_iter + 1):
        idx = torch.nonzero(~done).flatten()
        K = idx.numel()
        if K == 0:
            break
        x, u, Jk, muk = X[idx], U[idx], J[idx], mu[idx]
        lok, hik = lo[idx], hi[idx]
        Ck, ck, Cfk, cfk = _sel(C, idx), _sel(c, idx), _sel(Cf, idx), _sel(cf, idx)
        A, B = _linearize(dynamics, x[:, :T].reshape(K * T, n), u.reshape(K * T, m), jacobians)
        A = A.reshape(K, T, n, n)
        B = B.reshape(K, T, n, m)
        res = _certificate(A, B, x, u, Ck, ck, Cfk, cfk, lok, hik)
        kkt[idx] = res
        certified = res <= tol
        if decrease_tol is not None and bool(certified.any()):
            # the second test (module docstring): one more full step must gain little
            cand = torch.nonzero(certified).flatten()
            ci = idx[cand]
            _, _, d1, d2 = _backward_pass(
                A[cand], B[cand], x[cand], u[cand], _sel(Cm, ci), _sel(ck, cand),
                _sel(Cfk, cand), _sel(cfk, cand), lok[cand], hik[cand],
                torch.zeros_like(muk[cand]))
            certified[cand] = -(d1 + d2) <= decrease_tol
        conv[idx] = certified
        if it == max_iter:  # the cap: the last plan was certified (or not) above
            break
        step = ~certified
        done[idx[certified]] = True
        if not bool(step.any()):
            break
        sel = torch.nonzero(step).flatten()
        idx, K = idx[sel], sel.numel()
        x, u, Jk, muk, lok, hik = x[sel], u[sel], Jk[sel], muk[sel], lok[sel], hik[sel]
        A, B = A[sel], B[sel]
        Ck, ck, Cfk, cfk = _sel(Ck, sel), _sel(ck, sel), _sel(Cfk, sel), _sel(cfk, sel)
        Cmk = _sel(Cm, idx)
        iters[idx] += 1
        k, Kg, dv1, dv2 = _backward_pass(A, B, x, u, Cmk, ck, Cfk, cfk, lok, hik, muk)
        xn, un, Jn = _line_search(dynamics, x[:, 0], x, u, k, Kg, lok, hik, Ck, ck, Cfk, cfk)
        model = al * dv1 + al * al * dv2  # ≤ 0
        ok = torch.isfinite(Jn) & (Jn <= Jk + _ARMIJO * model) & (Jn < Jk)
        Jsel = torch.where(ok, Jn, torch.full_like(Jn, float("inf")))
        best = Jsel.argmin(0)
        accept = ok.any(0)
        rows = torch.arange(K, device=dev)
        acc_idx = idx[accept]
        if acc_idx.numel():
            ba = best[accept]
            ra = rows[accept]
            X[acc_idx] = xn[ba, ra]
            U[acc_idx] = un[ba, ra]
            J[acc_idx] = Jn[ba, ra]
        mu_new = torch.where(
            accept,
            torch.where(muk / 10 < _MU_MIN, torch.zeros_like(muk), muk / 10),
            torch.clamp(muk * 10, min=_MU_MIN),
        )
        mu[idx] = mu_new
        hopeless = (~accept) & (mu_new > _MU_MAX)
        stuck[idx[hopeless]] = True
        done[idx[hopeless]] = True
    finite = torch.isfinite(X).flatten(1).all(1) & torch.isfinite(J)
    conv = conv & finite & ~stuck
    n_bad = int((~conv).sum())
    if n_bad:
        warnings.warn(
            f"torch_box_ddp: {n_bad} of {N} elements are not certified converged "
            f"({int(stuck.sum())} stuck, {n_bad - int(stuck.sum())} at max_iter={max_iter}); "
            "they keep their lowest-cost plan and are flagged in `converged`",
            RuntimeWarning,
            stacklevel=3,
        )
    active = (U == lo) | (U == hi)
    return BoxDDPResult(
        x=X.to(out_dtype),
        u=U.to(out_dtype),
        converged=conv,
        kkt_residual=kkt.to(out_dtype),
        active=active,
        iterations=iters,
        cost=J.to(out_dtype),
        stuck=stuck,
    )
