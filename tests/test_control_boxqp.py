"""Tests of the internal exact box QP (``kcpo_gym.control.boxqp``): the per-step QP of Box-DDP
(``small_box_qp``), the batched solver's per-element tolerances and the free-set solve of the
``box_lq`` backward.  The reference is an independent QP (cvxpy + Clarabel)."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import kcpo_gym.control
from kcpo_gym.control import boxqp

F64 = torch.float64


def _reference(H: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The box QP solved by Clarabel on the box scaled to unit size (x = s·y, exact)."""
    s = max(np.abs(lo).max(), np.abs(hi).max())
    x = cp.Variable(q.shape[0])
    cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, cp.psd_wrap(H)) + (q / s) @ x),
               [x >= lo / s, x <= hi / s]).solve(solver=cp.CLARABEL, tol_gap_abs=1e-13,
                                                 tol_gap_rel=1e-13, tol_feas=1e-13)
    return s * x.value


def _problems(rng: np.random.Generator, K: int, m: int, scale: float = 1.0):
    L = np.tril(rng.standard_normal((K, m, m))) + 2.0 * np.eye(m)
    H = L @ np.swapaxes(L, -1, -2)
    q = 3.0 * scale * rng.standard_normal((K, m))
    lo = -scale * rng.uniform(0.1, 1.0, (K, m))
    hi = scale * rng.uniform(0.1, 1.0, (K, m))
    return tuple(torch.as_tensor(a, dtype=F64) for a in (H, q, lo, hi))


def test_box_qp_is_not_public():
    assert "box_qp" not in kcpo_gym.control.__all__
    assert not hasattr(kcpo_gym.control, "box_qp")
    assert not hasattr(boxqp, "box_qp") and not hasattr(boxqp, "BoxQPFunction")


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(m=st.integers(1, 4), seed=st.integers(0, 2**32 - 1), scale=st.floats(0.01, 100.0))
def test_small_box_qp_matches_reference_and_gives_the_free_block_inverse(m, seed, scale):
    """Closed form (m ≤ 2) and batched solver (m > 2): the optimum, and ``Kinv`` = the inverse
    of the free block of ``Quu`` (zero on active rows and columns)."""
    rng = np.random.default_rng(seed)
    H, q, lo, hi = _problems(rng, 6, m, scale)
    d, Kinv = boxqp.small_box_qp(H, q, lo, hi)
    assert d.shape == (6, m) and Kinv.shape == (6, m, m)
    assert bool((d >= lo).all() and (d <= hi).all())
    for k in range(6):
        ref = _reference(H[k].numpy(), q[k].numpy(), lo[k].numpy(), hi[k].numpy())
        assert np.abs(d[k].numpy() - ref).max() <= 1e-6 * max(1.0, scale)
        free = ((d[k] > lo[k]) & (d[k] < hi[k])).numpy()
        want = np.zeros((m, m))
        if free.any():
            want[np.ix_(free, free)] = np.linalg.inv(H[k].numpy()[np.ix_(free, free)])
        np.testing.assert_allclose(Kinv[k].numpy(), want, rtol=1e-9, atol=1e-12)


def test_solve_box_qp_tolerances_are_per_element():
    """A batch mixing boxes of ±1 and ±1e8: every element's answer and residual equal those of
    the element solved alone, and a control 1e-4 inside a ±10 box stays free."""
    rng = np.random.default_rng(5)
    K, M = 8, 5
    H, q, lo, hi = _problems(rng, K, M)
    mags = torch.tensor([1.0, 1e8, 10.0, 1e4, 1.0, 1e6, 1e2, 1e8], dtype=F64).view(K, 1)
    lo, hi = lo * mags, hi * mags
    # Element 2: unconstrained optimum with |u_0| = 10 − 1e-4, box ±10.
    u_free = -torch.linalg.solve(H[2], q[2])
    q[2] = q[2] * (10.0 - 1e-4) / float(u_free[0].abs())
    lo[2], hi[2] = -10.0, 10.0
    batch = boxqp.solve_box_qp(H, q, lo, hi)
    assert bool(batch[3].all())
    assert not bool(batch[1][2].any() or batch[2][2].any())
    for k in range(K):
        alone = boxqp.solve_box_qp(H[k:k + 1], q[k:k + 1], lo[k:k + 1], hi[k:k + 1])
        for a, b in zip(alone[:5], batch[:5]):
            assert torch.equal(a[0], b[k]), k


