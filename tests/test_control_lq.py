"""Tests of the exact, differentiable box-constrained LQ layer ``kcpo_gym.control.box_lq``.

The reference is an independent QP posed with the states as variables (cvxpy + Clarabel at tight
tolerances, DPP-compiled once per shape); nothing of the module's condensing is reused.
"""

from __future__ import annotations

import functools
import warnings
import zlib

import cvxpy as cp
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kcpo_gym.control import BoxLQResult, box_lq
from kcpo_gym.control import _qp_kernels as qp_kernels
from kcpo_gym.control import boxqp as boxqp_mod

F64 = torch.float64


# --------------------------------------------------------------------------------------------
# Problem generation and the independent reference
# --------------------------------------------------------------------------------------------


def _stable(rng: np.random.Generator, shape: tuple[int, ...], n: int) -> np.ndarray:
    """Random A with spectral radius ≤ 0.98 (well-conditioned reference problems)."""
    A = rng.standard_normal(shape + (n, n))
    rad = np.abs(np.linalg.eigvals(A)).max(-1)
    return A / np.maximum(rad, 1.0)[..., None, None] * 0.98


def _chol_factor(rng: np.random.Generator, shape: tuple[int, ...], k: int, n: int) -> np.ndarray:
    """Lower-triangular L with C = L Lᵀ PSD; the control block (last k-n) is PD."""
    L = np.tril(rng.standard_normal(shape + (k, k))) * 0.6
    d = np.arange(k)
    L[..., d, d] = np.abs(L[..., d, d]) + 0.1
    if rng.random() < 0.3:  # a rank-deficient state block: PSD but singular C_xx
        L[..., : max(n - 1, 1), 0] = 0.0
        L[..., 0, 0] = 0.0
    return L


class Problem:
    """One batch of box-LQ problems: the arguments for ``box_lq`` and per-element full arrays."""

    def __init__(
        self,
        rng,
        N,
        T,
        n,
        m,
        *,
        A_mode="batch",
        C_mode="batch",
        f_mode="none",
        terminal=True,
        bound_mode="batch",
        tight=False,
    ):
        self.N, self.T, self.n, self.m = N, T, n, m
        shp = {"shared": (), "batch": (N,), "time": (N, T)}
        A = _stable(rng, shp[A_mode], n)
        B = rng.standard_normal(shp[A_mode] + (n, m))
        L = _chol_factor(rng, shp[C_mode], n + m, n)
        c = rng.standard_normal(shp[C_mode] + (n + m,))
        f = None if f_mode == "none" else 0.3 * rng.standard_normal(shp[f_mode] + (n,))
        x0 = 2.0 * rng.standard_normal((N, n))
        Lf = _chol_factor(rng, (N,), n, 0) if terminal else None
        cf = rng.standard_normal((N, n)) if terminal else None
        if tight:
            centre = rng.uniform(-1.0, 1.0, (N, T, m))
            half = rng.uniform(1e-3, 0.05, (N, T, m))
            lo, hi = centre - half, centre + half
        else:
            lo = -rng.uniform(0.1, 1.0, (N, T, m))
            hi = rng.uniform(0.1, 1.0, (N, T, m))
        if bound_mode == "scalar":
            lo, hi = float(lo.min()), float(hi.max())
        elif bound_mode == "vector":
            lo, hi = lo.min((0, 1)), hi.max((0, 1))
        elif bound_mode == "batch":
            lo, hi = lo.min(1), hi.max(1)
        self.np = {
            "x0": x0,
            "A": A,
            "B": B,
            "L": L,
            "c": c,
            "f": f,
            "Lf": Lf,
            "cf": cf,
            "lo": lo,
            "hi": hi,
        }
        C = L @ np.swapaxes(L, -1, -2)
        Cf = Lf @ np.swapaxes(Lf, -1, -2) if terminal else None
        t = lambda a: None if a is None else torch.as_tensor(a, dtype=F64)  # noqa: E731
        self.args = dict(
            x0=t(x0),
            A=t(A),
            B=t(B),
            C=t(C),
            c=t(c),
            u_lower=t(lo) if not isinstance(lo, float) else lo,
            u_upper=t(hi) if not isinstance(hi, float) else hi,
            f=t(f),
            C_final=t(Cf),
            c_final=t(cf),
            horizon=T,
        )

    def element(self, i: int) -> dict[str, np.ndarray]:
        """Full per-element arrays [T, ...] for the reference."""
        T, m = self.T, self.m

        def full(a, tail):
            if a is None:
                return None
            a = np.asarray(a)
            if a.ndim == tail:  # shared by the batch and over time
                return np.broadcast_to(a, (T,) + a.shape)
            if a.ndim == tail + 1:  # [N, ...]
                return np.broadcast_to(a[i], (T,) + a.shape[1:])
            return a[i]

        p = self.np
        lo = np.broadcast_to(np.asarray(full(p["lo"], 1) if np.ndim(p["lo"]) else p["lo"]), (T, m))
        hi = np.broadcast_to(np.asarray(full(p["hi"], 1) if np.ndim(p["hi"]) else p["hi"]), (T, m))
        return {
            "x0": p["x0"][i],
            "A": full(p["A"], 2),
            "B": full(p["B"], 2),
            "L": full(p["L"], 2),
            "c": full(p["c"], 1),
            "f": full(p["f"], 1),
            "Lf": None if p["Lf"] is None else p["Lf"][i],
            "cf": None if p["cf"] is None else p["cf"][i],
            "lo": lo,
            "hi": hi,
        }


@functools.cache
def _reference(T: int, n: int, m: int):
    """DPP-compiled reference QP with states as variables: returns (problem, params, X, U)."""
    X = cp.Variable((T + 1, n))
    U = cp.Variable((T, m))
    P = {
        "x0": cp.Parameter(n),
        "A": [cp.Parameter((n, n)) for _ in range(T)],
        "B": [cp.Parameter((n, m)) for _ in range(T)],
        "f": [cp.Parameter(n) for _ in range(T)],
        "L": [cp.Parameter((n + m, n + m)) for _ in range(T)],
        "c": [cp.Parameter(n + m) for _ in range(T)],
        "Lf": cp.Parameter((n, n)),
        "cf": cp.Parameter(n),
        "lo": cp.Parameter((T, m)),
        "hi": cp.Parameter((T, m)),
    }
    cons = [X[0] == P["x0"], U >= P["lo"], U <= P["hi"]]
    obj = 0
    for t in range(T):
        cons.append(X[t + 1] == P["A"][t] @ X[t] + P["B"][t] @ U[t] + P["f"][t])
        tau = cp.hstack([X[t], U[t]])
        obj = obj + 0.5 * cp.sum_squares(P["L"][t].T @ tau) + P["c"][t] @ tau
    obj = obj + 0.5 * cp.sum_squares(P["Lf"].T @ X[T]) + P["cf"] @ X[T]
    prob = cp.Problem(cp.Minimize(obj), cons)
    assert prob.is_dpp()
    return prob, P, X, U


