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
   on the active set through ``L``), a projected-Newton fallback.  Agreement with an
   independent QP solver is within 1e-6 (tests).
3. *Differentiate implicitly* (one autograd node for the layer, :class:`_BoxLQFunction`,
   compiled and batch-last like the forward): for output cotangents ``(x̄, ū)`` the backward
   solves the sensitivity LQ problem at the solution with the active set fixed (one free-set
   solve with the saved ``L`` and the columns of ``H⁻¹`` on the active set that the forward
   computed), takes its costates and the forward costates, and returns the derivatives of the
   Lagrangian in that direction as outer products: gradients w.r.t. ``x0, A, B, f, C, c,
   C_final, c_final`` and both bounds (an active control's sensitivity multiplier goes to the
   bound it sits on) equal the implicit-function-theorem derivative with the active set fixed.

Convergence (``converged``, ``kkt_residual``)
---------------------------------------------
Per element and per control, from the element's own data only: with ``g = H U + q`` the
gradient of the condensed QP at the returned ``U`` and ``s_i = 1 + max(|lo_i|, |hi_i|)`` the
scale of control ``i`` (one ``(t, a)`` pair), ::

    kkt_residual = max_i |U_i − clip(U_i − g_i / H_ii, lo_i, hi_i)| / s_i

(dimensionless; zero exactly at the optimum) and the element is **converged** iff
``kkt_residual <= 1e-9``.  The snap distance of the tie rule and the active-set update threshold
are ``1e-10·s_i``.  No scale is taken over the batch: an element's answer is the same, bit for
bit, whatever the other elements of its batch are.

Tie rule: a control within ``1e-10·s_i`` of a bound is put exactly on it and is active, so its
gradient goes to that bound.

Precision: all computation is in float64 on the data as given (a float32 input is converted
exactly), so a float32 problem gets the float64 answer of its own (rounded) data, rounded to
float32; results are returned in the promoted dtype of the array inputs (float32 if every
tensor input is float32 or lower, float64 if any is float64).  Masks are bool.

Regularisation: ``C`` is symmetrised (``½(C + Cᵀ)``; only its symmetric part enters the cost)
and ``ε_t·I`` is added to its control block ``R_t = C_t[n:, n:]`` with
``ε_t = 1e-12·max_ij |R_t,ij|``, relative to the element's own control block and the same for
every input dtype (it only absorbs the round-off of the factorisation).  If a control block is
not positive definite after that (a zero block included), ``ValueError`` names ``C``.  ``C_t``
itself must be positive semidefinite (then the condensed Hessian is positive definite); if the
condensed Hessian is not positive definite, ``ValueError`` names ``C``/``C_final``.
``C_final`` is symmetrised and not regularised.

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

from kcpo_gym.control import _inputs, _qp_kernels
from kcpo_gym.control._condense import (
    BatchLastLQ,
    batch_last_lq,
    factored_qp,
    riccati_order,
    rollout_states,
)
from kcpo_gym.control.boxqp import free_solve, solve_factored
from kcpo_gym.core.validation import check_box, check_finite

__all__ = ["box_lq", "BoxLQResult"]

REGULARISATION = 1e-12  # ε_t = REGULARISATION·max|C_t[n:, n:]| (module docstring)