@pytest.mark.parametrize("n_active", [0, 3, 8, 9, 30])
def test_free_solve_schur_path_equals_free_block_cholesky(n_active):
    """The backward's free-set solve by the Schur complement with the forward's columns of
    H⁻¹ equals a direct solve of H_FF d_F = r_F (and the free-block Cholesky path used when no
    columns are kept), for every element."""
    from kcpo_gym.control import box_lq
    from kcpo_gym.control._condense import batch_last_lq, factored_qp, riccati_order
    from kcpo_gym.control.lq import parse_lq_args

    rng = np.random.default_rng(9 + n_active)
    N, T, n, m = 5, 20, 3, 2
    A = torch.as_tensor(np.eye(n) + 0.05 * rng.standard_normal((N, n, n)))
    B = torch.as_tensor(rng.standard_normal((N, n, m)))
    Lc = torch.as_tensor(np.tril(rng.standard_normal((N, n + m, n + m))))
    C = Lc @ Lc.mT + 0.1 * torch.eye(n + m, dtype=F64)
    c = torch.as_tensor(rng.standard_normal((N, n + m)))
    x0 = torch.as_tensor(rng.standard_normal((N, n)))
    # Boxes that make the first n_active controls (natural order) active: a tiny box far from
    # the free optimum.
    free = box_lq(x0, A, B, C, c, -1e6, 1e6, horizon=T).u.reshape(N, T * m)
    lo = torch.full((N, T * m), -1e6, dtype=F64)
    hi = torch.full((N, T * m), 1e6, dtype=F64)
    lo[:, :n_active] = free[:, :n_active] + 1.0
    hi[:, :n_active] = free[:, :n_active] + 2.0
    p = parse_lq_args(x0, A, B, C, c, lo.view(N, T, m), hi.view(N, T, m), None, None, None, T)
    data = batch_last_lq(p["x0"], p["A"], p["B"], p["f"], p["Cs"], p["c"], p["Cfs"], p["cf"])
    L, q = factored_qp(data, T)
    perm = riccati_order(T, m)
    u, at_lo, at_hi, conv, _, columns = boxqp.solve_factored(
        L, q, p["lo_np"], p["hi_np"], perm, batch_last=True, keep_columns=True)
    active = at_lo | at_hi
    k = active.sum(1)
    assert bool(conv.all()) and (k.max() == 0 if n_active == 0 else k.min() > 0), k
    # The forward kept the columns of H⁻¹ for the elements with at most 8 active controls.
    np.testing.assert_array_equal(columns[1], np.where(k <= 8, k, -1))
    rhs = rng.standard_normal((m, T, N))
    d = boxqp.free_solve(L, perm, rhs, active, columns)
    none_kept = (columns[0], np.full_like(columns[1], -1))
    d_chol = boxqp.free_solve(L, perm, rhs, active, none_kept)
    for e in range(N):
        Lp = np.tril(L[..., e])
        inv = np.argsort(perm)
        H = (Lp @ Lp.T)[np.ix_(inv, inv)]  # natural order
        F = ~active[e]
        r = rhs[..., e].T.reshape(-1)
        want = np.zeros(T * m)
        if F.any():
            want[F] = np.linalg.solve(H[np.ix_(F, F)], r[F])
        got = d[..., e].T.reshape(-1)
        got_chol = d_chol[..., e].T.reshape(-1)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())
        np.testing.assert_allclose(got_chol, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())
        assert np.all(got[~F] == 0.0)