def reference_solve(e: dict[str, np.ndarray], T: int, n: int, m: int) -> tuple[np.ndarray, ...]:
    prob, P, X, U = _reference(T, n, m)
    P["x0"].value = e["x0"]
    for t in range(T):
        P["A"][t].value = np.ascontiguousarray(e["A"][t])
        P["B"][t].value = np.ascontiguousarray(e["B"][t])
        P["f"][t].value = np.zeros(n) if e["f"] is None else np.ascontiguousarray(e["f"][t])
        P["L"][t].value = np.ascontiguousarray(e["L"][t])
        P["c"][t].value = np.ascontiguousarray(e["c"][t])
    P["Lf"].value = np.zeros((n, n)) if e["Lf"] is None else e["Lf"]
    P["cf"].value = np.zeros(n) if e["cf"] is None else e["cf"]
    P["lo"].value = np.ascontiguousarray(e["lo"])
    P["hi"].value = np.ascontiguousarray(e["hi"])
    prob.solve(
        solver=cp.CLARABEL,
        tol_gap_abs=1e-13,
        tol_gap_rel=1e-13,
        tol_feas=1e-13,
        tol_ktratio=1e-10,
        max_iter=400,
    )
    assert prob.status == cp.OPTIMAL, prob.status
    return X.value, U.value, prob.value


def stage_cost(x, u, e) -> float:
    """Objective of element ``e`` evaluated independently in numpy."""
    J = 0.0
    for t in range(u.shape[0]):
        tau = np.concatenate([x[t], u[t]])
        J += 0.5 * np.sum((e["L"][t].T @ tau) ** 2) + e["c"][t] @ tau
    if e["Lf"] is not None:
        J += 0.5 * np.sum((e["Lf"].T @ x[-1]) ** 2) + e["cf"] @ x[-1]
    return float(J)


def check_against_reference(prob: Problem, sol: BoxLQResult, tol: float = 1e-6) -> None:
    N, T, n, m = prob.N, prob.T, prob.n, prob.m
    assert sol.u.shape == (N, T, m) and sol.x.shape == (N, T + 1, n)
    assert sol.converged.shape == (N,) and sol.converged.dtype == torch.bool
    assert sol.active.shape == (N, T, m) and sol.active.dtype == torch.bool
    assert bool(sol.converged.all())
    for i in range(N):
        e = prob.element(i)
        Xr, Ur, Jr = reference_solve(e, T, n, m)
        u = sol.u[i].numpy()
        x = sol.x[i].numpy()
        assert np.abs(u - Ur).max() <= tol, (i, np.abs(u - Ur).max())
        assert np.abs(x - Xr).max() <= tol * max(1.0, np.abs(Xr).max())
        # Bounds hold exactly, states follow the dynamics, cost matches the reference optimum.
        assert np.all(u >= e["lo"]) and np.all(u <= e["hi"])
        for t in range(T):
            ft = 0.0 if e["f"] is None else e["f"][t]
            np.testing.assert_allclose(
                x[t + 1], e["A"][t] @ x[t] + e["B"][t] @ u[t] + ft, rtol=1e-10, atol=1e-10
            )
        np.testing.assert_allclose(x[0], e["x0"], rtol=0, atol=0)
        assert stage_cost(x, u, e) <= Jr + 1e-7 * max(1.0, abs(Jr))
        at_bound = (u == e["lo"]) | (u == e["hi"])
        assert np.array_equal(sol.active[i].numpy(), at_bound)


# --------------------------------------------------------------------------------------------
# Agreement with the reference QP (hundreds of random problems)
# --------------------------------------------------------------------------------------------

FAMILIES = [
    # (T, n, m, A_mode, C_mode, f_mode, terminal, bound_mode, tight)
    (1, 3, 1, "batch", "batch", "none", True, "batch", False),
    (5, 2, 1, "shared", "shared", "shared", True, "scalar", False),
    (5, 4, 2, "batch", "batch", "batch", True, "time", False),
    (8, 3, 2, "time", "time", "time", True, "time", False),
    (10, 6, 1, "batch", "batch", "none", False, "vector", False),
    (10, 5, 2, "batch", "time", "time", True, "batch", False),
    (12, 4, 1, "time", "batch", "batch", True, "time", True),
    (15, 8, 2, "batch", "batch", "none", True, "time", True),
    (20, 6, 1, "batch", "batch", "none", True, "batch", False),
    (20, 8, 2, "batch", "batch", "batch", True, "time", False),
    (20, 8, 2, "time", "time", "time", True, "time", False),
    (20, 7, 2, "shared", "batch", "none", True, "time", True),
    (6, 2, 2, "shared", "shared", "none", False, "vector", False),
]


@pytest.mark.parametrize(
    "family",
    FAMILIES,
    ids=lambda f: "T{}n{}m{}-A{}-C{}-f{}-{}{}".format(
        f[0], f[1], f[2], f[3], f[4], f[5], f[7], "-tight" if f[8] else ""
    ),
)
def test_matches_reference_qp(family):
    T, n, m, A_mode, C_mode, f_mode, terminal, bound_mode, tight = family
    rng = np.random.default_rng(zlib.crc32(repr(family).encode()))
    prob = Problem(
        rng,
        24,
        T,
        n,
        m,
        A_mode=A_mode,
        C_mode=C_mode,
        f_mode=f_mode,
        terminal=terminal,
        bound_mode=bound_mode,
        tight=tight,
    )
    sol = box_lq(**prob.args)
    check_against_reference(prob, sol)
    if tight:
        assert sol.active.float().mean() > 0.5  # most controls active
    else:
        assert sol.active.any() and not sol.active.all()


def test_kkt_residual_is_small_and_reported():
    rng = np.random.default_rng(7)
    prob = Problem(rng, 16, 10, 4, 2, bound_mode="time")
    sol = box_lq(**prob.args)
    assert sol.kkt_residual.shape == (16,)
    assert float(sol.kkt_residual.max()) < 1e-9
    assert sol.num_unconverged == 0


# --------------------------------------------------------------------------------------------
# Broadcasting, dtypes, horizon inference
# --------------------------------------------------------------------------------------------


def _small(rng, N=3, T=6, n=3, m=2):
    A = _stable(rng, (), n)
    B = rng.standard_normal((n, m))
    L = _chol_factor(rng, (), n + m, n)
    C = L @ L.T
    c = rng.standard_normal(n + m)
    x0 = rng.standard_normal((N, n))
    return [torch.as_tensor(a, dtype=F64) for a in (x0, A, B, C, c)]


def test_broadcast_forms_agree():
    rng = np.random.default_rng(3)
    N, T, n, m = 3, 6, 3, 2
    x0, A, B, C, c = _small(rng, N, T, n, m)
    f = torch.as_tensor(rng.standard_normal(n), dtype=F64)
    Cf = C[:n, :n].clone()
    cf = c[:n].clone()
    base = box_lq(x0, A, B, C, c, -0.5, 0.4, f=f, C_final=Cf, c_final=cf, horizon=T)
    lo_m = torch.full((m,), -0.5, dtype=F64)
    hi_m = torch.full((m,), 0.4, dtype=F64)
    forms = [
        dict(
            A=A.expand(N, n, n),
            B=B.expand(N, n, m),
            C=C.expand(N, n + m, n + m),
            c=c.expand(N, n + m),
            u_lower=lo_m,
            u_upper=hi_m,
            f=f.expand(N, n),
            horizon=T,
        ),
        dict(
            A=A.expand(N, T, n, n),
            B=B.expand(N, T, n, m),
            C=C.expand(N, T, n + m, n + m),
            c=c.expand(N, T, n + m),
            u_lower=lo_m.expand(N, T, m),
            u_upper=hi_m.expand(N, T, m),
            f=f.expand(N, T, n),
        ),  # horizon inferred
        dict(
            A=A,
            B=B,
            C=C.expand(1, T, n + m, n + m),
            c=c,
            u_lower=lo_m.expand(N, m),
            u_upper=hi_m.expand(N, m),
            f=f,
        ),  # horizon from C's time dim
        dict(
            A=A,
            B=B,
            C=C,
            c=c,
            u_lower=torch.tensor(-0.5, dtype=F64),
            u_upper=torch.tensor(0.4, dtype=F64),
            f=f.expand(1, T, n),
        ),
    ]
    for kw in forms:
        sol = box_lq(
            x0,
            kw["A"],
            kw["B"],
            kw["C"],
            kw["c"],
            kw["u_lower"],
            kw["u_upper"],
            f=kw["f"],
            C_final=Cf.expand(N, n, n),
            c_final=cf.expand(N, n),
            horizon=kw.get("horizon"),
        )
        torch.testing.assert_close(sol.u, base.u, rtol=1e-9, atol=1e-10)
        torch.testing.assert_close(sol.x, base.x, rtol=1e-9, atol=1e-10)
        assert torch.equal(sol.active, base.active)


