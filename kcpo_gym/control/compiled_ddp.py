"""``box_ddp``: the package's one Box-DDP, compiled (numba, float64), batched over problems.

The problem, arguments, algorithm and certificate are specified in :mod:`kcpo_gym.control.ddp`
(its docstring: first-order linearisation, the certificate — the scaled projected-gradient
residual ``≤ tol`` and, with ``decrease_tol``, one more full unregularised step predicting a
decrease ``≤ decrease_tol`` — the Gauss–Newton backward pass with the exact per-step box QP,
the parallel line search over ``α ∈ {1, ½, …, 2⁻⁹}`` with the Armijo test, the per-element
Levenberg–Marquardt ``μ``, warm start, ``tol``/``max_iter`` and the stuck rule), run per element
in compiled kernels (:mod:`kcpo_gym.control._ddp_kernels`).

The dynamics reach the kernels as a :class:`~kcpo_gym.envs.compiled.CompiledDynamics`:

* an analytic env (its id or short name): ``step``/``step_jac`` generated from the env's one
  ``step_fn`` (Jacobians symbolic), compiled, the whole solve without the GIL;
* a physics-engine env (MuJoCo, pymunk): callbacks into the engine's one-row step and its
  finite-difference Jacobians (:func:`kcpo_gym.envs.compiled.engine_dynamics`);
* any Python callable ``dynamics(x [K, n], u [K, m]) -> [K, n]`` (torch, row-independent):
  callbacks that evaluate it on one row at a time, linearised by ``jacobians(x, u) -> (A, B)``
  when given, else by torch autograd.

Callback dynamics hold the GIL and run on one thread. An independent torch implementation of
the same algorithm (the one the published files up to v1 were made with, retired from the
package) lives in ``tests/torch_box_ddp.py`` as the tests' oracle; the answers agree to
round-off on each iterate, not bit for bit (``tests/test_control_ddp_oracle.py``).

Every element is solved on its own data with its own state: the answer of an element is the
same bits alone or in any batch, on one thread or several (no fast-math: IEEE operations in
their written order). With more than one element and more than one numba thread
(``numba.set_num_threads``, ``NUMBA_NUM_THREADS``) the elements of generated dynamics are dealt
round-robin to that many Python threads, each running the compiled kernel on its rows without
the GIL.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numba
import numpy as np
import torch

from kcpo_gym.control import _ddp_kernels
from kcpo_gym.control.ddp import BoxDDPResult, parse_ddp_args

__all__ = ["box_ddp", "compiled_box_ddp", "solve_arrays"]


def _torch_dynamics(dynamics: Callable[..., Any], jacobians: Callable[..., Any] | None,
                    n: int, m: int, device: torch.device) -> Any:
    """The callback :class:`~kcpo_gym.envs.compiled.CompiledDynamics` of a torch callable: one
    row at a time (float64 on ``device``), Jacobians by ``jacobians`` or by autograd (one
    forward and one backward pass on ``n`` stacked copies of the row: copy ``i`` carries output
    ``i``)."""
    from kcpo_gym.envs.compiled import callback_dynamics

    f64 = torch.float64

    def rows(x: np.ndarray, u: np.ndarray, k: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        xt = torch.from_numpy(np.array(x)).to(device, f64).reshape(1, n)
        ut = torch.from_numpy(np.array(u)).to(device, f64).reshape(1, m)
        return (xt, ut) if k == 1 else (xt.repeat(k, 1), ut.repeat(k, 1))

    def check(y: Any, K: int) -> torch.Tensor:
        if not isinstance(y, torch.Tensor):
            raise TypeError(f"dynamics must return a torch.Tensor, got {type(y).__name__}")
        if tuple(y.shape) != (K, n):
            raise ValueError(f"dynamics must return shape [{K},{n}], got {list(y.shape)}")
        return y

    def numpy(t: torch.Tensor) -> np.ndarray:
        return t.detach().to("cpu", f64).numpy()

    def step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return numpy(check(dynamics(*rows(x, u)), 1)[0])

    def step_jac(x: np.ndarray, u: np.ndarray) -> tuple[Any, Any, Any]:
        if jacobians is not None:
            xt, ut = rows(x, u)
            with torch.no_grad():
                f = check(dynamics(xt, ut), 1)[0]
                out = jacobians(xt, ut)
            if not (isinstance(out, tuple) and len(out) == 2):
                raise TypeError("jacobians must return a pair (A [K,n,n], B [K,n,m])")
            A, B = (torch.as_tensor(a).to("cpu", f64) for a in out)
            if tuple(A.shape) != (1, n, n) or tuple(B.shape) != (1, n, m):
                raise ValueError(f"jacobians must return A [1,{n},{n}] and B [1,{n},{m}] for "
                                 f"one row, got {list(A.shape)} and {list(B.shape)}")
            if not (bool(torch.isfinite(A).all()) and bool(torch.isfinite(B).all())):
                raise ValueError("jacobians returned NaN or inf")
            return numpy(f), A[0].numpy(), B[0].numpy()
        xr, ur = rows(x, u, n)
        with torch.enable_grad():
            xr.requires_grad_(True)
            ur.requires_grad_(True)
            y = check(dynamics(xr, ur), n)
            gx, gu = torch.autograd.grad(y.diagonal().sum(), (xr, ur), allow_unused=True)
        A = np.zeros((n, n)) if gx is None else numpy(gx)
        B = np.zeros((n, m)) if gu is None else numpy(gu)
        return numpy(y[0]), A, B

    name = getattr(dynamics, "__qualname__", type(dynamics).__name__)
    return callback_dynamics(step, step_jac, n, m, f"dynamics {name}")


def _dynamics(dynamics: Any, jacobians: Any, n: int, m: int, device: torch.device) -> Any:
    from kcpo_gym.envs.compiled import CompiledDynamics, compiled_dynamics

    if isinstance(dynamics, (CompiledDynamics, str)):
        if jacobians is not None:
            raise TypeError("jacobians: an env id or CompiledDynamics brings its own Jacobians")
        dyn = compiled_dynamics(dynamics) if isinstance(dynamics, str) else dynamics
        if (n, m) != (dyn.n_state, dyn.n_ctrl):
            raise ValueError(f"x0/C: the problem has n={n}, m={m} but {dyn.env_id} has "
                             f"n={dyn.n_state}, m={dyn.n_ctrl}")
        return dyn
    if callable(dynamics):
        return _torch_dynamics(dynamics, jacobians, n, m, device)
    raise TypeError(f"dynamics must be an env id, a CompiledDynamics "
                    f"(kcpo_gym.envs.compiled.compiled_dynamics) or callable, got "
                    f"{type(dynamics).__name__}")


@functools.cache
def _pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=numba.config.NUMBA_NUM_THREADS,
                              thread_name_prefix="compiled_box_ddp")


def solve_arrays(dyn: Any, x0: np.ndarray, u: np.ndarray, C: np.ndarray, Cm: np.ndarray,
                 c: np.ndarray, Cf: np.ndarray, cf: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 max_iter: int, tol: float, decrease_tol: float | None = None,
                 ) -> dict[str, np.ndarray]:
    """The kernel on canonical numpy float64 arrays (no checks: the callers validate).

    ``dyn`` a :class:`~kcpo_gym.envs.compiled.CompiledDynamics` (callback dynamics on one
    thread; an exception a callback raised is raised again here); ``x0 [N, n]``; ``u [N, T, m]``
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
    threads = 1 if dyn.python else min(N, numba.get_num_threads())
    with dyn.bound():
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


