"""``compiled_box_ddp``: the Box-DDP of :mod:`kcpo_gym.control.ddp`, compiled (numba, float64).

The same problem, arguments, algorithm and certificate as :func:`kcpo_gym.control.box_ddp`
(that module's docstring is the specification: first-order linearisation, the certificate —
the scaled projected-gradient residual ``≤ tol`` and, with ``decrease_tol``, one more full
unregularised step predicting a decrease ``≤ decrease_tol`` — the Gauss–Newton backward pass
with the exact per-step box QP, the parallel line search over ``α ∈ {1, ½, …, 2⁻⁹}`` with the
Armijo test, the per-element Levenberg–Marquardt ``μ``, warm start, ``tol``/``max_iter`` and
the stuck rule), run per element in compiled kernels (:mod:`kcpo_gym.control._ddp_kernels`)
instead of batched torch operations, whose dispatch overhead dominated a small problem.

What differs: the dynamics are an analytic env's compiled ``step``/``step_jac``
(:func:`kcpo_gym.envs.compiled.compiled_dynamics`, generated from the env's one ``step_fn``,
Jacobians symbolic instead of autograd), and sums run in another order than torch's, so the
answers agree with ``box_ddp`` to round-off on each iterate, not bit for bit; a plan that
``box_ddp`` certifies after k steps is certified here after k steps too unless a test sits
within round-off of its tolerance (``tests/test_control_ddp_compiled.py`` compares them).
Physics-engine envs have no ``step_fn`` to compile and keep ``box_ddp`` with the engine's
Jacobians.

Every element is solved on its own data with its own state: the answer of an element is the
same bits alone or in any batch, on one thread or several (no fast-math: IEEE operations in
their written order). With more than one element and more than one numba thread
(``numba.set_num_threads``, ``NUMBA_NUM_THREADS``) the elements are dealt round-robin to that
many Python threads, each running the compiled kernel on its rows without the GIL.
"""

from __future__ import annotations

import functools
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numba
import numpy as np
import torch

from kcpo_gym.control import _ddp_kernels
from kcpo_gym.control.ddp import BoxDDPResult, parse_ddp_args

__all__ = ["compiled_box_ddp", "solve_arrays"]


def _dynamics(dynamics: Any):
    from kcpo_gym.envs.compiled import CompiledDynamics, compiled_dynamics

    if isinstance(dynamics, CompiledDynamics):
        return dynamics
    if isinstance(dynamics, str):
        return compiled_dynamics(dynamics)
    raise TypeError(f"dynamics must be an env id or a CompiledDynamics "
                    f"(kcpo_gym.envs.compiled.compiled_dynamics), got {type(dynamics).__name__}")


@functools.cache
def _pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=numba.config.NUMBA_NUM_THREADS,
                              thread_name_prefix="compiled_box_ddp")


def solve_arrays(dyn: Any, x0: np.ndarray, u: np.ndarray, C: np.ndarray, Cm: np.ndarray,
                 c: np.ndarray, Cf: np.ndarray, cf: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 max_iter: int, tol: float, decrease_tol: float | None = None,
                 ) -> dict[str, np.ndarray]:
    """The kernel on canonical numpy float64 arrays (no checks: the callers validate).

    ``dyn`` a :class:`~kcpo_gym.envs.compiled.CompiledDynamics`; ``x0 [N, n]``; ``u [N, T, m]``
    the initial plan (snapped into the box here); ``C``/``Cm`` the symmetric stage cost and its
    regularised model (:func:`kcpo_gym.control.lq.prepare_cost`) ``[NB, TB, d, d]``; ``c [NB,
    TB, d]``; ``Cf [NB, n, n]``; ``cf [NB, n]``; ``lo, hi [N, T, m]`` (``NB ∈ {1, N}``, ``TB ∈
    {1, T}``). Returns ``{"x" [N, T+1, n], "u" [N, T, m], "cost", "kkt_residual" [N],
    "iterations" [N] int64, "converged", "stuck", "diverged" [N] bool}`` (``diverged``: the
    initial rollout is not finite; such an element is not solved).
    """
    N, T, m = u.shape
    n = x0.shape[1]
    f64 = np.float64
    x0 = np.ascontiguousarray(x0, f64)
    lo = np.ascontiguousarray(lo, f64)
    hi = np.ascontiguousarray(hi, f64)
    U = np.clip(np.asarray(u, f64), lo, hi)  # ddp._snap: clip, then onto a bound within 1e-10·s
    tol_u = 1e-10 * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
    U = np.ascontiguousarray(np.where(U <= lo + tol_u, lo, np.where(U >= hi - tol_u, hi, U)))
    X = np.empty((N, T + 1, n))
    J = np.empty(N)
    kkt = np.empty(N)
    iters = np.zeros(N, np.int64)
    flags = np.zeros((N, 3), np.bool_)
    use_dec = decrease_tol is not None
    args = (x0, U, *(np.ascontiguousarray(a, f64) for a in (C, Cm, c, Cf, cf)), lo, hi,
            int(max_iter), float(tol), use_dec, float(decrease_tol) if use_dec else 0.0, X, J,
            kkt, iters, flags)
    threads = min(N, numba.get_num_threads())
    if threads <= 1:
        _ddp_kernels.solve_kernel(dyn.step, dyn.step_jac, np.arange(N), *args)
    else:  # rows dealt round-robin (their costs differ): each thread its own rows
        pool = _pool()
        jobs = [pool.submit(_ddp_kernels.solve_kernel, dyn.step, dyn.step_jac,
                            np.arange(k, N, threads), *args) for k in range(threads)]
        for job in jobs:
            job.result()
    return {"x": X, "u": U, "cost": J, "kkt_residual": kkt, "iterations": iters,
            "converged": flags[:, 0].copy(), "stuck": flags[:, 1].copy(),
            "diverged": flags[:, 2].copy()}