def test_single_unbatched_x0_and_defaults():
    rng = np.random.default_rng(4)
    x0, A, B, C, c = _small(rng, 1)
    sol = box_lq(x0[0], A, B, C, c, -1.0, 1.0, horizon=4)
    assert sol.u.shape == (1, 4, 2) and sol.x.shape == (1, 5, 3)
    sol2 = box_lq(
        x0,
        A,
        B,
        C,
        c,
        -1.0,
        1.0,
        horizon=4,
        C_final=torch.zeros(3, 3, dtype=F64),
        c_final=torch.zeros(3, dtype=F64),
        f=torch.zeros(3, dtype=F64),
    )
    torch.testing.assert_close(sol.u, sol2.u, rtol=1e-12, atol=1e-12)


def test_float32_inputs_give_float32_close_to_float64():
    rng = np.random.default_rng(5)
    prob = Problem(rng, 8, 10, 5, 2, bound_mode="time")
    a64 = prob.args
    a32 = {k: (v.float() if isinstance(v, torch.Tensor) else v) for k, v in a64.items()}
    s64 = box_lq(**a64)
    s32 = box_lq(**a32)
    assert s32.u.dtype == torch.float32 and s32.x.dtype == torch.float32
    assert s32.kkt_residual.dtype == torch.float32
    assert bool(s32.converged.all())
    # Internal float64: the float32 answer is the float64 optimum of the rounded data.
    ref = box_lq(
        **{k: (v.float().double() if isinstance(v, torch.Tensor) else v) for k, v in a64.items()}
    )
    torch.testing.assert_close(s32.u.double(), ref.u, rtol=0, atol=2e-6)
    torch.testing.assert_close(s32.u.double(), s64.u, rtol=0, atol=1e-3)
    lo, hi = a32["u_lower"], a32["u_upper"]
    assert bool((s32.u >= lo).all() and (s32.u <= hi).all())


def test_mixed_dtypes_promote_to_float64():
    rng = np.random.default_rng(6)
    x0, A, B, C, c = _small(rng)
    sol = box_lq(x0.float(), A, B.float(), C.float(), c.float(), -1.0, 1.0, horizon=3)
    assert sol.u.dtype == torch.float64


def test_numpy_inputs_accepted():
    rng = np.random.default_rng(8)
    x0, A, B, C, c = _small(rng)
    s1 = box_lq(x0.numpy(), A.numpy(), B.numpy(), C.numpy(), c.numpy(), -1.0, 1.0, horizon=3)
    s2 = box_lq(x0, A, B, C, c, -1.0, 1.0, horizon=3)
    torch.testing.assert_close(s1.u, s2.u)


# --------------------------------------------------------------------------------------------
# Gradients: torch.autograd.gradcheck w.r.t. every differentiable input
# --------------------------------------------------------------------------------------------


def _margins(sol, args, u_lo, u_hi):
    """Smallest distance of free controls to the box and smallest |multiplier| of active ones."""
    x0, A, B, f, C, c, Cf, cf = args
    U = sol.u.detach().clone().requires_grad_(True)
    N, T, m = U.shape
    x = x0
    J = 0.0
    for t in range(T):
        At = A[:, t] if A.ndim == 4 else A
        Bt = B[:, t] if B.ndim == 4 else B
        ft = f[:, t] if f.ndim == 3 else f
        Ct = C[:, t] if C.ndim == 4 else C
        ct = c[:, t] if c.ndim == 3 else c
        tau = torch.cat([x, U[:, t]], -1)
        J = J + (0.5 * tau * (Ct @ tau.unsqueeze(-1)).squeeze(-1) + ct * tau).sum()
        x = (At @ x.unsqueeze(-1)).squeeze(-1) + (Bt @ U[:, t].unsqueeze(-1)).squeeze(-1) + ft
    J = J + (0.5 * x * (Cf @ x.unsqueeze(-1)).squeeze(-1) + cf * x).sum()
    (g,) = torch.autograd.grad(J, U)
    lo = u_lo.expand(N, T, m)
    hi = u_hi.expand(N, T, m)
    free = ~sol.active
    U = U.detach()
    d_free = torch.minimum(U - lo, hi - U)[free].min() if free.any() else torch.tensor(1.0)
    lam = g.abs()[sol.active].min() if sol.active.any() else torch.tensor(1.0)
    return float(d_free), float(lam), g.detach()


def _gradcheck_problem(seed, time_varying, want_active, f_mode):
    rng = np.random.default_rng(seed)
    N, T, n, m = 2, 3, 2, 2
    shp = (N, T) if time_varying else (N,)
    t = lambda a: torch.as_tensor(a, dtype=F64).requires_grad_(True)  # noqa: E731
    x0 = t(rng.standard_normal((N, n)))
    A = t(_stable(rng, shp, n))
    B = t(rng.standard_normal(shp + (n, m)))
    fshape = {"shared": (N,), "time": (N, T)}[f_mode]
    f = t(0.3 * rng.standard_normal(fshape + (n,)))
    L = t(np.tril(rng.standard_normal((N, T, n + m, n + m))) * 0.6)
    c = t(rng.standard_normal((N, T, n + m)))
    Lf = t(np.tril(rng.standard_normal((N, n, n))) * 0.6)
    cf = t(rng.standard_normal((N, n)))
    width = 0.3 if want_active else 50.0
    lo = t(-width * rng.uniform(0.5, 1.5, (N, T, m)))
    hi = t(width * rng.uniform(0.5, 1.5, (N, T, m)))
    return x0, A, B, f, L, c, Lf, cf, lo, hi


def _lq_from_factors(x0, A, B, f, L, c, Lf, cf, lo, hi):
    eye = 0.2 * torch.eye(L.shape[-1], dtype=F64)
    C = L.tril() @ L.tril().transpose(-1, -2) + eye
    Cf = Lf.tril() @ Lf.tril().transpose(-1, -2)
    return box_lq(x0, A, B, C, c, lo, hi, f=f, C_final=Cf, c_final=cf)