def box_ddp(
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
    jacobians: Callable[[torch.Tensor, torch.Tensor], tuple[Any, Any]] | None = None,
    decrease_tol: float | None = None,
) -> BoxDDPResult:
    """Batched Box-DDP on nonlinear dynamics (the method: :mod:`kcpo_gym.control.ddp`).

    Args:
        dynamics: an env id or short name (``"KCPO/Pendulum-v0"``, ``"pendulum"``, an engine
            env too), its :class:`~kcpo_gym.envs.compiled.CompiledDynamics`, or a callable
            ``f(x [K, n], u [K, m]) -> [K, n]`` (torch float64, row-independent; differentiable
            unless ``jacobians`` is given), called back one row at a time.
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
            projected-gradient residual is at most ``tol``.
        jacobians: only with a callable ``dynamics``: ``(x [K, n], u [K, m]) -> (A [K, n, n],
            B [K, n, m])``, its Jacobians, used instead of autograd (called with ``K = 1``).
        decrease_tol: ``None`` (the residual alone certifies) or a positive bound, in cost
            units, on the decrease that one more full Box-DDP step predicts at a certified plan.

    Returns:
        :class:`~kcpo_gym.control.ddp.BoxDDPResult` (``x [N, T+1, n]``, ``u [N, T, m]``,
        ``converged``, ``kkt_residual``, ``active [N, T, m]``, ``iterations``, ``cost``,
        ``stuck``), torch tensors in the promoted dtype of the array inputs, on ``x0``'s device.
    """
    from kcpo_gym.envs.compiled import CompiledDynamics

    if not (callable(dynamics) or isinstance(dynamics, (str, CompiledDynamics))):
        raise TypeError(f"dynamics must be an env id, a CompiledDynamics or callable, got "
                        f"{type(dynamics).__name__}")
    if jacobians is not None and not callable(jacobians):
        raise TypeError(f"jacobians must be callable or None, got {type(jacobians).__name__}")
    a = parse_ddp_args(x0, C, c, u_lower, u_upper, horizon, C_final, c_final, u_init,
                       max_iter, tol, decrease_tol)
    n, m = a.x0.shape[1], a.u.shape[2]
    dyn = _dynamics(dynamics, jacobians, n, m, a.x0.device)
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
            f"box_ddp: {n_bad} of {N} elements are not certified converged "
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


#: The name that the recipes of the files it made record (``"solver":
#: "kcpo_gym.control.compiled_box_ddp"``): the same function as :func:`box_ddp`.
compiled_box_ddp = box_ddp