class BoxLQResult(NamedTuple):
    """Result of :func:`box_lq`.

    Attributes:
        x: ``[N, T+1, n]`` states, ``x[:, 0] = x0``.
        u: ``[N, T, m]`` optimal controls (exactly inside ``[u_lower, u_upper]``).
        converged: ``[N]`` bool, ``kkt_residual <= 1e-9``.
        kkt_residual: ``[N]`` dimensionless KKT residual of the condensed QP,
            ``max_i |u_i − clip(u_i − g_i/H_ii, lo_i, hi_i)| / (1 + max(|lo_i|, |hi_i|))``.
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


def prepare_cost(C: Tensor, n: int) -> Tensor:
    """The cost matrix the solvers use: ``½(C + Cᵀ)`` plus ``ε·I`` on its control block,
    ``ε = 1e-12·max|½(C + Cᵀ)[n:, n:]|`` per matrix (float64, no autograd; the layer's backward
    differentiates w.r.t. the ``C`` given, whose symmetric part is all that enters the cost).

    ``C [..., n+m, n+m]`` → the same shape.  ``ValueError`` naming ``C`` if a control block is
    not positive definite after that.
    """
    Cn = _inputs.numpy_f64(C)
    d = Cn.shape[-1]
    Cs = np.empty(Cn.shape)
    ok = np.empty(Cn.size // (d * d), np.bool_)
    _qp_kernels.regularised_costs_kernel(Cn.reshape(-1, d, d), n, REGULARISATION,
                                         Cs.reshape(-1, d, d), ok)
    if not ok.all():
        bad = list(np.unravel_index(int(np.flatnonzero(~ok)[0]), Cs.shape[:-2]))
        raise ValueError(
            f"C: the control block C[..., n:, n:] is not positive definite (after adding "
            f"{REGULARISATION:g}·max|C[..., n:, n:]|·I) at index {bad}"
        )
    return torch.from_numpy(Cs).to(C.device)


_ARG_NAMES = ("x0", "A", "B", "f", "C", "c", "C_final", "c_final", "u_lower", "u_upper")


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
    """Validate and canonicalise the arguments of :func:`box_lq` (see its docstring).

    Returns a dict: ``raw``, the arguments as given, in the order ``x0, A, B, f, C, c,
    C_final, c_final, u_lower, u_upper`` (what the autograd node differentiates); the
    canonical float64 tensors without autograd ``x0 [N, n]``, ``A [NB, TA, n, n]``,
    ``B [NB, TB, n, m]``, ``f [NB, TF, n]`` or None, ``c [NB, Tc, n+m]``, ``cf [NB, n]`` and the
    symmetrised costs the solver uses, ``Cs [NB, TC, n+m, n+m]`` (regularised) and
    ``Cfs [NB, n, n]``; the validated bounds as numpy ``lo_np``, ``hi_np [N, T·m]``; the
    canonical ``shapes`` of the ten arguments (None where absent); the sizes ``N, T, n, m``, the
    result ``dtype`` and the ``device``.
    """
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
    x0t = _inputs.to_tensor("x0", x0).detach()
    dev = x0t.device
    ts = {k: (_inputs.to_tensor(k, v, dev).detach() if v is not None else None)
          for k, v in raw.items()}
    ts["x0"] = x0t
    arrays = [ts[k] for k, v in raw.items() if v is not None and hasattr(v, "dtype")]
    out_dtype = _inputs.result_dtype(*arrays)
    for name, t in ts.items():
        if t is not None:
            check_finite(name, t)
    if x0t.ndim not in (1, 2):
        raise ValueError(f"x0 must have shape [n] or [N,n], got {list(x0t.shape)}")
    n = x0t.shape[-1]
    Bt = ts["B"]
    if Bt.ndim < 2:
        raise ValueError(f"B must have shape [n,m], [N,n,m] or [N,T,n,m], got {list(Bt.shape)}")
    m = Bt.shape[-1]
    if m < 1:
        raise ValueError("B: the control dimension m must be >= 1")
    xb = _inputs.batch_vector("x0", x0t, n)
    At = _inputs.time_matrix("A", ts["A"], n, n)
    Bc = _inputs.time_matrix("B", Bt, n, m)
    Ct = _inputs.time_matrix("C", ts["C"], n + m, n + m)
    ct = _inputs.time_vector("c", ts["c"], n + m)
    ft = _inputs.time_vector("f", ts["f"], n) if ts["f"] is not None else None
    Cf = (_inputs.batch_matrix("C_final", ts["C_final"], n, n)
          if ts["C_final"] is not None else None)
    cf = _inputs.batch_vector("c_final", ts["c_final"], n) if ts["c_final"] is not None else None
    lo = _inputs.bound("u_lower", ts["u_lower"], m)
    hi = _inputs.bound("u_upper", ts["u_upper"], m)
    N = _inputs.common_batch(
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
    T = _inputs.common_horizon(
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
    lo_np, hi_np = check_box(lo, hi, m, shape=(N, T), name="(u_lower, u_upper)", where="box_lq")
    Cs = prepare_cost(Ct, n)
    if Cf is not None:
        Cfn = _inputs.numpy_f64(Cf)
        Cfs = torch.from_numpy(0.5 * (Cfn + Cfn.swapaxes(-1, -2))).to(dev)
    else:
        Cfs = torch.zeros(1, n, n, dtype=f64, device=dev)
    canonical = (xb, At, Bc, ft, Ct, ct, Cf, cf, lo, hi)
    return {
        "raw": tuple(raw[k] for k in _ARG_NAMES),
        "shapes": tuple(t.shape if t is not None else None for t in canonical),
        "x0": xb.to(f64).expand(N, n),
        "A": At.to(f64),
        "B": Bc.to(f64),
        "f": ft.to(f64) if ft is not None else None,
        "Cs": Cs,
        "c": ct.to(f64),
        "Cfs": Cfs,
        "cf": cf.to(f64) if cf is not None else torch.zeros(1, n, dtype=f64, device=dev),
        "lo_np": lo_np.reshape(N, T * m),
        "hi_np": hi_np.reshape(N, T * m),
        "N": N,
        "T": T,
        "n": n,
        "m": m,
        "dtype": out_dtype,
        "device": dev,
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
            finite, ``lo < hi``.
        f: optional affine term, ``[N, T, n]`` / ``[N, n]`` / ``[n]`` (default 0).
        C_final: optional terminal ``[N, n, n]`` / ``[n, n]`` (default 0).
        c_final: optional terminal ``[N, n]`` / ``[n]`` (default 0).
        horizon: ``T``; required only if no argument has a time dimension.

    A size-1 batch dimension broadcasts to ``N``; a size-1 time dimension to ``T``.

    Returns:
        :class:`BoxLQResult` with ``x [N,T+1,n]``, ``u [N,T,m]``, ``converged [N]``,
        ``kkt_residual [N]``, ``active [N,T,m]`` (module docstring: convergence, tie rule).

    Raises:
        ValueError: bad shapes, NaN/inf, ``u_lower >= u_upper``, non-positive-definite control
            block of ``C`` or non-convex problem (the message names the argument).
        TypeError: non-numeric inputs.

    Example::

        >>> import torch
        >>> from kcpo_gym.control import box_lq
        >>> A, B = torch.eye(2), torch.tensor([[0.0], [1.0]])
        >>> C = torch.diag(torch.tensor([1.0, 1.0, 0.1]))
        >>> sol = box_lq(torch.ones(4, 2), A, B, C, torch.zeros(3), -0.5, 0.5, horizon=10)
        >>> sol.u.shape, bool(sol.converged.all())
        (torch.Size([4, 10, 1]), True)
    """
    p = parse_lq_args(x0, A, B, C, c, u_lower, u_upper, f, C_final, c_final, horizon)
    # The autograd node takes the arguments as given (tensors; anything else enters as None).
    args = tuple(t if isinstance(t, Tensor) else None for t in p["raw"])
    need_grad = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in args)
    if need_grad:
        x, U, conv, kkt, active = _BoxLQFunction.apply(p, *args)
    else:
        x, U, conv, kkt, active = _forward(p, keep_factor=False).outputs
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