@pytest.mark.parametrize("time_varying", [False, True], ids=["invariant", "time-varying"])
@pytest.mark.parametrize("want_active", [False, True], ids=["free", "active"])
def test_gradcheck_all_inputs(time_varying, want_active):
    # Deterministic search for a seed whose solution is away from kinks (finite differences
    # must not change the active set), then gradcheck w.r.t. all ten inputs at once.
    for seed in range(50):
        inputs = _gradcheck_problem(
            seed, time_varying, want_active, "time" if seed % 2 else "shared"
        )
        with torch.no_grad():
            sol = _lq_from_factors(*inputs)
        x0, A, B, f, L, c, Lf, cf, lo, hi = inputs
        C = L.tril() @ L.tril().transpose(-1, -2) + 0.2 * torch.eye(4, dtype=F64)
        Cf = Lf.tril() @ Lf.tril().transpose(-1, -2)
        d_free, lam, _ = _margins(sol, (x0, A, B, f, C, c, Cf, cf), lo.detach(), hi.detach())
        n_act = int(sol.active.sum())
        if want_active and not (2 <= n_act <= 7):
            continue
        if not want_active and n_act:
            continue
        if d_free > 1e-2 and lam > 1e-2:
            break
    else:
        pytest.fail("no well-separated problem found")

    def fn(*inp):
        s = _lq_from_factors(*inp)
        return s.u, s.x

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)
    if want_active:  # the bounds do receive gradient when active
        s = _lq_from_factors(*inputs)
        s.u.sum().backward()
        assert inputs[8].grad.abs().sum() + inputs[9].grad.abs().sum() > 0


def test_gradient_flows_to_active_bound_and_tie_rule():
    """A control whose unconstrained optimum sits exactly at its bound is active (tie rule)."""
    rng = np.random.default_rng(11)
    x0, A, B, C, c = _small(rng, 1, 4, 3, 1)
    C = C[:4, :4].clone()
    C[3, 3] += 1.0
    c = c[:4].clone()
    B = B[:, :1].contiguous()
    free = box_lq(x0, A, B, C, c, -1e3, 1e3, horizon=4)
    assert not free.active.any()
    hi = torch.full((1, 4, 1), 1e3, dtype=F64)
    hi[0, 2, 0] = free.u[0, 2, 0]  # tie: the bound equals the unconstrained optimum
    hi.requires_grad_(True)
    sol = box_lq(x0, A, B, C, c, -1e3, hi, horizon=4)
    torch.testing.assert_close(sol.u, free.u, rtol=0, atol=1e-9)
    assert bool(sol.active[0, 2, 0]) and int(sol.active.sum()) == 1
    assert sol.u[0, 2, 0] == hi[0, 2, 0]
    sol.u[0, 2, 0].backward()
    assert hi.grad[0, 2, 0].item() == pytest.approx(1.0, abs=1e-12)
    assert hi.grad.abs().sum().item() == pytest.approx(1.0, abs=1e-12)


def test_unconverged_elements_are_flagged_counted_and_detached(monkeypatch):
    rng = np.random.default_rng(12)
    prob = Problem(rng, 4, 6, 3, 2, bound_mode="time")
    args = dict(prob.args)
    args["c"] = args["c"].clone().requires_grad_(True)
    monkeypatch.setattr(boxqp_mod, "_TOL_KKT", -1.0)  # nothing can pass verification
    monkeypatch.setattr(boxqp_mod, "PN_MAX_ITER", 3)
    with pytest.warns(RuntimeWarning, match="4 of 4 elements did not converge"):
        sol = box_lq(**args)
    assert not bool(sol.converged.any()) and sol.num_unconverged == 4
    assert bool(torch.isfinite(sol.u).all()) and bool(torch.isfinite(sol.x).all())
    lo, hi = args["u_lower"], args["u_upper"]
    assert bool((sol.u >= lo).all() and (sol.u <= hi).all())
    sol.u.sum().backward()
    assert float(args["c"].grad.abs().sum()) == 0.0  # documented: zero gradient


# --------------------------------------------------------------------------------------------
# Property-based tests (hypothesis): KKT optimality certificate, feasibility, dynamics
# --------------------------------------------------------------------------------------------


def _torch_cost(U, x0, A, B, C, c, Cf, cf, f):
    """Cost of controls U via an independent torch rollout (shared-over-time A, B, C, c, f)."""
    x = x0
    J = torch.zeros(x0.shape[0], dtype=F64)
    for t in range(U.shape[1]):
        tau = torch.cat([x, U[:, t]], -1)
        J = J + (0.5 * tau * (tau @ C.transpose(-1, -2)) + tau * c).sum(-1)
        x = x @ A.transpose(-1, -2) + U[:, t] @ B.transpose(-1, -2) + f
    return J + (0.5 * x * (x @ Cf.transpose(-1, -2)) + x * cf).sum(-1)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    N=st.integers(1, 4),
    T=st.integers(1, 7),
    n=st.integers(1, 5),
    m=st.integers(1, 3),
    seed=st.integers(0, 2**32 - 1),
    scale=st.floats(0.05, 20.0),
    width=st.floats(1e-3, 5.0),
    offset=st.floats(-2.0, 2.0),
)
def test_property_kkt_and_global_optimality(N, T, n, m, seed, scale, width, offset):
    rng = np.random.default_rng(seed)
    t = lambda a: torch.as_tensor(a, dtype=F64)  # noqa: E731
    A = t(_stable(rng, (), n))
    B = t(rng.standard_normal((n, m)))
    L = t(_chol_factor(rng, (), n + m, n)) * np.sqrt(scale)
    C = L @ L.T
    c = t(rng.standard_normal(n + m)) * scale
    Lf = t(_chol_factor(rng, (), n, 0))
    Cf = Lf @ Lf.T
    cf = t(rng.standard_normal(n))
    f = t(0.2 * rng.standard_normal(n))
    x0 = t(rng.standard_normal((N, n)))
    lo = t(offset - width * rng.uniform(0.0, 1.0, (N, T, m)))
    hi = lo + width * t(rng.uniform(0.1, 1.0, (N, T, m)))
    sol = box_lq(x0, A, B, C, c, lo, hi, f=f, C_final=Cf, c_final=cf)
    assert sol.u.shape == (N, T, m)
    assert bool(sol.converged.all())
    assert bool((sol.u >= lo).all() and (sol.u <= hi).all())
    # States follow the dynamics.
    xn = sol.x[:, :-1] @ A.T + sol.u @ B.T + f
    torch.testing.assert_close(sol.x[:, 1:], xn, rtol=1e-9, atol=1e-9)
    # KKT certificate from an independent gradient: free → g = 0, at hi → g ≤ 0, at lo → g ≥ 0.
    U = sol.u.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(_torch_cost(U, x0, A, B, C, c, Cf, cf, f).sum(), U)
    gs = 1e-7 * (1.0 + g.abs().max())
    at_lo = sol.u == lo
    at_hi = sol.u == hi
    free = ~(at_lo | at_hi)
    assert bool((g[free].abs() <= gs).all())
    assert bool((g[at_lo] >= -gs).all()) and bool((g[at_hi] <= gs).all())
    # Convex problem + KKT ⇒ no feasible point is better.
    J = _torch_cost(sol.u, x0, A, B, C, c, Cf, cf, f)
    gen = torch.Generator().manual_seed(seed % 1000)
    for _ in range(5):
        V = lo + (hi - lo) * torch.rand(lo.shape, dtype=F64, generator=gen)
        Jv = _torch_cost(V, x0, A, B, C, c, Cf, cf, f)
        assert bool((J <= Jv + 1e-9 * (1 + Jv.abs())).all())


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------


def _valid():
    rng = np.random.default_rng(21)
    x0, A, B, C, c = _small(rng, 2, 4, 3, 2)
    return dict(x0=x0, A=A, B=B, C=C, c=c, u_lower=-1.0, u_upper=1.0, horizon=4)


