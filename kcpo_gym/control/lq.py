"""``box_lq``: the exact, differentiable box-constrained LQ layer.

Solves, batched over ``N`` problems::

    min_u  Σ_{t<T} ½ τ_tᵀ C_t τ_t + c_tᵀ τ_t + ½ x_Tᵀ C_f x_T + c_fᵀ x_T,    τ_t = (x_t, u_t)
    s.t.   x₀ given,  x_{t+1} = A_t x_t + B_t u_t + f_t  (t < T),  lo_t ≤ u_t ≤ hi_t.

Method
------
1. *Condense* (no autograd): ``x = x̄ + G U`` with ``U = (u₀, …, u_{T-1})``, so the problem is a box
   QP ``min ½UᵀHU + qᵀU`` with ``H [N, Tm, Tm]`` from a ``T``-step backward recursion and
   ``q = ∇J(0)`` from the adjoint of ``G`` (:mod:`kcpo_gym.control._condense`; time-invariant
   ``A, B`` use ``A^j B`` by doubling and no Python loop over ``T`` except the recursion).
2. *Solve exactly* (:mod:`kcpo_gym.control.boxqp`): Cholesky of ``H``, unconstrained solution,
   primal-dual active-set iterations warm-started from the clipped solution, a projected-Newton
   fallback; converged when the active sets are stable **and** the scaled KKT residual is below
   ``1e-9·(1 + max|bound|)`` (the residual is returned).  Agreement with an independent QP
   solver is within 1e-6 (tests).
3. *Differentiate implicitly*: ``u = u_sub + c`` where ``u_sub`` is the solution with its active
   controls replaced by the (differentiable) bounds and ``c`` is a zero-valued correction whose
   backward applies ``−H_FF⁻¹`` to ``∇_F J(u_sub; θ)`` (:class:`~kcpo_gym.control.boxqp.
   ImplicitCorrection`).  ``∇J`` and the returned states ``x = x̄ + G u`` are written with
   differentiable torch ops in ``θ = (x0, A, B, f, C, c, C_final, c_final)``, so gradients w.r.t.
   all of them and the bounds equal the implicit-function-theorem derivative with the active set
   fixed; the autograd graph holds only O(T) vector work, never the condensed matrix.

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
and in a ``RuntimeWarning``, hold the best feasible iterate, and receive **zero gradient**
(detached: ``u`` is constant for them, ``x`` is the rollout of that ``u``).  NaN is never
returned.
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import torch
from torch import Tensor

from kcpo_gym.control import _inputs as inp
from kcpo_gym.control._condense import Trajectory, cost_gradient, hessian
from kcpo_gym.control.boxqp import ImplicitCorrection, solve_box_qp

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


class _ContiguousGrad(torch.autograd.Function):
    """Identity whose backward makes the incoming gradient contiguous.

    Losses such as ``x.sum()`` send stride-0 (expanded) gradients, on which torch's batched
    matmul falls back to a per-matrix loop; one small copy here avoids that downstream.
    """

    @staticmethod
    def forward(ctx, x):  # type: ignore[override]
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):  # type: ignore[override]
        return g.contiguous()


def _reg_rel(dtype: torch.dtype) -> float:
    return 1e-12 if dtype == torch.float64 else 1e-6


def prepare_cost(C: Tensor, c: Tensor, n: int, C_dtype: torch.dtype) -> Tensor:
    """Symmetrise ``C`` and add the documented regularisation to its control block; check PD."""
    C = 0.5 * (C + C.transpose(-1, -2))
    eps = _reg_rel(C_dtype) * C.detach().abs().amax((-1, -2)).clamp(min=1.0)
    C.diagonal(0, -2, -1)[..., n:].add_(eps.unsqueeze(-1))
    R = C[..., n:, n:].detach()
    _, info = torch.linalg.cholesky_ex(R)
    if bool((info != 0).any()):
        bad = torch.nonzero(info != 0)[0].tolist()
        raise ValueError(
            f"C: the control block C[..., n:, n:] is not positive definite (after adding "
            f"{_reg_rel(C_dtype):g}·max(1,|C|)·I) at index {bad} (batch, time)"
        )
    return C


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
    if not bool((lo64 < hi64).all()):
        bad = torch.nonzero(~(lo64 < hi64))[0].tolist()
        raise ValueError(
            f"u_lower must be < u_upper elementwise; violated at index {bad} (batch, time, ctrl)"
        )
    Cr = prepare_cost(Ct.to(f64), ct, n, ts["C"].dtype)
    return {
        "x0": xb.to(f64).expand(N, n),
        "A": At.to(f64),
        "B": Bc.to(f64),
        "f": ft.to(f64) if ft is not None else None,
        "C": Cr,
        "c": ct.to(f64),
        "Cf": (0.5 * (Cf + Cf.transpose(-1, -2))).to(f64)
        if Cf is not None
        else torch.zeros(1, n, n, dtype=f64, device=dev),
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
    N, T, m = p["N"], p["T"], p["m"]
    Cr, cr, Cf, cf = p["C"], p["c"], p["Cf"], p["cf"]
    lo = p["lo"]
    hi = p["hi"]
    need_grad = torch.is_grad_enabled() and any(
        isinstance(t, Tensor) and t.requires_grad
        for t in (p["x0"], p["A"], p["B"], p["f"], Cr, cr, Cf, cf, lo, hi)
    )
    # Differentiable linear maps U -> x and their adjoint (cheap: O(T) vector work).
    with torch.set_grad_enabled(need_grad):
        traj = Trajectory(p["x0"], p["A"], p["B"], p["f"], T)
    with torch.no_grad():
        q = cost_gradient(traj, None, Cr, cr, Cf, cf).reshape(N, T * m)
        H = hessian(traj, Cr, Cf)
        try:
            u, at_lo, at_hi, conv, kkt, L = solve_box_qp(
                H, q, lo.reshape(N, T * m), hi.reshape(N, T * m)
            )
        except torch.linalg.LinAlgError as exc:
            raise ValueError(
                f"C, C_final: the condensed Hessian is not positive definite ({exc}); C_t and "
                "C_final must be positive semidefinite"
            ) from None
    U = u.view(N, T, m)
    at_lo = at_lo.view(N, T, m)
    at_hi = at_hi.view(N, T, m)
    active = at_lo | at_hi
    if need_grad:
        # Implicit differentiation: U_sub = bound on the active set (differentiable in the
        # bounds), u* elsewhere; the zero-valued correction carries -H_FF⁻¹ ∂(∇_F J).
        ok = conv.view(N, 1, 1)
        Usub = torch.where(ok & at_lo, lo, torch.where(ok & at_hi, hi, U))
        xs = traj.roll(Usub)
        g = cost_gradient(traj, Usub, Cr, cr, Cf, cf, x=xs).reshape(N, T * m)
        corr = ImplicitCorrection.apply(g, H, L, active.reshape(N, T * m), conv).view(N, T, m)
        U = _ContiguousGrad.apply(Usub + corr)
        # States of U = Usub + corr: the correction is zero-valued, so the maps need no gradient
        # through G·corr (only corr does).
        x = _ContiguousGrad.apply(xs + traj.response(corr, detach_maps=True))
    else:
        x = traj.roll(U)
    dt = p["dtype"]
    if not bool(conv.all()):
        warnings.warn(
            f"box_lq: {int((~conv).sum())} of {N} elements did not converge (flagged in "
            "`converged`; they hold the best feasible iterate and get zero gradient)",
            RuntimeWarning,
            stacklevel=2,
        )
    return BoxLQResult(
        x=x.to(dt), u=U.to(dt), converged=conv, kkt_residual=kkt.to(dt), active=active
    )
