"""Box-DDP: the specification of :func:`kcpo_gym.control.box_ddp`, its problem and its result.

The solver itself is compiled (:mod:`kcpo_gym.control.compiled_ddp`, the package's one
Box-DDP); this module holds what it is checked against: the algorithm below, the parsing of its
problem (:func:`parse_ddp_args`) and its result type (:class:`BoxDDPResult`). Batched
control-limited iLQR (Box-DDP, Tassa, Mansard & Todorov 2014).

Problem (per batch element ``i``)::

    min_u  Σ_{t<T} ½ τ_tᵀ C_t τ_t + c_tᵀ τ_t + ½ x_Tᵀ C_f x_T + c_fᵀ x_T,    τ_t = (x_t, u_t)
    s.t.   x₀ given,  x_{t+1} = dynamics(x_t, u_t),  lo_t ≤ u_t ≤ hi_t.

``dynamics`` is an env's (generated from its ``step_fn``, or a physics engine's step and
finite-difference Jacobians) or any batched torch function ``(x [K, n], u [K, m]) -> [K, n]``
whose rows are independent (each output row depends only on its own input row), linearised by
torch autograd or by ``jacobians(x [K, n], u [K, m]) -> (A [K, n, n], B [K, n, m])`` when
given. A goal enters
through ``c``: ``½(τ−τ*)ᵀC(τ−τ*) = ½τᵀCτ − (Cτ*)ᵀτ + const``; the reported ``cost`` omits such
constants.

Iteration (all elements in parallel, each with its own state):

1. First-order linearisation ``A_t = ∂f/∂x``, ``B_t = ∂f/∂u`` along the current plan.
2. **Certificate** (below) of the current plan; a certified element stops here.
3. Backward pass (Gauss–Newton: the cost is already quadratic): ``Q``-function per step and a box
   QP ``min_δ ½δᵀQ_uuδ + Q_uᵀδ`` s.t. ``lo − u ≤ δ ≤ hi − u`` solved exactly
   (:func:`~kcpo_gym.control.boxqp.small_box_qp`); feedback gains on the free controls only,
   ``K_F = −Q_uu,FF⁻¹ Q_ux,F``. ``Q_uu`` is regularised by ``μ_i I`` (Levenberg–Marquardt, per
   element: ×10 after a failed line search, ÷10 after a success).
4. Forward pass with a parallel line search: the candidates ``α ∈ {1, ½, ¼, …, 2⁻⁹}`` are rolled
   out together, ``u = clip(ū + αk + K(x − x̄), lo, hi)``; each element takes its lowest-cost
   candidate among those satisfying the Armijo condition ``J(α) ≤ J + 10⁻⁴·ΔJ_model(α)``.

Certificate (``converged``), per element, from its own data only: with ``g = ∇_U J`` the exact
gradient of the true cost along the true dynamics (costates through the exact Jacobians) and
``h_t = diag(R_t + B_tᵀ W_{t+1} B_t)`` the Gauss–Newton curvature of each control with the
others fixed (``W_T = C_f``, ``W_t = Q_t + A_tᵀ W_{t+1} A_t``), the scaled projected-gradient
residual ::

    kkt_residual = max_{t,i} |u − clip(u − g/h, lo, hi)|_{t,i} / (1 + max(|lo|, |hi|)_{t,i})

is zero exactly at a first-order KKT point of the problem; the element is **converged** when it is
at most ``tol``. The residual scales each control by its own curvature ``h``: where the controls
are strongly coupled (a long horizon on an unstable system), a plan can pass it while a coupled
step still lowers the cost by much more than ``tol`` suggests. With ``decrease_tol`` the element
must also pass a second test: the decrease that one more full, unregularised Box-DDP step predicts
(the Gauss–Newton model of step 3 with ``μ = 0``, ``−ΔJ_model(1)``, in cost units) is at most
``decrease_tol``; an element that fails it takes that step and is tested again. Elements that
reach ``max_iter`` steps without it stop unconverged; elements
whose line search keeps failing (``μ > 10¹⁰``) stop **stuck** (``stuck[i]``, also unconverged).
Either way they keep their best (lowest-cost) plan, and a ``RuntimeWarning`` counts them.
Computation is in float64; results come back in the promoted dtype of the array inputs.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor

from kcpo_gym.control import _inputs as inputs
from kcpo_gym.core.validation import check_box, check_finite

__all__ = ["BoxDDPResult", "DDPArgs", "parse_ddp_args"]


class BoxDDPResult(NamedTuple):
    """Result of :func:`kcpo_gym.control.box_ddp`.

    Attributes:
        x: ``[N, T+1, n]`` states of the returned plan (``x[:, t+1] = dynamics(x[:, t], u[:, t])``).
        u: ``[N, T, m]`` controls, inside ``[u_lower, u_upper]``.
        converged: ``[N]`` bool: the certificate holds (``kkt_residual <= tol``, and with
            ``decrease_tol`` the predicted decrease of one more step is at most it).
        kkt_residual: ``[N]`` scaled projected-gradient residual of the true problem at ``u``
            (module docstring).
        active: ``[N, T, m]`` bool, controls at a bound.
        iterations: ``[N]`` int64, steps taken by each element (0: the initial plan was
            already certified).
        cost: ``[N]`` cost of the returned plan.
        stuck: ``[N]`` bool, stopped because no step lowered the cost (unconverged).
    """

    x: Tensor
    u: Tensor
    converged: Tensor
    kkt_residual: Tensor
    active: Tensor
    iterations: Tensor
    cost: Tensor
    stuck: Tensor

    @property
    def num_unconverged(self) -> int:
        return int((~self.converged).sum())


def _snap(u: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Clip into the box, then put controls within ``1e-10·(1 + max(|lo|, |hi|))`` of a bound
    exactly on it (so that ``active`` means ``u == bound``)."""
    u = torch.minimum(torch.maximum(u, lo), hi)
    tol = 1e-10 * (1.0 + torch.maximum(lo.abs(), hi.abs()))
    return torch.where(u <= lo + tol, lo, torch.where(u >= hi - tol, hi, u))