@pytest.mark.parametrize(
    "name,value,match",
    [
        ("u_lower", 1.0, "u_lower"),
        ("u_upper", -1.0, "u_lower"),
        ("u_lower", torch.tensor([1.0, -1.0], dtype=F64), "u_lower"),
        ("x0", torch.full((2, 3), float("nan"), dtype=F64), "x0"),
        ("A", torch.full((3, 3), float("inf"), dtype=F64), "A"),
        ("c", torch.tensor([0.0, 0.0, 0.0, float("nan"), 0.0], dtype=F64), "c"),
        ("u_upper", float("inf"), "u_upper"),
        ("A", torch.eye(4, dtype=F64), "A"),
        ("B", torch.ones(4, 2, dtype=F64), "B"),
        ("C", torch.eye(4, dtype=F64), "C"),
        ("c", torch.ones(4, dtype=F64), "c"),
        ("x0", torch.ones(2, 3, 1, dtype=F64), "x0"),
        ("A", torch.eye(3, dtype=F64).expand(5, 3, 3), "A"),
        ("u_lower", torch.zeros(2, 5, 2, dtype=F64) - 1, "u_lower"),
        ("u_lower", torch.zeros(3, dtype=F64) - 1, "u_lower"),
        ("f", torch.ones(4, dtype=F64), "f"),
        ("C_final", torch.eye(2, dtype=F64), "C_final"),
        ("c_final", torch.ones(2, 5, dtype=F64), "c_final"),
        ("horizon", 0, "horizon"),
    ],
)
def test_bad_input_raises_value_error_naming_argument(name, value, match):
    kw = _valid()
    kw[name] = value
    with pytest.raises(ValueError, match=match):
        box_lq(**kw)


def test_non_pd_control_block_and_non_psd_cost_raise():
    kw = _valid()
    C = kw["C"].clone()
    C[3:, 3:] = torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=F64)
    kw["C"] = C
    with pytest.raises(ValueError, match=r"^C: the control block"):
        box_lq(**kw)
    kw = _valid()
    C = kw["C"].clone()
    C[:3, :3] = -50.0 * torch.eye(3, dtype=F64)  # indefinite state block: non-convex
    kw["C"] = C
    with pytest.raises(ValueError, match="C"):
        box_lq(**kw)


def test_missing_horizon_and_mismatched_horizons():
    kw = _valid()
    del kw["horizon"]
    with pytest.raises(ValueError, match="horizon"):
        box_lq(**kw)
    kw = _valid()
    kw["A"] = kw["A"].expand(2, 4, 3, 3)
    kw["c"] = kw["c"].expand(2, 5, 5)
    kw.pop("horizon")
    with pytest.raises(ValueError, match="horizon"):
        box_lq(**kw)


@pytest.mark.parametrize(
    "name,value",
    [
        ("x0", "abc"),
        ("A", object()),
        ("u_lower", "low"),
        ("C", None),
        ("x0", torch.ones(2, 3) > 0),
        ("horizon", 2.5),
    ],
)
def test_wrong_types_raise_type_error(name, value):
    kw = _valid()
    kw[name] = value
    with pytest.raises(TypeError, match=name):
        box_lq(**kw)


def test_only_symmetric_parts_of_costs_matter():
    rng = np.random.default_rng(31)
    prob = Problem(rng, 5, 6, 3, 2, bound_mode="time")
    args = dict(prob.args)
    base = box_lq(**args)
    skewC = torch.as_tensor(rng.standard_normal((5, 5)), dtype=F64)
    skewF = torch.as_tensor(rng.standard_normal((3, 3)), dtype=F64)
    args["C"] = args["C"] + (skewC - skewC.T)
    args["C_final"] = args["C_final"] + (skewF - skewF.T)
    sol = box_lq(**args)
    torch.testing.assert_close(sol.u, base.u, rtol=1e-9, atol=1e-10)