class _Forward(NamedTuple):
    """The forward solve: torch ``outputs`` ``(x [N,T+1,n], U [N,T,m], converged [N],
    kkt_residual [N], active [N,T,m])`` and what the backward needs (numpy): the batch-last
    problem ``data``, ``x [n, T+1, N]``, ``U [m, T, N]``, the batch-last factors ``L [M, M, N]``
    of the condensed Hessian in the order ``perm`` and the ``columns`` of its inverse on the active
    sets (:func:`kcpo_gym.control.boxqp.solve_factored`), the masks ``active``, ``at_lo``, ``at_hi``
    ``[N, M]`` (natural order) and ``converged [N]``."""

    outputs: tuple[Tensor, Tensor, Tensor, Tensor, Tensor] | None
    data: BatchLastLQ
    x: np.ndarray
    U: np.ndarray
    L: np.ndarray | None
    columns: tuple[np.ndarray, np.ndarray] | None
    perm: np.ndarray
    active: np.ndarray
    at_lo: np.ndarray
    at_hi: np.ndarray
    converged: np.ndarray


def _forward(p: dict[str, Any], keep_factor: bool) -> _Forward:
    """Forward solve of the canonical problem ``p`` (:func:`parse_lq_args`), no autograd."""
    N, T, m = p["N"], p["T"], p["m"]
    dev = p["device"]
    try:
        data = batch_last_lq(p["x0"], p["A"], p["B"], p["f"], p["Cs"], p["c"], p["Cfs"], p["cf"])
        L, q = factored_qp(data, T)
    except torch.linalg.LinAlgError as exc:
        raise ValueError(
            f"C, C_final: the condensed Hessian is not positive definite ({exc}); C_t and "
            "C_final must be positive semidefinite"
        ) from None
    perm = riccati_order(T, m)
    u, at_lo, at_hi, conv, kkt, columns = solve_factored(L, q, p["lo_np"], p["hi_np"], perm,
                                                         batch_last=True,
                                                         keep_columns=keep_factor)
    U_bl = np.ascontiguousarray(u.reshape(N, T, m).transpose(2, 1, 0))
    x_bl = rollout_states(data, U_bl)
    active = at_lo | at_hi
    outputs = (
        torch.from_numpy(np.ascontiguousarray(x_bl.transpose(2, 1, 0))).to(dev),
        torch.from_numpy(u).view(N, T, m).to(dev),
        torch.from_numpy(conv).to(dev),
        torch.from_numpy(kkt).to(dev),
        torch.from_numpy(active).view(N, T, m).to(dev),
    )
    return _Forward(outputs, data, x_bl, U_bl, L if keep_factor else None, columns, perm, active,
                    at_lo, at_hi, conv)