class DDPArgs(NamedTuple):
    """The canonical float64 problem of :func:`~kcpo_gym.control.box_ddp`
    (:func:`parse_ddp_args`): ``x0 [N, n]``, ``u [N, T, m]`` (the snapped initial plan), ``C``
    the symmetric stage cost and ``Cm`` its regularised model ``[NB, TB, n+m, n+m]``,
    ``c [NB, TB, n+m]``, ``Cf [NB, n, n]``, ``cf [NB, n]``, ``lo, hi [N, T, m]``; ``tol``,
    ``decrease_tol`` and the result dtype."""

    x0: Tensor
    u: Tensor
    C: Tensor
    Cm: Tensor
    c: Tensor
    Cf: Tensor
    cf: Tensor
    lo: Tensor
    hi: Tensor
    tol: float
    decrease_tol: float | None
    out_dtype: torch.dtype


def parse_ddp_args(x0: Any, C: Any, c: Any, u_lower: Any, u_upper: Any, horizon: int | None,
                   C_final: Any, c_final: Any, u_init: Any, max_iter: int, tol: float,
                   decrease_tol: float | None) -> DDPArgs:
    """Validate and canonicalise the problem arguments of :func:`~kcpo_gym.control.box_ddp`;
    ``ValueError``/``TypeError`` naming the argument."""
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"max_iter must be an int >= 1, got {max_iter!r}")
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not tol > 0 or tol != tol:
        raise ValueError(f"tol must be a positive number, got {tol!r}")
    tol = float(tol)
    if decrease_tol is not None:
        if isinstance(decrease_tol, bool) or not isinstance(decrease_tol, (int, float)) \
                or not decrease_tol > 0 or decrease_tol != decrease_tol:
            raise ValueError(f"decrease_tol must be a positive number or None, got "
                             f"{decrease_tol!r}")
        decrease_tol = float(decrease_tol)
    for req, val in (("x0", x0), ("C", C), ("c", c), ("u_lower", u_lower), ("u_upper", u_upper)):
        if val is None:
            raise TypeError(f"{req} is required, got None")
    x0t = inputs.to_tensor("x0", x0)
    dev = x0t.device
    raw = {
        "C": C,
        "c": c,
        "u_lower": u_lower,
        "u_upper": u_upper,
        "C_final": C_final,
        "c_final": c_final,
        "u_init": u_init,
    }
    ts = {k: (inputs.to_tensor(k, v, dev) if v is not None else None) for k, v in raw.items()}
    arrays = [x0t] + [ts[k] for k, v in raw.items() if v is not None and hasattr(v, "dtype")]
    out_dtype = inputs.result_dtype(*arrays)
    check_finite("x0", x0t)
    for k, t in ts.items():
        if t is not None:
            check_finite(k, t)
    if x0t.ndim not in (1, 2):
        raise ValueError(f"x0 must have shape [n] or [N,n], got {list(x0t.shape)}")
    n = x0t.shape[-1]
    Ct = ts["C"]
    if Ct.ndim < 2 or Ct.shape[-1] <= n:
        raise ValueError(
            f"C must have shape [..., n+m, n+m] with n={n} and m >= 1, got {list(Ct.shape)}"
        )
    m = Ct.shape[-1] - n
    xb = inputs.batch_vector("x0", x0t, n)
    Cc = inputs.time_matrix("C", Ct, n + m, n + m)
    cc = inputs.time_vector("c", ts["c"], n + m)
    lo = inputs.bound("u_lower", ts["u_lower"], m)
    hi = inputs.bound("u_upper", ts["u_upper"], m)
    Cf = inputs.batch_matrix("C_final", ts["C_final"], n, n) if ts["C_final"] is not None else None
    cf = inputs.batch_vector("c_final", ts["c_final"], n) if ts["c_final"] is not None else None
    ui = ts["u_init"]
    if ui is not None:
        if ui.ndim not in (2, 3) or ui.shape[-1] != m:
            raise ValueError(f"u_init must have shape [T,{m}] or [N,T,{m}], got {list(ui.shape)}")
        ui = ui.unsqueeze(0) if ui.ndim == 2 else ui
    N = inputs.common_batch(
        {
            "C": Cc,
            "c": cc,
            "u_lower": lo,
            "u_upper": hi,
            "C_final": Cf,
            "c_final": cf,
            "u_init": ui,
        },
        xb.shape[0],
    )
    T = inputs.common_horizon(
        {
            "C": (Cc, Ct.ndim == 4),
            "c": (cc, ts["c"].ndim == 3),
            "u_lower": (lo, ts["u_lower"].ndim == 3),
            "u_upper": (hi, ts["u_upper"].ndim == 3),
            "u_init": (ui, ui is not None),
        },
        horizon,
    )
    if ui is not None and ui.shape[1] != T:
        raise ValueError(f"u_init has horizon {ui.shape[1]} but the horizon is {T}")
    f64 = torch.float64
    lo64 = lo.to(f64).expand(N, T, m).contiguous()
    hi64 = hi.to(f64).expand(N, T, m).contiguous()
    check_box(lo64, hi64, m, shape=(N, T), name="u_lower, u_upper")
    from kcpo_gym.control.lq import prepare_cost

    with torch.no_grad():
        Csym = Cc.to(f64)
        Csym = 0.5 * (Csym + Csym.transpose(-1, -2))  # the cost as given (symmetric part)
        Cmodel = prepare_cost(Csym, n)  # + documented control-block regularisation
        c64 = cc.to(f64)
        Cf64 = Cf.to(f64) if Cf is not None else torch.zeros(1, n, n, dtype=f64, device=dev)
        Cf64 = 0.5 * (Cf64 + Cf64.transpose(-1, -2))
        cf64 = cf.to(f64) if cf is not None else torch.zeros(1, n, dtype=f64, device=dev)
        X0 = xb.to(f64).expand(N, n).contiguous()
        U = (
            ui.to(f64).expand(N, T, m)
            if ui is not None
            else torch.zeros(N, T, m, dtype=f64, device=dev)
        )
        U = _snap(U, lo64, hi64).contiguous()
        return DDPArgs(X0, U, Csym, Cmodel, c64, Cf64, cf64, lo64, hi64, tol, decrease_tol,
                       out_dtype)