def _kcpo_like(N, T, n, m, seed, x0_scale):
    """Block-rotation A, C = LLᵀ + 1e-3 I (the benchmark's problems)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(N, n // 2, generator=g, dtype=F64) - 0.5
    b = 6.0 * torch.rand(N, n // 2, generator=g, dtype=F64) - 3.0
    r, dt = torch.exp(a * 0.05), 0.05
    A = torch.zeros(N, n, n, dtype=F64)
    for k in range(n // 2):
        cb, sb = torch.cos(b[:, k] * dt), torch.sin(b[:, k] * dt)
        A[:, 2 * k, 2 * k], A[:, 2 * k, 2 * k + 1] = r[:, k] * cb, -r[:, k] * sb
        A[:, 2 * k + 1, 2 * k], A[:, 2 * k + 1, 2 * k + 1] = r[:, k] * sb, r[:, k] * cb
    B = torch.randn(N, n, m, generator=g, dtype=F64)
    L = torch.randn(N, n + m, n + m, generator=g, dtype=F64).tril()
    c = torch.randn(N, n + m, generator=g, dtype=F64)
    x0 = x0_scale * torch.randn(N, n, generator=g, dtype=F64)
    return x0, A, B, L, c


def test_saturated_problems_where_pdas_cycles_are_still_exact(monkeypatch):
    """Heavily saturated, strongly coupled problems: PDAS cycles on some elements, which then go
    through the projected-Newton fallback; all must still match the reference."""
    x0, A, B, L, c = _kcpo_like(100, 20, 8, 2, 1009, 10.0)
    C = L @ L.mT + 1e-3 * torch.eye(10, dtype=F64)
    calls = []
    orig = boxqp_mod._projected_newton

    def spy(H, *a):
        calls.append(H.shape[0])
        return orig(H, *a)

    monkeypatch.setattr(boxqp_mod, "_projected_newton", spy)
    sol = box_lq(x0, A, B, C, c, -1.0, 1.0, horizon=20, C_final=C[:, :8, :8], c_final=c[:, :8])
    assert calls and bool(sol.converged.all())
    assert sol.active.double().mean() > 0.2
    Lf = torch.linalg.cholesky(C[:, :8, :8])
    for i in range(100):
        e = {
            "x0": x0[i].numpy(),
            "A": A[i].expand(20, 8, 8).numpy(),
            "B": B[i].expand(20, 8, 2).numpy(),
            "f": None,
            "L": torch.linalg.cholesky(C[i]).expand(20, 10, 10).numpy(),
            "c": c[i].expand(20, 10).numpy(),
            "Lf": Lf[i].numpy(),
            "cf": c[i, :8].numpy(),
            "lo": -np.ones((20, 2)),
            "hi": np.ones((20, 2)),
        }
        _, Ur, _ = reference_solve(e, 20, 8, 2)
        assert np.abs(sol.u[i].numpy() - Ur).max() <= 1e-6


def test_gradcheck_batch_mixing_none_few_and_many_active():
    """One batch whose elements have no active control (the batched solve alone), a few (the
    Schur complement with the columns of H⁻¹ kept by the forward) and many (a Cholesky of the
    free block): the backward solves each element by its own path, and the gradient must still
    match finite differences for every element."""
    x0, A, B, L, c = _kcpo_like(3, 20, 4, 2, 5, 1.0)
    x0 = x0 * torch.tensor([[30.0], [0.3], [2.0]], dtype=F64)
    C = L @ L.mT + 1e-3 * torch.eye(6, dtype=F64)
    sol = box_lq(x0, A, B, C, c, -1.0, 1.0, horizon=20)
    n_act = sol.active.sum((1, 2)).tolist()
    schur_max = qp_kernels._SCHUR_MAX
    assert n_act[0] > schur_max and n_act[1] == 0 and 0 < n_act[2] <= schur_max, n_act

    def fn(x0, c, lo, hi):
        s = box_lq(x0, A, B, C, c, lo, hi, horizon=20)
        return s.u, s.x

    lo = torch.full((3, 20, 2), -1.0, dtype=F64, requires_grad=True)
    hi = torch.full((3, 20, 2), 1.0, dtype=F64, requires_grad=True)
    inputs = (x0.clone().requires_grad_(True), c.clone().requires_grad_(True), lo, hi)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize(
    "time_varying, pattern",
    [(False, "dense"), (True, "dense"), (False, "block"), (False, "upper"), (True, "some-steps")],
)
def test_riccati_factor_is_the_cholesky_factor_of_the_condensed_hessian(time_varying, pattern):
    """L Lᵀ from the compiled Riccati sweep equals the Hessian of J(U) (by autograd), in the
    documented time-reversed order, and q equals ∇J(0) — for dense A and for A with exact zeros
    (2×2-block diagonal, triangular, a pattern changing over time), which the sweep skips."""
    from kcpo_gym.control._condense import batch_last_lq, factored_qp, riccati_order
    from kcpo_gym.control.lq import parse_lq_args

    rng = np.random.default_rng(21)
    N, T, n, m = 3, 5, 5, 2
    shp = (N, T) if time_varying else (N,)
    A = torch.as_tensor(_stable(rng, shp, n))
    blocks = torch.block_diag(*[torch.ones(2, 2)] * (n // 2), torch.ones(n % 2, n % 2)).to(F64)
    upper = torch.triu(torch.ones(n, n, dtype=F64))  # rows and columns sparse differently
    steps = torch.where(torch.arange(T).view(T, 1, 1) % 2 == 0, upper, blocks)
    A = A * {"dense": 1.0, "block": blocks, "upper": upper, "some-steps": steps}[pattern]
    B = torch.as_tensor(rng.standard_normal(shp + (n, m)))
    f = torch.as_tensor(rng.standard_normal((N, T, n)))
    Lc = torch.as_tensor(np.tril(rng.standard_normal((N, T, n + m, n + m))))
    C = Lc @ Lc.mT + 0.1 * torch.eye(n + m, dtype=F64)
    c = torch.as_tensor(rng.standard_normal((N, T, n + m)))
    Cf = torch.eye(n, dtype=F64).expand(N, n, n) * 2.0
    cf = torch.as_tensor(rng.standard_normal((N, n)))
    x0 = torch.as_tensor(rng.standard_normal((N, n)))
    p = parse_lq_args(x0, A, B, C, c, -1.0, 1.0, f, Cf, cf, None)
    bl = batch_last_lq(p["x0"], p["A"], p["B"], p["f"], p["Cs"], p["c"], p["Cfs"], p["cf"])
    L, q = factored_qp(bl, T)
    L = torch.from_numpy(L.copy()).permute(2, 0, 1).tril()
    perm = torch.from_numpy(riccati_order(T, m))
    for e in range(N):

        def J(U, e=e):
            x, total = x0[e], 0.0
            for t in range(T):
                At = A[e, t] if time_varying else A[e]
                Bt = B[e, t] if time_varying else B[e]
                tau = torch.cat([x, U[t]])
                total = total + 0.5 * tau @ C[e, t] @ tau + c[e, t] @ tau
                x = At @ x + Bt @ U[t] + f[e, t]
            return total + 0.5 * x @ Cf[e] @ x + cf[e] @ x

        U0 = torch.zeros(T, m, dtype=F64)
        H = torch.autograd.functional.hessian(J, U0).reshape(T * m, T * m)
        g = torch.autograd.functional.jacobian(J, U0).reshape(T * m)
        torch.testing.assert_close(L[e] @ L[e].T, H[perm][:, perm], rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(torch.from_numpy(q[e]), g, rtol=1e-10, atol=1e-10)


def test_work_arrays_reused_across_calls_do_not_change_earlier_gradients():
    """The forward keeps per-thread work arrays between calls; a solve whose backward is still
    pending must not be affected by another solve of the same shape in between."""
    x0, A, B, L, c = _kcpo_like(4, 8, 4, 2, 31, 3.0)
    C = L @ L.mT + 1e-2 * torch.eye(6, dtype=F64)
    kw = dict(horizon=8, C_final=C[:, :4, :4])

    def grads(interleave: bool):
        x0g = x0.clone().requires_grad_(True)
        sol = box_lq(x0g, A, B, C, c, -1.0, 1.0, **kw)
        if interleave:
            with torch.no_grad():
                box_lq(-3.0 * x0, 0.5 * A, B, C, -c, -0.5, 0.5, **kw)
            box_lq(x0 + 1.0, A, B, C, c, -1.0, 1.0, **kw)
        (sol.u.square().sum() + sol.x.sum()).backward()
        return x0g.grad

    torch.testing.assert_close(grads(True), grads(False), rtol=0, atol=0)


# --------------------------------------------------------------------------------------------
# Per-element answers: scales, tolerances and the KKT residual are the element's own
# --------------------------------------------------------------------------------------------


def _mixed_magnitude_batch(seed: int, N: int = 12, T: int = 6, n: int = 4, m: int = 2):
    """Boxes from ±1 to ±1e8 (per element, asymmetric, per time step), free and saturated
    elements, A dense or 2×2-block diagonal; element 0 has a control 1e-4 inside a ±10 box
    and element 1 a ±1e7 box."""
    rng = np.random.default_rng(seed)
    A = _stable(rng, (N,), n)
    A[::3] *= np.kron(np.eye(n // 2), np.ones((2, 2)))
    B = rng.standard_normal((N, n, m))
    L = np.tril(rng.standard_normal((N, n + m, n + m)))
    C = L @ np.swapaxes(L, -1, -2) + 0.1 * np.eye(n + m)
    c = rng.standard_normal((N, n + m))
    x0 = 3.0 * rng.standard_normal((N, n))
    mags = 10.0 ** (np.arange(N) % 9)[:, None, None]
    lo = -mags * rng.uniform(0.3, 1.0, (N, T, m))
    hi = mags * rng.uniform(0.3, 1.0, (N, T, m))
    x0[::4] *= 30.0  # saturate some of the small boxes
    t = lambda a: torch.as_tensor(a, dtype=F64)  # noqa: E731
    args = dict(x0=t(x0), A=t(A), B=t(B), C=t(C), c=t(c), u_lower=t(lo), u_upper=t(hi))
    # Element 0: its free optimum's largest control sits 1e-4 inside a ±10 box.
    free = box_lq(**{k: v[:1] for k, v in args.items() if k not in ("u_lower", "u_upper")},
                  u_lower=-1e6, u_upper=1e6, horizon=T)
    args["x0"][0] *= (10.0 - 1e-4) / float(free.u[0].abs().max())
    args["u_lower"][0], args["u_upper"][0] = -10.0, 10.0
    args["u_lower"][1], args["u_upper"][1] = -1e7, 1e7
    return args


def test_batch_mates_never_change_an_answer_or_gradient():
    """Every element of a batch mixing bound magnitudes 1e0..1e8 (and free / saturated
    elements, dense / structured A) equals, bit for bit, the element solved alone: solution,
    active set, residual, flag and gradients."""
    args = _mixed_magnitude_batch(3)
    N, T, m = args["u_lower"].shape
    n = args["x0"].shape[1]
    rng = np.random.default_rng(4)
    wu = torch.as_tensor(rng.standard_normal((N, T, m)))
    wx = torch.as_tensor(rng.standard_normal((N, T + 1, n)))

    def solve(sl):
        leaves = {k: v[sl].clone().requires_grad_(True) for k, v in args.items()}
        sol = box_lq(**leaves)
        ((sol.u * wu[sl]).sum() + (sol.x * wx[sl]).sum()).backward()
        return sol, {k: v.grad for k, v in leaves.items()}

    batch, gbatch = solve(slice(None))
    assert bool(batch.converged.all())
    n_act = batch.active.sum((1, 2))
    assert bool((n_act == 0).any()) and bool((n_act > 0).any())
    assert not bool(batch.active[0].any())  # 1e-4 inside ±10: free, whatever element 1's box
    for i in range(N):
        alone, galone = solve(slice(i, i + 1))
        for field in ("x", "u", "converged", "kkt_residual", "active"):
            assert torch.equal(getattr(alone, field)[0], getattr(batch, field)[i]), (i, field)
        for k in args:
            assert torch.equal(galone[k][0], gbatch[k][i]), (i, k)


def test_kkt_residual_is_the_documented_dimensionless_residual(monkeypatch):
    """With the solver stopped early (clipped unconstrained solution, no fallback), the reported
    residual equals max_i |u_i − clip(u_i − g_i/H_ii, lo_i, hi_i)| / (1 + max(|lo_i|, |hi_i|))
    computed independently (H, g by autograd), and `converged` is exactly residual <= 1e-9."""
    rng = np.random.default_rng(13)
    N, T, n, m = 6, 5, 3, 2
    x0, A, B, C, c = _small(rng, N, T, n, m)
    x0 = x0 * torch.tensor([0.01, 1.0, 3.0, 3.0, 10.0, 10.0], dtype=F64)[:, None]
    mag = torch.tensor([1.0, 1.0, 1.0, 1e3, 1.0, 1e5], dtype=F64).view(N, 1, 1)
    lo = -mag * torch.as_tensor(rng.uniform(0.2, 1.0, (N, T, m)))
    hi = torch.as_tensor(rng.uniform(0.2, 1.0, (N, T, m))).expand(N, T, m).clone()
    monkeypatch.setattr(boxqp_mod, "PDAS_MAX_ITER", 0)
    monkeypatch.setattr(boxqp_mod, "PN_MAX_ITER", 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sol = box_lq(x0, A, B, C, c, lo, hi, horizon=T)
    for e in range(N):

        def J(U, e=e):
            x, total = x0[e], 0.0
            for t in range(T):
                tau = torch.cat([x, U[t]])
                total = total + 0.5 * tau @ C @ tau + c @ tau
                x = A @ x + B @ U[t]
            return total

        U = sol.u[e].clone()
        H = torch.autograd.functional.hessian(J, U).reshape(T * m, T * m)
        g = torch.autograd.functional.jacobian(J, U).reshape(T * m)
        u, l, h = U.reshape(-1), lo[e].reshape(-1), hi[e].reshape(-1)
        step = u - torch.minimum(torch.maximum(u - g / H.diagonal(), l), h)
        res = float((step.abs() / (1.0 + torch.maximum(l.abs(), h.abs()))).max())
        assert float(sol.kkt_residual[e]) == pytest.approx(res, rel=1e-6, abs=1e-11)
        assert bool(sol.converged[e]) == (res <= 1e-9)
    assert not bool(sol.converged.all()) and bool(sol.converged.any())


# --------------------------------------------------------------------------------------------
# float32: the float64 answer of the rounded data
# --------------------------------------------------------------------------------------------


def _env_like(seed: int, N: int, T: int, n: int, m: int):
    """Discretised linear systems with the envs' kind of cost: state weights 1e-1..1e2, control
    penalty 1e-4..1e-3, a goal term, boxes from ±1 to ±100 (float32-representable data)."""
    rng = np.random.default_rng(seed)
    dt = 0.05
    A = np.eye(n) + dt * rng.standard_normal((N, n, n))
    B = dt * rng.standard_normal((N, n, m))
    q = 10.0 ** rng.uniform(-1, 2, (N, n))
    r = 10.0 ** rng.uniform(-4, -3, (N, m))
    C = np.zeros((N, n + m, n + m))
    C[:, range(n), range(n)] = q
    C[:, range(n, n + m), range(n, n + m)] = r
    goal = rng.standard_normal((N, n))
    c = np.concatenate([-q * goal, np.zeros((N, m))], -1)
    x0 = 2.0 * rng.standard_normal((N, n))
    half = 10.0 ** rng.uniform(0, 2, (N, 1, m))
    lo = -half * rng.uniform(0.5, 1.0, (N, T, m))
    hi = half * rng.uniform(0.5, 1.0, (N, T, m))
    t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return dict(x0=t(x0), A=t(A), B=t(B), C=t(C), c=t(c), u_lower=t(lo), u_upper=t(hi),
                C_final=t(C[:, :n, :n]), c_final=t(c[:, :n]))


def test_float32_is_the_float64_answer_of_the_rounded_data_with_env_costs():
    """Env-like costs (weights 1e2, control penalty 1e-4..1e-3) and boxes ±1..±100: the float32
    solve equals the float64 solve of the same (rounded) data to 1e-5 of the box width, and so
    do its gradients (relative to their size)."""
    args32 = _env_like(17, 16, 10, 4, 2)
    args64 = {k: v.double() for k, v in args32.items()}
    rng = np.random.default_rng(18)
    wu = torch.as_tensor(rng.standard_normal((16, 10, 2)))

    def solve(args):
        leaves = {k: v.clone().requires_grad_(True) for k, v in args.items()}
        sol = box_lq(**leaves)
        ((sol.u * wu.to(sol.u.dtype)).sum() + sol.x.sum()).backward()
        return sol, {k: v.grad for k, v in leaves.items()}

    s32, g32 = solve(args32)
    s64, g64 = solve(args64)
    assert s32.u.dtype == torch.float32 and s64.u.dtype == F64
    assert bool(s32.converged.all()) and bool(s64.converged.all())
    assert 0.05 < float(s64.active.double().mean()) < 0.95
    width = (args64["u_upper"] - args64["u_lower"]).amax((1, 2), keepdim=True)
    assert float(((s32.u.detach().double() - s64.u.detach()).abs() / width).max()) <= 1e-5
    assert torch.equal(s32.active, s64.active)
    lo, hi = args32["u_lower"], args32["u_upper"]
    assert bool((s32.u >= lo).all() and (s32.u <= hi).all())
    for k in args32:
        scale = float(g64[k].abs().max())
        assert scale > 0, k
        assert float((g32[k].double() - g64[k]).abs().max()) <= 1e-5 * scale, k


def test_regularisation_is_relative_to_the_control_block():
    """Scaling the whole cost by any factor scales nothing in the answer (ε is relative to the
    element's own control block, not to |C| nor to an absolute floor)."""
    args = _env_like(19, 4, 8, 4, 2)
    args = {k: v.double() for k, v in args.items()}
    base = box_lq(**args)
    for factor in (1e-6, 1e6):
        scaled = dict(args, C=args["C"] * factor, c=args["c"] * factor,
                      C_final=args["C_final"] * factor, c_final=args["c_final"] * factor)
        torch.testing.assert_close(box_lq(**scaled).u, base.u, rtol=0, atol=1e-9)


# --------------------------------------------------------------------------------------------
# gradcheck at a larger shape
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("time_varying", [False, True], ids=["shared-over-time", "time-varying"])
def test_gradcheck_larger_shape(time_varying):
    """N=3, T=8, n=6, m=2 (T=5 when A, B, C vary over time), free and active controls, gradcheck
    w.r.t. every input (A, B, C shared over time, or time-varying)."""
    N, n, m = 3, 6, 2
    T = 5 if time_varying else 8
    shp = (N, T) if time_varying else (N,)
    for seed in range(40):
        rng = np.random.default_rng(1000 + seed)
        A = _stable(rng, shp, n)
        B = rng.standard_normal(shp + (n, m))
        L = np.tril(rng.standard_normal(shp + (n + m, n + m))) * 0.5
        C = L @ np.swapaxes(L, -1, -2) + 0.3 * np.eye(n + m)
        vals = dict(x0=rng.standard_normal((N, n)), A=A, B=B, f=0.3 * rng.standard_normal((N, n)),
                    C=C, c=rng.standard_normal(shp + (n + m,)),
                    C_final=(C[:, 0, :n, :n] if time_varying else C[:, :n, :n]).copy(),
                    c_final=rng.standard_normal((N, n)),
                    u_lower=-rng.uniform(0.3, 0.8, (N, T, m)),
                    u_upper=rng.uniform(0.3, 0.8, (N, T, m)))
        inputs = {k: torch.as_tensor(v, dtype=F64).requires_grad_(True) for k, v in vals.items()}
        with torch.no_grad():
            sol = box_lq(**inputs)
        Cx = inputs["C"].detach()
        d_free, lam, _ = _margins(
            sol, tuple(inputs[k].detach() for k in ("x0", "A", "B", "f")) + (Cx,)
            + tuple(inputs[k].detach() for k in ("c", "C_final", "c_final")),
            inputs["u_lower"].detach(), inputs["u_upper"].detach())
        per_elem = sol.active.sum((1, 2))
        if bool((per_elem > 0).all()) and not bool(sol.active.all()) \
                and d_free > 1e-3 and lam > 1e-3:
            break
    else:
        pytest.fail("no well-separated problem found")
    names = list(inputs)

    def fn(*values):
        s = box_lq(**dict(zip(names, values)))
        return s.u, s.x

    assert torch.autograd.gradcheck(fn, tuple(inputs.values()), eps=1e-6, atol=1e-6, rtol=1e-5)


# --------------------------------------------------------------------------------------------
# Property tests against the independent reference QP
# --------------------------------------------------------------------------------------------

REF_SHAPES = [(3, 2, 1), (5, 3, 2), (4, 4, 3)]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    shape=st.sampled_from(REF_SHAPES),
    N=st.integers(1, 3),
    seed=st.integers(0, 2**32 - 1),
    cost_scale=st.floats(0.1, 10.0),
    centre=st.floats(-3.0, 3.0),
    log_width=st.floats(-2.0, 1.0),
    bound_form=st.sampled_from(["per-time", "per-element", "vector", "scalar"]),
    x0_scale=st.floats(0.1, 10.0),
)
def test_property_matches_reference_and_certifies(shape, N, seed, cost_scale, centre, log_width,
                                                  bound_form, x0_scale):
    """Random dynamics, costs and boxes (asymmetric, per element, per time step): every
    element is converged with kkt_residual <= 1e-9 exactly as it agrees with the independent
    reference QP within 1e-6."""
    T, n, m = shape
    rng = np.random.default_rng(seed)
    A = _stable(rng, (N, T), n)
    B = rng.standard_normal((N, T, n, m))
    L = _chol_factor(rng, (N, T), n + m, n) * np.sqrt(cost_scale)
    c = cost_scale * rng.standard_normal((N, T, n + m))
    Lf = _chol_factor(rng, (N,), n, 0)
    cf = rng.standard_normal((N, n))
    f = 0.3 * rng.standard_normal((N, T, n))
    x0 = x0_scale * rng.standard_normal((N, n))
    width = 10.0 ** log_width
    lo = centre - width * rng.uniform(0.0, 1.0, (N, T, m))
    hi = lo + width * rng.uniform(0.05, 1.0, (N, T, m))
    if bound_form == "per-element":
        lo, hi = lo[:, :1], hi[:, :1]
    elif bound_form == "vector":
        lo, hi = lo[0, 0], hi[0, 0]
    elif bound_form == "scalar":
        lo, hi = float(lo.min()), float(hi.max())
    t = lambda a: a if isinstance(a, float) else torch.as_tensor(a, dtype=F64)  # noqa: E731
    C = L @ np.swapaxes(L, -1, -2)
    sol = box_lq(t(x0), t(A), t(B), t(C), t(c), t(lo), t(hi), f=t(f),
                 C_final=t(Lf @ np.swapaxes(Lf, -1, -2)), c_final=t(cf), horizon=T)
    assert bool((sol.converged == (sol.kkt_residual <= 1e-9)).all())
    lo_full = np.broadcast_to(lo, (N, T, m))
    hi_full = np.broadcast_to(hi, (N, T, m))
    for i in range(N):
        e = {"x0": x0[i], "A": A[i], "B": B[i], "f": f[i], "L": L[i], "c": c[i], "Lf": Lf[i],
             "cf": cf[i], "lo": lo_full[i], "hi": hi_full[i]}
        _, Ur, _ = reference_solve(e, T, n, m)
        agrees = float(np.abs(sol.u[i].numpy() - Ur).max()) <= 1e-6
        assert agrees and bool(sol.converged[i]), (i, float(np.abs(sol.u[i].numpy() - Ur).max()))
        assert np.all(sol.u[i].numpy() >= lo_full[i]) and np.all(sol.u[i].numpy() <= hi_full[i])


