"""``box_lq``: the exact, differentiable box-constrained LQ layer.

Solves, batched over ``N`` problems::

    min_u  Σ_{t<T} ½ τ_tᵀ C_t τ_t + c_tᵀ τ_t + ½ x_Tᵀ C_f x_T + c_fᵀ x_T,    τ_t = (x_t, u_t)
    s.t.   x₀ given,  x_{t+1} = A_t x_t + B_t u_t + f_t  (t < T),  lo_t ≤ u_t ≤ hi_t.

Method
------
1. *Factor* (compiled, vectorised over the batch; :func:`kcpo_gym.control._condense.
   factored_qp`): with ``U = (u₀, …, u_{T-1})`` the problem is a box QP ``min ½UᵀHU + qᵀU``.
   A Riccati sweep eliminates ``u_{T-1}, …, u_0`` in turn; its pivots ``chol(R + BᵀPB)`` and
   gains give the exact Cholesky factor ``L`` of ``H`` in time-reversed order (``H`` itself is
   never formed), and the free response and its costate give ``q = ∇J(0)``.
   ``O(T n² (n+m) + T² n m²)`` per element, one loop over ``T`` (the recursion).
2. *Solve exactly* (:mod:`kcpo_gym.control.boxqp`): unconstrained solution from ``L``,
   primal-dual active-set iterations warm-started from the clipped solution (Schur complements
   on the active set through ``L``), a projected-Newton fallback; converged when the active sets
   are stable **and** the scaled KKT residual is below ``1e-9·(1 + max|bound|)`` (the residual
   is returned).  Agreement with an independent QP solver is within 1e-6 (tests).
3. *Differentiate implicitly* (one autograd node for the layer, :class:`_BoxLQFunction`): for
   output cotangents ``(x̄, ū)`` the backward solves the sensitivity LQ problem at the solution
   with the active set fixed (one free-set solve with the saved ``L``), takes its costates and
   the forward costates, and returns the derivatives of the Lagrangian in that direction as
   outer products: gradients w.r.t. ``x0, A, B, f, C, c, C_final, c_final`` and both bounds
   (an active control's sensitivity multiplier goes to the bound it sits on) equal the
   implicit-function-theorem derivative with the active set fixed.

Tie rule: a control at a bound is active (see :mod:`kcpo_gym.control.boxqp`), so its gradient
goes to that bound.

Precision: all computation is in float64; results are returned in the promoted dtype of the array
inputs (float32 if every tensor input is float32, float64 if any is float64).  Masks are bool.

Regularisation: ``C`` is symmetrised (``½(C + Cᵀ)``; only its symmetric part enters the cost)
and ``ε_t·I`` is added to its control block ``C_t[n:, n:]`` with ``ε_t = ρ·max(1, max|C_t|)``,
``ρ = 1e-12`` for a float64 ``C`` and ``1e-6`` for a float32 (or lower precision) ``C``
(absorbing the round-off of ``L Lᵀ`` products).  If a control block is not positive definite
after that, ``ValueError`` names ``C``.  ``C_t`` itself must be positive semidefinite (then the
condensed Hessian is positive definite); if the condensed Hessian is not positive definite,
``ValueError`` names ``C``/``C_final``.

Unconverged elements (never expected for valid input; possible only through extreme
ill-conditioning) are flagged in ``converged``, counted by :attr:`BoxLQResult.num_unconverged`
and in a ``RuntimeWarning``, hold the best feasible iterate, and receive **zero gradient** for
every input (their ``u`` and ``x`` are constants of the backward).  NaN is never returned.

The compiled kernels (numba) run on the CPU; tensors on another device are solved there and the
results moved back.
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from kcpo_gym.control import _inputs as inp
from kcpo_gym.control import _qp_kernels
from kcpo_gym.control._condense import (
    Trajectory,
    batch_last_lq,
    factored_qp,
    riccati_order,
    rollout_states,
)
from kcpo_gym.control._inputs import numpy_f64
from kcpo_gym.control.boxqp import free_solve, solve_factored

__all__ = ["box_lq", "BoxLQResult"]


class BoxLQResult(NamedTuple):
    """Result of :func:`box_lq`.

    Attributes:
        x: ``[N, T+1, n]`` states, ``x[:, 0] = x0``.
        u: ``[N, T, m]`` optimal controls (exactly inside ``[u_lower, u_upper]``).
        converged: ``[N]`` bool, KKT conditions verified.
        kkt_residual: ``[N]`` scaled KKT residual ``max |u − clip(u − g/diag(H), lo, hi)|`` of the
            condensed QP (units of ``u``).
        active: ``[N, T, m]`` bool, controls at a bound (the active set used by the backward).
    """

    x: Tensor
    u: Tensor
    converged: Tensor
    kkt_residual: Tensor
    active: Tensor

    @property
    def num_unconverged(self) -> int:
        """Number of batch elements that did not converge (they get zero gradient)."""
        return int((~self.converged).sum())


def _reg_rel(dtype: torch.dtype) -> float:
    return 1e-12 if dtype == torch.float64 else 1e-6


def prepare_cost(C: Tensor, c: Tensor | None, n: int, C_dtype: torch.dtype) -> Tensor:
    """The cost matrix the solvers use: ``½(C + Cᵀ)`` plus the documented regularisation of its
    control block (float64, no autograd; the layer's backward differentiates w.r.t. the ``C``
    given, whose symmetric part is all that enters the cost).  ``ValueError`` if a control block
    is not positive definite."""
    Cn = numpy_f64(C)
    d = Cn.shape[-1]
    Cs = np.empty(Cn.shape)
    ok = np.empty(Cn.size // (d * d), np.bool_)
    rho = _reg_rel(C_dtype)
    _qp_kernels.regularised_costs(Cn.reshape(-1, d, d), n, rho, Cs.reshape(-1, d, d), ok)
    if not ok.all():
        bad = list(np.unravel_index(int(np.flatnonzero(~ok)[0]), Cs.shape[:-2]))
        raise ValueError(
            f"C: the control block C[..., n:, n:] is not positive definite (after adding "
            f"{_reg_rel(C_dtype):g}·max(1,|C|)·I) at index {bad} (batch, time)"
        )
    return torch.from_numpy(Cs).to(C.device)


def parse_lq_args(
    x0: Any,
    A: Any,
    B: Any,
    C: Any,
    c: Any,
    u_lower: Any,
    u_upper: Any,
    f: Any,
    C_final: Any,
    c_final: Any,
    horizon: int | None,
) -> dict[str, Any]:
    """Validate and canonicalise the arguments of :func:`box_lq` (see module docstring)."""
    raw = {
        "x0": x0,
        "A": A,
        "B": B,
        "C": C,
        "c": c,
        "u_lower": u_lower,
        "u_upper": u_upper,
        "f": f,
        "C_final": C_final,
        "c_final": c_final,
    }
    for req in ("x0", "A", "B", "C", "c", "u_lower", "u_upper"):
        if raw[req] is None:
            raise TypeError(f"{req} is required, got None")
    x0t = inp.to_tensor("x0", x0)
    dev = x0t.device
    ts = {k: (inp.to_tensor(k, v, dev) if v is not None else None) for k, v in raw.items()}
    ts["x0"] = x0t
    arrays = [ts[k] for k, v in raw.items() if v is not None and hasattr(v, "dtype")]
    out_dtype = inp.result_dtype(*arrays)
    inp.check_all_finite(ts)
    if x0t.ndim not in (1, 2):
        raise ValueError(f"x0 must have shape [n] or [N,n], got {list(x0t.shape)}")
    n = x0t.shape[-1]
    Bt = ts["B"]
    if Bt.ndim < 2:
        raise ValueError(f"B must have shape [n,m], [N,n,m] or [N,T,n,m], got {list(Bt.shape)}")
    m = Bt.shape[-1]
    if m < 1:
        raise ValueError("B: the control dimension m must be >= 1")
    xb = inp.batch_vector("x0", x0t, n)
    At = inp.time_matrix("A", ts["A"], n, n)
    Bc = inp.time_matrix("B", Bt, n, m)
    Ct = inp.time_matrix("C", ts["C"], n + m, n + m)
    ct = inp.time_vector("c", ts["c"], n + m)
    ft = inp.time_vector("f", ts["f"], n) if ts["f"] is not None else None
    Cf = inp.batch_matrix("C_final", ts["C_final"], n, n) if ts["C_final"] is not None else None
    cf = inp.batch_vector("c_final", ts["c_final"], n) if ts["c_final"] is not None else None
    lo = inp.bound("u_lower", ts["u_lower"], m)
    hi = inp.bound("u_upper", ts["u_upper"], m)
    N = inp.common_batch(
        {
            "A": At,
            "B": Bc,
            "C": Ct,
            "c": ct,
            "f": ft,
            "C_final": Cf,
            "c_final": cf,
            "u_lower": lo,
            "u_upper": hi,
        },
        xb.shape[0],
    )
    T = inp.common_horizon(
        {
            "A": (At, ts["A"].ndim == 4),
            "B": (Bc, Bt.ndim == 4),
            "C": (Ct, ts["C"].ndim == 4),
            "c": (ct, ts["c"].ndim == 3),
            "f": (ft, ft is not None and ts["f"].ndim == 3),
            "u_lower": (lo, ts["u_lower"].ndim == 3),
            "u_upper": (hi, ts["u_upper"].ndim == 3),
        },
        horizon,
    )
    f64 = torch.float64
    lo64 = lo.to(f64).expand(N, T, m)
    hi64 = hi.to(f64).expand(N, T, m)
    if not (lo64.detach().cpu().numpy() < hi64.detach().cpu().numpy()).all():
        bad = torch.nonzero(~(lo64 < hi64))[0].tolist()
        raise ValueError(
            f"u_lower must be < u_upper elementwise; violated at index {bad} (batch, time, ctrl)"
        )
    Cs = prepare_cost(Ct, ct, n, ts["C"].dtype)
    if Cf is not None:
        Cfn = numpy_f64(Cf)
        Cfs = torch.from_numpy(0.5 * (Cfn + Cfn.swapaxes(-1, -2))).to(dev)
    else:
        Cfs = torch.zeros(1, n, n, dtype=f64, device=dev)
    return {
        "x0": xb.to(f64).expand(N, n),
        "A": At.to(f64),
        "B": Bc.to(f64),
        "f": ft.to(f64) if ft is not None else None,
        "C": Ct.to(f64),
        "Cs": Cs,
        "c": ct.to(f64),
        "Cf": Cf.to(f64) if Cf is not None else torch.zeros(1, n, n, dtype=f64, device=dev),
        "Cfs": Cfs,
        "cf": cf.to(f64) if cf is not None else torch.zeros(1, n, dtype=f64, device=dev),
        "lo": lo64,
        "hi": hi64,
        "N": N,
        "T": T,
        "n": n,
        "m": m,
        "dtype": out_dtype,
    }


def box_lq(
    x0: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    c: Tensor,
    u_lower: Tensor | float,
    u_upper: Tensor | float,
    f: Tensor | None = None,
    C_final: Tensor | None = None,
    c_final: Tensor | None = None,
    horizon: int | None = None,
) -> BoxLQResult:
    """Exact, differentiable box-constrained LQ solve (batched).

    Args:
        x0: ``[N, n]`` (or ``[n]``) initial states.
        A: ``[N, T, n, n]``; ``[N, n, n]`` or ``[n, n]`` = shared over time (and batch).
        B: ``[N, T, n, m]`` / ``[N, n, m]`` / ``[n, m]``.
        C: ``[N, T, n+m, n+m]`` / ``[N, n+m, n+m]`` / ``[n+m, n+m]``, positive semidefinite with a
            positive definite control block (after the documented regularisation).
        c: ``[N, T, n+m]`` / ``[N, n+m]`` / ``[n+m]``.
        u_lower, u_upper: scalar, ``[m]``, ``[N, m]`` (shared over time) or ``[N, T, m]``;
            ``lo < hi``.
        f: optional affine term, ``[N, T, n]`` / ``[N, n]`` / ``[n]`` (default 0).
        C_final: optional terminal ``[N, n, n]`` / ``[n, n]`` (default 0).
        c_final: optional terminal ``[N, n]`` / ``[n]`` (default 0).
        horizon: ``T``; required only if no argument has a time dimension.

    A size-1 batch dimension broadcasts to ``N``; a size-1 time dimension to ``T``.

    Returns:
        :class:`BoxLQResult` with ``x [N,T+1,n]``, ``u [N,T,m]``, ``converged [N]``,
        ``kkt_residual [N]``, ``active [N,T,m]``.

    Raises:
        ValueError: bad shapes, NaN/inf, ``u_lower >= u_upper``, non-positive-definite control
            block of ``C`` or non-convex problem (the message names the argument).
        TypeError: non-numeric inputs.
    """
    p = parse_lq_args(x0, A, B, C, c, u_lower, u_upper, f, C_final, c_final, horizon)
    args = (p["x0"], p["A"], p["B"], p["f"], p["C"], p["c"], p["Cf"], p["cf"], p["lo"], p["hi"])
    need_grad = torch.is_grad_enabled() and any(
        isinstance(t, Tensor) and t.requires_grad for t in args
    )
    if need_grad:
        x, U, conv, kkt, active = _BoxLQFunction.apply(*args, p["Cs"], p["Cfs"])
    else:
        x, U, conv, kkt, active = _solve(*args, p["Cs"], p["Cfs"], keep_factor=False)[:5]
    N = p["N"]
    if not bool(conv.all()):
        warnings.warn(
            f"box_lq: {int((~conv).sum())} of {N} elements did not converge (flagged in "
            "`converged`; they hold the best feasible iterate and get zero gradient)",
            RuntimeWarning,
            stacklevel=2,
        )
    dt = p["dtype"]
    return BoxLQResult(
        x=x.to(dt), u=U.to(dt), converged=conv, kkt_residual=kkt.to(dt), active=active
    )


def _solve(x0, A, B, f, C, c, Cf, cf, lo, hi, Cs, Cfs, keep_factor=True):
    """Forward solve on canonical float64 inputs (see :func:`parse_lq_args`), no autograd.

    ``Cs``, ``Cfs`` are the symmetrised (and regularised) costs the solve uses; ``C``, ``Cf``
    as given (only for the autograd signature).

    Returns ``(x [N,T+1,n], U [N,T,m], converged [N], kkt [N], active [N,T,m], at_lo, at_hi,
    L, perm)`` with ``L [N, Tm, Tm]`` the factor of the condensed Hessian in the order ``perm``
    (None unless ``keep_factor``).
    """
    N, T, m = lo.shape
    dev = x0.device
    with torch.no_grad():
        try:
            bl = batch_last_lq(x0, A, B, f, Cs, c, Cfs, cf)
            L, q = factored_qp(bl, T)
        except torch.linalg.LinAlgError as exc:
            raise ValueError(
                f"C, C_final: the condensed Hessian is not positive definite ({exc}); C_t and "
                "C_final must be positive semidefinite"
            ) from None
        perm = riccati_order(T, m)
        lo_n = numpy_f64(lo).reshape(N, T * m)
        hi_n = numpy_f64(hi).reshape(N, T * m)
        u, at_lo, at_hi, conv, kkt, Lk = solve_factored(
            L, q, lo_n, hi_n, perm, batch_last=True, keep_factor=keep_factor
        )
        U = torch.from_numpy(u).view(N, T, m).to(dev)
        x = torch.from_numpy(rollout_states(bl, u.reshape(N, T, m))).to(dev)
        masks = (at_lo | at_hi, at_lo, at_hi)
        active, at_lo, at_hi = (torch.from_numpy(a).view(N, T, m).to(dev) for a in masks)
        conv, kkt = torch.from_numpy(conv).to(dev), torch.from_numpy(kkt).to(dev)
        Lt = torch.from_numpy(Lk).to(dev) if Lk is not None else None
    return x, U, conv, kkt, active, at_lo, at_hi, Lt, perm


def _sum_to(g: Tensor, shape: torch.Size) -> Tensor:
    """Sum the broadcast (size-1 in ``shape``) leading dims of ``g`` away."""
    dims = [i for i, (a, b) in enumerate(zip(g.shape, shape)) if b == 1 and a != 1]
    return g.sum(dims, keepdim=True) if dims else g


class _BoxLQFunction(torch.autograd.Function):
    """``(x, u) = box_lq(θ)`` with the implicit-differentiation backward of the whole layer.

    Inputs are the canonical float64 tensors of :func:`parse_lq_args` (``f`` may be None).  For
    output cotangents ``(x̄, ū)`` the backward solves the sensitivity LQ problem at the solution
    with the active set fixed, ``min ½ Σ wτᵀ C wτ + ūᵀ w_u + x̄ᵀ w_x`` s.t. ``w_x₀ = 0``,
    ``w_x,t+1 = A w_x,t + B w_u,t``, ``w_u = 0`` on the active set (one free-set solve with the
    saved Cholesky factor of the condensed Hessian), takes its costates ``w_λ`` and the forward
    costates ``λ`` (``λ_T = C_f x_T + c_f``, ``λ_t = ∂J/∂x_t + A_tᵀ λ_{t+1}``), and returns the
    derivatives of the Lagrangian in the direction ``w``:
    ``∂C_t = ½(wτ_t τ_tᵀ + τ_t wτ_tᵀ)``, ``∂c_t = wτ_t``, ``∂A_t = λ_{t+1} w_x,tᵀ + w_λ,t+1 x_tᵀ``,
    ``∂B_t = λ_{t+1} w_u,tᵀ + w_λ,t+1 u_tᵀ``, ``∂f_t = w_λ,t+1``, ``∂x₀ = w_λ,0``, and for an
    active control the multiplier of the sensitivity problem goes to the bound it sits on.
    Unconverged elements get zero for every input.
    """

    @staticmethod
    def forward(ctx, x0, A, B, f, C, c, Cf, cf, lo, hi, Cs, Cfs):  # type: ignore[override]
        x, U, conv, kkt, active, at_lo, at_hi, L, perm = _solve(
            x0, A, B, f, C, c, Cf, cf, lo, hi, Cs, Cfs
        )
        ctx.save_for_backward(x0, A, B, f, Cs, c, Cfs, cf)
        ctx.L, ctx.perm = L, perm
        ctx.sol = (x, U, conv, active, at_lo, at_hi)
        ctx.shapes = [t.shape if t is not None else None for t in (x0, A, B, f, C, c, Cf, cf)]
        ctx.mark_non_differentiable(conv, kkt, active)
        return x, U, conv, kkt, active

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gx, gU, _gc, _gk, _ga):  # type: ignore[override]
        x0, A, B, f, C, c, Cf, cf = ctx.saved_tensors  # (C, Cf: the symmetrised costs)
        x, U, conv, active, at_lo, at_hi = ctx.sol
        sh, need = ctx.shapes, ctx.needs_input_grad
        N, T, m = U.shape
        n = x.shape[-1]
        traj = Trajectory(A, B, N, T)
        ok = conv.to(x.dtype).view(N, 1, 1)
        # (Products also make stride-0 cotangents such as those of x.sum() contiguous, on which
        # batched matmul would fall back to a loop over matrices.)
        gx = x.new_zeros(N, T + 1, n) if gx is None else gx * ok
        gU = U.new_zeros(N, T, m) if gU is None else gU * ok
        # Sensitivity problem: w_u = −H_FF⁻¹ (ū + Gᵀ x̄)_F, zero on the active set.
        gtot = (gU + traj.adj(gx[:, 1:])).reshape(N, T * m)
        wu = -free_solve(ctx.L, gtot, active.reshape(N, T * m), ctx.perm).view(N, T, m)
        wx = traj.response(wu)  # [N, T+1, n], wx[:, 0] = 0
        # τ_t = (x_t, u_t) of the solution and of w, t < T, stacked on the last axis.
        tau = torch.stack([torch.cat([x[:, :T], U], -1), torch.cat([wx[:, :T], wu], -1)], -1)
        if C.shape[1] == 1:  # shared over time: one bmm over (t, k)
            Ctau = torch.bmm(C[:, 0].expand(N, n + m, n + m),
                             tau.permute(0, 2, 1, 3).reshape(N, n + m, 2 * T))
            Ctau = Ctau.view(N, n + m, T, 2).transpose(1, 2)  # [N, T, n+m, 2] (C symmetric)
        else:
            Ctau = C.expand(N, T, n + m, n + m) @ tau
        xT = torch.stack([x[:, T], wx[:, T]], -1)  # [N, n, 2]
        CfxT = torch.bmm(Cf.expand(N, n, n), xT)
        # ∂J/∂x_t of the problem (col 0) and of the sensitivity objective (col 1), t = 0..T.
        v = torch.cat([Ctau[:, :, :n], CfxT.unsqueeze(1)], 1)
        v[..., 0] += torch.cat([c[..., :n].expand(N, T, n), cf.expand(N, n).unsqueeze(1)], 1)
        v[..., 1] += gx
        lam = traj.costates(v)  # [N, T+1, n, 2]: (λ, w_λ)
        lam1 = lam[:, 1:]  # at t+1 for t < T
        grads: list[Tensor | None] = [None] * 12
        if need[0]:
            grads[0] = _sum_to(lam[:, 0, :, 1], sh[0])
        if need[1]:  # ∂A_t = λ_{t+1} w_x,tᵀ + w_λ,t+1 x_tᵀ
            grads[1] = _outer(lam1, torch.stack([wx[:, :T], x[:, :T]], -1), sh[1])
        if need[2]:  # ∂B_t = λ_{t+1} w_u,tᵀ + w_λ,t+1 u_tᵀ
            grads[2] = _outer(lam1, torch.stack([wu, U], -1), sh[2])
        if need[3]:  # ∂f_t = w_λ,t+1
            grads[3] = _sum_time(lam1[..., 1], sh[3])
        if need[4]:  # ∂C_t = ½(wτ τᵀ + τ wτᵀ)
            g = _outer(tau[..., 1:], tau[..., :1], sh[4])
            grads[4] = 0.5 * (g + g.transpose(-1, -2))
        if need[5]:
            grads[5] = _sum_time(tau[..., 1], sh[5])
        if need[6]:
            g = wx[:, T].unsqueeze(-1) * x[:, T].unsqueeze(-2)
            grads[6] = _sum_to(0.5 * (g + g.transpose(-1, -2)), sh[6])
        if need[7]:
            grads[7] = _sum_to(wx[:, T], sh[7])
        if need[8] or need[9]:
            # Multipliers of the sensitivity problem on the active controls, (H w + ū + Gᵀx̄)_A.
            Bt = B.expand(N, T, n, m).transpose(-1, -2)
            r = Ctau[:, :, n:, 1] + gU + (Bt @ lam1[..., 1:]).squeeze(-1)
            grads[8] = r * at_lo.to(r.dtype) if need[8] else None
            grads[9] = r * at_hi.to(r.dtype) if need[9] else None
        return tuple(grads)


def _sum_time(g: Tensor, shape: torch.Size) -> Tensor:
    """``g [N, T, ...]`` reduced to a canonical ``[NB, TB, ...]`` shape."""
    if shape[1] == 1:
        g = g.sum(1, keepdim=True)
    return _sum_to(g, shape)


def _outer(a: Tensor, b: Tensor, shape: torch.Size) -> Tensor:
    """``Σ_k a[..., k] ⊗ b[..., k]`` for ``a [N, T, p, k]``, ``b [N, T, q, k]``, reduced to
    the canonical ``[NB, TB, p, q]`` shape (shared over time: one matmul over ``(t, k)``)."""
    N, T, p, k = a.shape
    q = b.shape[2]
    if shape[1] == 1:
        g = torch.bmm(
            a.transpose(1, 2).reshape(N, p, T * k).contiguous(),
            b.permute(0, 1, 3, 2).reshape(N, T * k, q).contiguous(),
        ).unsqueeze(1)
    else:
        g = a @ b.transpose(-1, -2)
    return _sum_to(g, shape)
