"""Tests of the batched Box-DDP solver ``kcpo_gym.control.box_ddp`` (the compiled one, given the
dynamics as Python callables: its callback path).

The pendulum and cart-pole swing-up equations are written out here (independently of
``kcpo_gym.envs``) so these tests check the solver, not the environments.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from kcpo_gym.control import box_ddp, box_lq

F64 = torch.float64


def pendulum(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Pendulum: x = (cos θ, sin θ, θ̇), g=10, m=1, l=1, dt=0.05."""
    g, m, l, dt = 10.0, 1.0, 1.0, 0.05
    th = torch.atan2(x[:, 1], x[:, 0])
    thdot = x[:, 2] + dt * (3 * g / (2 * l) * torch.sin(th) + 3.0 / (m * l * l) * u[:, 0])
    th = th + dt * thdot
    return torch.stack([torch.cos(th), torch.sin(th), thdot], -1)


def cartpole(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Cart-pole swing-up: x = (x, ẋ, cos θ, sin θ, θ̇), explicit Euler, dt=0.05."""
    g, mc, mp, l, dt = 9.8, 1.0, 0.1, 0.5, 0.05
    M = mc + mp
    pos, vel, c, s, thdot = x.unbind(-1)
    th = torch.atan2(s, c)
    st, ct = torch.sin(th), torch.cos(th)
    a = (u[:, 0] + mp * l * thdot**2 * st) / M
    thacc = (g * st - ct * a) / (l * (4.0 / 3.0 - mp * ct**2 / M))
    xacc = a - mp * l * thacc * ct / M
    th = th + dt * thdot
    return torch.stack([pos + dt * vel, vel + dt * xacc, torch.cos(th), torch.sin(th),
                        thdot + dt * thacc], -1)


def quad_cost(weights, goal, rho):
    """C, c for ½ Σ w (x − goal)² + ½ ρ‖u‖² (constant dropped)."""
    w = torch.tensor(list(weights) + [rho], dtype=F64)
    C = torch.diag(w)
    c = -w * torch.tensor(list(goal) + [0.0], dtype=F64)
    return C, c


def pendulum_problem(N, seed):
    rng = np.random.default_rng(seed)
    th = rng.uniform(-np.pi / 2, np.pi / 2, N)
    thd = rng.uniform(-1, 1, N)
    x0 = torch.as_tensor(np.stack([np.cos(th), np.sin(th), thd], -1), dtype=F64)
    C, c = quad_cost((1.0, 1.0, 0.1), (1.0, 0.0, 0.0), 1e-3)
    return x0, C, c


def cartpole_problem(N, seed):
    rng = np.random.default_rng(seed)
    pos, vel = rng.uniform(-0.5, 0.5, N), rng.uniform(-0.5, 0.5, N)
    th, thd = rng.uniform(-np.pi, np.pi, N), rng.uniform(-1, 1, N)
    x0 = torch.as_tensor(np.stack([pos, vel, np.cos(th), np.sin(th), thd], -1), dtype=F64)
    C, c = quad_cost((0.1, 0.1, 1.0, 1.0, 0.1), (0.0, 0.0, 1.0, 0.0, 0.0), 1e-3)
    return x0, C, c


def rollout(dyn, x0, u):
    xs = [x0]
    for t in range(u.shape[1]):
        xs.append(dyn(xs[-1], u[:, t]))
    return torch.stack(xs, 1)


def total_cost(x, u, C, c, Cf, cf):
    tau = torch.cat([x[:, :-1], u], -1)
    J = (0.5 * tau * (tau @ C.T) + tau * c).sum((-1, -2))
    xT = x[:, -1]
    return J + (0.5 * xT * (xT @ Cf.T) + xT * cf).sum(-1)


CASES = [
    # name, dynamics, problem, bounds, horizon, tol
    ("pendulum-T10", pendulum, pendulum_problem, 2.0, 10, 1e-3),
    ("pendulum-T20-ood", pendulum, pendulum_problem, 1.0, 20, 1e-3),
    ("cartpole-T10", cartpole, cartpole_problem, 10.0, 10, 1e-4),
    ("cartpole-T20-ood", cartpole, cartpole_problem, 5.0, 20, 1e-4),
]


@pytest.fixture(scope="module", params=CASES, ids=[c[0] for c in CASES])
def solved(request):
    name, dyn, make, ub, T, tol = request.param
    x0, C, c = make(24, seed=len(name))
    n = x0.shape[1]
    Cf, cf = C[:n, :n], c[:n]
    sol = box_ddp(dyn, x0, C, c, -ub, ub, horizon=T, C_final=Cf, c_final=cf, tol=tol)
    return dict(dyn=dyn, x0=x0, C=C, c=c, Cf=Cf, cf=cf, ub=ub, T=T, tol=tol, sol=sol)


def test_shapes_flags_and_bounds(solved):
    sol, x0, T, ub = solved["sol"], solved["x0"], solved["T"], solved["ub"]
    N, n = x0.shape
    assert sol.x.shape == (N, T + 1, n) and sol.u.shape == (N, T, 1)
    assert sol.converged.dtype == torch.bool and bool(sol.converged.all())
    assert sol.iterations.shape == (N,) and sol.iterations.dtype == torch.int64
    assert sol.cost.shape == (N,) and sol.kkt_residual.shape == (N,)
    assert bool((sol.u >= -ub).all() and (sol.u <= ub).all())
    assert bool(torch.equal(sol.active, (sol.u == -ub) | (sol.u == ub)))
    # Per-element stopping: elements take different numbers of iterations.
    assert int(sol.iterations.min()) < int(sol.iterations.max())
    assert int(sol.iterations.max()) <= 500


def test_states_follow_dynamics_and_cost_is_reported(solved):
    sol, dyn = solved["sol"], solved["dyn"]
    x = rollout(dyn, solved["x0"], sol.u)
    torch.testing.assert_close(sol.x, x, rtol=0, atol=1e-12)
    J = total_cost(x, sol.u, solved["C"], solved["c"], solved["Cf"], solved["cf"])
    torch.testing.assert_close(sol.cost, J, rtol=1e-12, atol=1e-10)


def test_cost_no_worse_than_zero_control_and_random_sequences(solved):
    sol, dyn, ub, T = solved["sol"], solved["dyn"], solved["ub"], solved["T"]
    x0 = solved["x0"]
    N = x0.shape[0]
    args = (solved["C"], solved["c"], solved["Cf"], solved["cf"])
    zero = torch.zeros(N, T, 1, dtype=F64)
    assert bool((sol.cost <= total_cost(rollout(dyn, x0, zero), zero, *args) + 1e-12).all())
    gen = torch.Generator().manual_seed(0)
    R = 256
    U = (2 * torch.rand(R, N, T, 1, generator=gen, dtype=F64) - 1) * ub
    U[: R // 4] = torch.sign(U[: R // 4]) * ub  # bang-bang sequences too
    Ur = U.reshape(R * N, T, 1)
    xr = rollout(dyn, x0.repeat(R, 1), Ur)
    Jr = total_cost(xr, Ur, *args).view(R, N)
    assert bool((sol.cost <= Jr.min(0).values + 1e-9).all())


def independent_certificate(dyn, x0, U, C, c, Cf, cf, lo, hi):
    """The scaled projected-gradient residual, computed independently of the solver: the exact
    gradient by autograd through a rollout, the Gauss–Newton curvature of each control from the
    full trajectory Jacobian (Σ_t J_τtᵀ C J_τt + J_xTᵀ C_f J_xT, diagonal)."""
    U = U.detach().clone().requires_grad_(True)
    J = total_cost(rollout(dyn, x0, U), U, C, c, Cf, cf)
    (g,) = torch.autograd.grad(J.sum(), U)
    N, T, m = U.shape
    h = torch.empty_like(g)
    for i in range(N):
        def traj(u, i=i):
            x = rollout(dyn, x0[i:i + 1], u.view(1, T, m))[0]
            return x  # [T+1, n]
        Jx = torch.autograd.functional.jacobian(traj, U[i].detach().reshape(-1))  # [T+1, n, Tm]
        n = Jx.shape[1]
        Ju = torch.eye(T * m, dtype=F64).view(T, m, T * m)
        H = torch.zeros(T * m, T * m, dtype=F64)
        for t in range(T):
            Jt = torch.cat([Jx[t], Ju[t]], 0)  # [n+m, Tm]
            H += Jt.T @ C @ Jt
        H += Jx[T].T @ Cf @ Jx[T]
        h[i] = H.diagonal().view(T, m)
        del n
    Ud = U.detach()
    step = Ud - torch.minimum(torch.maximum(Ud - g / h, lo), hi)
    return (step.abs() / (1 + torch.maximum(lo.abs(), hi.abs()))).flatten(1).amax(1)


def test_certificate_is_the_true_first_order_residual(solved):
    """kkt_residual equals the independently computed residual, and converged ⇔ ≤ tol."""
    sol, dyn, ub = solved["sol"], solved["dyn"], solved["ub"]
    res = independent_certificate(dyn, solved["x0"], sol.u, solved["C"], solved["c"],
                                  solved["Cf"], solved["cf"], torch.tensor(-ub, dtype=F64),
                                  torch.tensor(ub, dtype=F64))
    torch.testing.assert_close(sol.kkt_residual, res, rtol=1e-7, atol=1e-13)
    assert bool(torch.equal(sol.converged, res <= solved["tol"]))


@pytest.mark.parametrize("max_iter", [2, 3, 5, 20, 500])
def test_converged_elements_are_certified_at_every_cap(max_iter):
    """Whatever the cap, every element flagged converged has a small projected gradient of the
    true cost; those that are not are flagged (with a warning) and keep a feasible plan."""
    x0, C, c = cartpole_problem(12, seed=21)
    Cf, cf = C[:5, :5], c[:5]
    tol = 1e-5
    with pytest.warns(RuntimeWarning, match="not certified") if max_iter < 20 else \
            _no_warning():
        sol = box_ddp(cartpole, x0, C, c, -5.0, 5.0, horizon=12, C_final=Cf, c_final=cf,
                      tol=tol, max_iter=max_iter)
    res = independent_certificate(cartpole, x0, sol.u, C, c, Cf, cf,
                                  torch.tensor(-5.0, dtype=F64), torch.tensor(5.0, dtype=F64))
    assert bool((res[sol.converged] <= tol * (1 + 1e-6)).all())
    assert bool((res[~sol.converged] > tol).all())
    assert bool((sol.iterations <= max_iter).all())
    if max_iter == 500:
        assert bool(sol.converged.all())
    assert bool((sol.u.abs() <= 5.0).all())


class _no_warning:
    def __enter__(self):
        import warnings

        self._ctx = warnings.catch_warnings()
        self._ctx.__enter__()
        warnings.simplefilter("error", RuntimeWarning)

    def __exit__(self, *exc):
        return self._ctx.__exit__(*exc)


def test_stuck_elements_are_reported_stuck():
    """A dynamics with a jump (autograd sees none) has no stationary point for the elements it
    affects: they stop stuck and unconverged, the smooth ones converge — per element."""

    def jumpy(x, u):  # x = (p, k): p' = p + u + 5k·[u > 0.2], k' = k
        p, k = x[:, 0], x[:, 1]
        return torch.stack([p + u[:, 0] + 5.0 * k * (u[:, 0] > 0.2).to(x.dtype), k], -1)

    k = torch.tensor([0.0, 1.0, 0.0, 1.0], dtype=F64)
    x0 = torch.stack([torch.zeros(4, dtype=F64), k], -1)
    C = torch.diag(torch.tensor([1.0, 0.0, 1e-2], dtype=F64))
    c = torch.tensor([-3.0, 0.0, 0.0], dtype=F64)  # ½(p − 3)²: wants p → 3 quickly
    with pytest.warns(RuntimeWarning, match="not certified"):
        sol = box_ddp(jumpy, x0, C, c, -1.0, 1.0, horizon=4, tol=1e-8, max_iter=200)
    smooth = k == 0
    assert bool(sol.converged[smooth].all()) and not bool(sol.stuck[smooth].any())
    assert not bool(sol.converged[~smooth].any())
    assert bool(sol.stuck[~smooth].all())
    assert bool((sol.iterations[~smooth] < 200).all())


@pytest.mark.parametrize("dyn, make, ub", [(pendulum, pendulum_problem, 2.0),
                                           (cartpole, cartpole_problem, 10.0)])
def test_jacobians_argument_matches_autograd(dyn, make, ub):
    x0, C, c = make(8, seed=6)
    n = x0.shape[1]

    def jac(x, u):
        A, B = torch.func.vmap(torch.func.jacrev(lambda a, b: dyn(a[None], b[None])[0],
                                                 argnums=(0, 1)))(x, u)
        return A, B

    kw = dict(horizon=10, C_final=C[:n, :n], c_final=c[:n], tol=1e-6)
    auto = box_ddp(dyn, x0, C, c, -ub, ub, **kw)
    given = box_ddp(dyn, x0, C, c, -ub, ub, jacobians=jac, **kw)
    torch.testing.assert_close(given.u, auto.u, rtol=0, atol=1e-10)
    assert bool(torch.equal(given.iterations, auto.iterations))
    with pytest.raises(ValueError, match="jacobians must return"):
        box_ddp(dyn, x0, C, c, -ub, ub, jacobians=lambda x, u: (x, u), **kw)


def test_bounds_of_batch_mates_do_not_change_an_answer():
    """Per-element scales: an element's plan and flag are the same alone and beside elements
    whose boxes are 1e6 times larger."""
    x0, C, c = pendulum_problem(6, seed=8)
    Cf, cf = C[:3, :3], c[:3]
    ub = torch.tensor([2.0, 1e6, 0.5, 1e6, 2.0, 3e5], dtype=F64).view(6, 1, 1).expand(6, 10, 1)
    batch = box_ddp(pendulum, x0, C, c, -ub, ub, horizon=10, C_final=Cf, c_final=cf, tol=1e-6)
    for i in range(6):
        one = box_ddp(pendulum, x0[i:i + 1], C, c, -ub[i:i + 1], ub[i:i + 1], horizon=10,
                      C_final=Cf, c_final=cf, tol=1e-6)
        torch.testing.assert_close(one.u[0], batch.u[i], rtol=0, atol=1e-12)
        assert bool(one.converged[0] == batch.converged[i])


def test_elements_do_not_hold_each_other_back():
    """Solving an element alone or inside a batch gives the same plan and iteration count."""
    x0, C, c = pendulum_problem(12, seed=3)
    Cf, cf = C[:3, :3], c[:3]
    batch = box_ddp(pendulum, x0, C, c, -2.0, 2.0, horizon=10, C_final=Cf, c_final=cf, tol=1e-3)
    for i in (0, 5, 11):
        one = box_ddp(pendulum, x0[i : i + 1], C, c, -2.0, 2.0, horizon=10, C_final=Cf,
                      c_final=cf, tol=1e-3)
        torch.testing.assert_close(one.u[0], batch.u[i], rtol=0, atol=1e-12)
        assert int(one.iterations[0]) == int(batch.iterations[i])


def test_warm_start_from_solution_stops_immediately():
    """A solve warm-started at a certified plan certifies that plan at once: 0 iterations and
    the plan, its rollout, cost and residual returned unchanged, bit for bit (the certificate
    is a function of the plan alone; no step is taken). Per element: rows started from zeros
    instead solve as a cold start does."""
    x0, C, c = cartpole_problem(16, seed=5)
    Cf, cf = C[:5, :5], c[:5]
    kw = {"horizon": 10, "C_final": Cf, "c_final": cf, "tol": 1e-4}
    first = box_ddp(cartpole, x0, C, c, -10.0, 10.0, **kw)
    assert bool(first.converged.all()) and bool((first.kkt_residual <= 1e-4).all())
    assert int(first.iterations.min()) >= 2  # from zeros every element needs steps
    again = box_ddp(cartpole, x0, C, c, -10.0, 10.0, u_init=first.u, **kw)
    assert again.iterations.tolist() == [0] * 16  # already certified: no step taken
    assert bool(again.converged.all())
    for field in ("u", "x", "cost", "kkt_residual", "active"):
        assert torch.equal(getattr(again, field), getattr(first, field)), field
    # half the rows warm at the solution, half from zeros (the cold start)
    mixed = first.u.clone()
    mixed[8:] = 0.0
    half = box_ddp(cartpole, x0, C, c, -10.0, 10.0, u_init=mixed, **kw)
    assert half.iterations[:8].tolist() == [0] * 8
    assert half.iterations[8:].tolist() == first.iterations[8:].tolist()
    assert torch.equal(half.u[:8], first.u[:8])
    torch.testing.assert_close(half.u[8:], first.u[8:], rtol=0, atol=1e-12)


def test_max_iter_cap_flags_unconverged():
    x0, C, c = cartpole_problem(8, seed=9)
    with pytest.warns(RuntimeWarning, match="not certified"):
        sol = box_ddp(cartpole, x0, C, c, -10.0, 10.0, horizon=20, C_final=C[:5, :5],
                      c_final=c[:5], tol=1e-12, max_iter=2)
    assert bool((sol.iterations <= 2).all())
    assert not bool(sol.converged.any()) and sol.num_unconverged == 8
    assert bool(torch.isfinite(sol.u).all()) and bool((sol.u.abs() <= 10.0).all())


# --------------------------------------------------------------------------------------------
# Linear dynamics: Box-DDP must reach the exact box-LQ optimum (m = 2 and the generic m = 3 path)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("m", [1, 2, 3])
def test_linear_dynamics_match_box_lq(m):
    rng = np.random.default_rng(40 + m)
    N, T, n = 10, 12, 4
    A = torch.as_tensor(rng.standard_normal((n, n)), dtype=F64)
    A = A / torch.linalg.matrix_norm(A, 2) * 0.95
    B = torch.as_tensor(rng.standard_normal((n, m)), dtype=F64)
    L = torch.as_tensor(np.tril(rng.standard_normal((n + m, n + m))), dtype=F64)
    C = L @ L.T + 0.1 * torch.eye(n + m, dtype=F64)
    c = torch.as_tensor(rng.standard_normal(n + m), dtype=F64)
    x0 = torch.as_tensor(3 * rng.standard_normal((N, n)), dtype=F64)
    lo = torch.as_tensor(-rng.uniform(0.1, 0.5, (N, T, m)), dtype=F64)
    hi = torch.as_tensor(rng.uniform(0.1, 0.5, (N, T, m)), dtype=F64)
    Cf = C[:n, :n]
    cf = c[:n]

    def dyn(x, u):
        return x @ A.T + u @ B.T

    exact = box_lq(x0, A, B, C, c, lo, hi, C_final=Cf, c_final=cf)
    sol = box_ddp(dyn, x0, C, c, lo, hi, horizon=T, C_final=Cf, c_final=cf, tol=1e-10)
    assert bool(sol.converged.all())
    assert bool(exact.active.any())
    torch.testing.assert_close(sol.u, exact.u, rtol=0, atol=1e-6)
    torch.testing.assert_close(sol.x, exact.x, rtol=0, atol=1e-6)


def test_float32_inputs_return_float32():
    x0, C, c = pendulum_problem(6, seed=1)
    sol = box_ddp(pendulum, x0.float(), C.float(), c.float(), -2.0, 2.0, horizon=8,
                  C_final=C[:3, :3].float(), c_final=c[:3].float(), tol=1e-3)
    assert sol.u.dtype == torch.float32 and sol.x.dtype == torch.float32
    assert sol.cost.dtype == torch.float32
    assert bool(sol.converged.all())


def test_per_time_bounds_and_goal_through_c():
    """Per-time boxes; a goal angle is encoded in c (½(x−g)ᵀW(x−g) = ½xᵀWx − (Wg)ᵀx + const)."""
    x0, C, _ = pendulum_problem(5, seed=2)
    goal = torch.tensor([math.cos(0.5), math.sin(0.5), 0.0], dtype=F64)
    w = torch.diag(C)[:3]
    c = torch.cat([-w * goal, torch.zeros(1, dtype=F64)])
    T = 15
    hi = torch.linspace(0.5, 2.0, T, dtype=F64).view(1, T, 1).expand(5, T, 1)
    sol = box_ddp(pendulum, x0, C, c, -hi, hi, C_final=C[:3, :3], c_final=c[:3], tol=1e-4)
    assert sol.u.shape == (5, T, 1)
    assert bool((sol.u.abs() <= hi).all())
    assert bool(sol.converged.all())


@pytest.mark.parametrize("kw,exc,match", [
    (dict(u_lower=2.0), ValueError, "u_lower"),
    (dict(x0=torch.full((4, 3), float("nan"), dtype=F64)), ValueError, "x0"),
    (dict(C=torch.eye(3, dtype=F64)), ValueError, "C"),
    (dict(c=torch.ones(5, dtype=F64)), ValueError, "c"),
    (dict(u_init=torch.zeros(4, 7, 1, dtype=F64)), ValueError, "u_init"),
    (dict(u_init=torch.zeros(4, 10, 2, dtype=F64)), ValueError, "u_init"),
    (dict(max_iter=0), ValueError, "max_iter"),
    (dict(tol=-1.0), ValueError, "tol"),
    (dict(tol=float("nan")), ValueError, "tol"),
    (dict(horizon=None), ValueError, "horizon"),
    (dict(dynamics=3), TypeError, "dynamics"),
    (dict(dynamics="pendulum", x0=torch.zeros(4, 5, dtype=F64), C=torch.eye(6, dtype=F64),
          c=torch.zeros(6, dtype=F64)), ValueError, "n=5"),
    (dict(dynamics=lambda x, u: x[:, :2]), ValueError, "dynamics"),
    (dict(C=torch.diag(torch.tensor([1.0, 1.0, 1.0, -1.0], dtype=F64))), ValueError, "C"),
    (dict(x0="x"), TypeError, "x0"),
    (dict(jacobians=3), TypeError, "jacobians"),
])
def test_bad_input(kw, exc, match):
    x0, C, c = pendulum_problem(4, seed=0)
    args = dict(dynamics=pendulum, x0=x0, C=C, c=c, u_lower=-2.0, u_upper=2.0, horizon=10)
    args.update(kw)
    with pytest.raises(exc, match=match):
        box_ddp(**args)