# --------------------------------------------------------------------------------------------
# Bad input: the message names the argument (and the index where it helps)
# --------------------------------------------------------------------------------------------


def test_bad_bounds_name_the_argument_and_index():
    kw = _valid()
    lo = torch.full((2, 4, 2), -1.0, dtype=F64)
    lo[1, 2, 0] = 1.0  # = u_upper
    kw["u_lower"] = lo
    with pytest.raises(ValueError, match=r"u_lower, u_upper.*lo < hi.*\[1, 2, 0\]"):
        box_lq(**kw)
    for name in ("u_lower", "u_upper"):
        kw = _valid()
        bad = torch.full((2, 4, 2), -1.0 if name == "u_lower" else 1.0, dtype=F64)
        bad[0, 3, 1] = float("nan")
        kw[name] = bad
        with pytest.raises(ValueError, match=rf"^{name} must be finite.*\[0, 3, 1\]"):
            box_lq(**kw)


@pytest.mark.parametrize("name", ["C_final", "c_final", "f"])
def test_non_finite_optional_inputs_are_named(name):
    kw = _valid()
    value = {"C_final": torch.eye(3, dtype=F64), "c_final": torch.zeros(3, dtype=F64),
             "f": torch.zeros(2, 4, 3, dtype=F64)}[name]
    value.view(-1)[-1] = float("inf")
    kw[name] = value
    with pytest.raises(ValueError, match=rf"^{name} must be finite"):
        box_lq(**kw)


def test_zero_control_block_is_refused():
    kw = _valid()
    C = kw["C"].clone()
    C[3:, :] = 0.0
    C[:, 3:] = 0.0
    kw["C"] = C
    with pytest.raises(ValueError, match=r"^C: the control block"):
        box_lq(**kw)