def _batch_last(g: Tensor | None, shape: tuple[int, ...], keep: np.ndarray) -> np.ndarray:
    """Cotangent ``g [N, a, b]`` (or None: zeros) → C-contiguous float64 ``[b, a, N]``, zero for
    the elements with ``keep`` False."""
    if g is None:
        return np.zeros(shape)
    a = g.detach().to("cpu", torch.float64).numpy()
    out = np.ascontiguousarray(a.transpose(2, 1, 0))
    if not keep.all():
        out[..., ~keep] = 0.0
    return out


def _to_argument(g: np.ndarray, canonical: torch.Size, like: tuple) -> Tensor:
    """Per-element gradient ``g [*rest, N]`` (``rest`` the canonical shape without its batch
    dimension) → the gradient of the argument as given, ``like = (shape, dtype, device)``:
    summed over the batch where the canonical batch dimension is 1, reshaped to the argument's
    shape (the canonical shapes only add leading size-1 dimensions)."""
    if canonical[0] == 1:
        out = g.sum(-1)
    else:
        out = np.ascontiguousarray(g.transpose((g.ndim - 1,) + tuple(range(g.ndim - 1))))
    return torch.from_numpy(out).reshape(like[0]).to(like[2], like[1])


def _bound_to_argument(g: np.ndarray, canonical: torch.Size, like: tuple) -> Tensor:
    """Gradient ``g [T, m, N]`` of a bound → the bound as given (canonical ``[NB, TB, m or 1]``,
    broadcast to ``[N, T, m]``)."""
    full = g.transpose(2, 0, 1)  # [N, T, m]
    dims = tuple(i for i in range(3) if canonical[i] == 1 and full.shape[i] != 1)
    out = full.sum(dims, keepdims=True) if dims else np.ascontiguousarray(full)
    return torch.from_numpy(out).reshape(like[0]).to(like[2], like[1])