def compiled_box_ddp(
    dynamics: Any,
    x0: Any,
    C: Any,
    c: Any,
    u_lower: Any,
    u_upper: Any,
    horizon: int | None = None,
    C_final: Any = None,
    c_final: Any = None,
    u_init: Any = None,
    max_iter: int = 500,
    tol: float = 1e-4,
    decrease_tol: float | None = None,
) -> BoxDDPResult:
    """:func:`kcpo_gym.control.box_ddp`, compiled (module docstring).

    Every argument but ``dynamics`` is that of :func:`~kcpo_gym.control.box_ddp` (``x0 [N,
    n]``, ``C [N, T, n+m, n+m]`` or shared, ``c [N, T, n+m]`` or shared, bounds up to ``[N, T,
    m]``, ``u_init [N, T, m]``, ``max_iter``, ``tol``, ``decrease_tol``); there is no
    ``jacobians``: they are generated with the dynamics.

    Args:
        dynamics: an analytic env id or short name (``"KCPO/Pendulum-v0"``, ``"pendulum"``),
            or its :class:`~kcpo_gym.envs.compiled.CompiledDynamics`.

    Returns:
        :class:`~kcpo_gym.control.ddp.BoxDDPResult` (``x [N, T+1, n]``, ``u [N, T, m]``,
        ``converged``, ``kkt_residual``, ``active [N, T, m]``, ``iterations``, ``cost``,
        ``stuck``), torch tensors in the promoted dtype of the array inputs.
    """
    dyn = _dynamics(dynamics)
    a = parse_ddp_args(x0, C, c, u_lower, u_upper, horizon, C_final, c_final, u_init,
                       max_iter, tol, decrease_tol)
    n, m = a.x0.shape[1], a.u.shape[2]
    if (n, m) != (dyn.n_state, dyn.n_ctrl):
        raise ValueError(f"x0/C: the problem has n={n}, m={m} but {dyn.env_id} has "
                         f"n={dyn.n_state}, m={dyn.n_ctrl}")
    np_ = {k: getattr(a, k).detach().cpu().numpy() for k in
           ("x0", "u", "C", "Cm", "c", "Cf", "cf", "lo", "hi")}
    out = solve_arrays(dyn, np_["x0"], np_["u"], np_["C"], np_["Cm"], np_["c"], np_["Cf"],
                       np_["cf"], np_["lo"], np_["hi"], max_iter, a.tol, a.decrease_tol)
    if out["diverged"].any():
        raise ValueError("x0/u_init: the initial rollout of dynamics is not finite")
    conv, stuck = out["converged"], out["stuck"]
    N = conv.shape[0]
    n_bad = int((~conv).sum())
    if n_bad:
        warnings.warn(
            f"compiled_box_ddp: {n_bad} of {N} elements are not certified converged "
            f"({int(stuck.sum())} stuck, {n_bad - int(stuck.sum())} at max_iter={max_iter}); "
            "they keep their lowest-cost plan and are flagged in `converged`",
            RuntimeWarning,
            stacklevel=2,
        )
    U, lo, hi = out["u"], np_["lo"], np_["hi"]
    dev, dt = a.x0.device, a.out_dtype

    def back(v: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(v).to(dev, dt)

    return BoxDDPResult(
        x=back(out["x"]), u=back(U), converged=torch.from_numpy(conv).to(dev),
        kkt_residual=back(out["kkt_residual"]),
        active=torch.from_numpy((U == lo) | (U == hi)).to(dev),
        iterations=torch.from_numpy(out["iterations"]).to(dev), cost=back(out["cost"]),
        stuck=torch.from_numpy(stuck).to(dev),
    )