class _BoxLQFunction(torch.autograd.Function):
    """``(x, u) = box_lq(θ)`` with the implicit-differentiation backward of the whole layer.

    Inputs are the parsed problem (:func:`parse_lq_args`) and the arguments as given (tensors, or
    None); the gradients are returned in their shapes and dtypes.  For output cotangents
    ``(x̄, ū)`` the backward solves the sensitivity LQ problem at the solution with the active
    set fixed,
    ``min ½ Σ wτᵀ C wτ + ūᵀ w_u + x̄ᵀ w_x`` s.t. ``w_x₀ = 0``, ``w_x,t+1 = A w_x,t + B w_u,t``,
    ``w_u = 0`` on the active set: ``w_u = −H_FF⁻¹ (ū + Gᵀ x̄)_F`` (one free-set solve with the
    saved Cholesky factor of the condensed Hessian; ``G`` the control-to-state map), takes its
    costates ``w_λ`` and the forward costates ``λ`` (``λ_T = C_f x_T + c_f``,
    ``λ_t = ∂J/∂x_t + A_tᵀ λ_{t+1}``), and returns the derivatives of the Lagrangian in the
    direction ``w``: ``∂C_t = ½(wτ_t τ_tᵀ + τ_t wτ_tᵀ)``, ``∂c_t = wτ_t``,
    ``∂A_t = λ_{t+1} w_x,tᵀ + w_λ,t+1 x_tᵀ``, ``∂B_t = λ_{t+1} w_u,tᵀ + w_λ,t+1 u_tᵀ``,
    ``∂f_t = w_λ,t+1``, ``∂x₀ = w_λ,0``, and for an active control the multiplier of the
    sensitivity problem goes to the bound it sits on (compiled:
    :func:`kcpo_gym.control._qp_kernels.lq_gradients_kernel`).  Unconverged elements get zero
    for every input.
    """

    @staticmethod
    def forward(ctx, problem, *args):  # type: ignore[override]
        fw = _forward(problem, keep_factor=True)
        x, U, conv, kkt, active = fw.outputs
        # The backward's state without the outputs (outputs kept on ctx would form a reference
        # cycle through their grad_fn, which is never freed).
        ctx.fw = fw._replace(outputs=None)
        ctx.shapes = problem["shapes"]
        ctx.args = tuple(None if t is None else (t.shape, t.dtype, t.device) for t in args)
        ctx.mark_non_differentiable(conv, kkt, active)
        return x, U, conv, kkt, active

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gx, gU, _gc, _gk, _ga):  # type: ignore[override]
        fw, sh, like = ctx.fw, ctx.shapes, ctx.args
        need = np.array(ctx.needs_input_grad[1:], np.bool_)
        data = fw.data
        n, T1, N = fw.x.shape
        m, T = fw.U.shape[0], T1 - 1
        d = n + m
        gx_bl = _batch_last(gx, (n, T1, N), fw.converged)
        gU_bl = _batch_last(gU, (m, T, N), fw.converged)
        rhs = np.empty((m, T, N))
        _qp_kernels.sensitivity_rhs_kernel(data.A, data.B, gx_bl, gU_bl, rhs)
        wu = free_solve(fw.L, fw.perm, rhs, fw.active, fw.columns)
        np.negative(wu, out=wu)

        def out(k: int, shape: tuple[int, ...]) -> np.ndarray:
            return np.empty(shape if need[k] else (0,) * len(shape))

        g = [
            out(0, (n, N)),
            out(1, (sh[1][1], n, n, N)),
            out(2, (sh[2][1], n, m, N)),
            out(3, (sh[3][1] if sh[3] is not None else 1, n, N)),
            out(4, (sh[4][1], d, d, N)),
            out(5, (sh[5][1], d, N)),
            out(6, (n, n, N)),
            out(7, (n, N)),
            out(8, (T, m, N)),
            out(9, (T, m, N)),
        ]
        at_lo = fw.at_lo.reshape(N, T, m)
        at_hi = fw.at_hi.reshape(N, T, m)
        _qp_kernels.lq_gradients_kernel(
            data.A, data.AT, data.B, data.C, data.c, data.Cf, data.cf, fw.x, fw.U, gx_bl, gU_bl,
            wu, at_lo, at_hi, need, *g
        )
        grads: list[Tensor | None] = [None] * 11
        for k in range(10):
            if need[k]:
                to_arg = _bound_to_argument if k >= 8 else _to_argument
                grads[k + 1] = to_arg(g[k], sh[k], like[k])
        return tuple(grads)
