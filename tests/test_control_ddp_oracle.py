"""The package's one Box-DDP (``kcpo_gym.control.box_ddp``, compiled) against its oracle, its
compiled dynamics (``kcpo_gym.envs.compiled``: generated, or callbacks into an engine or a Python
callable) and the expert-in-the-loop primitive ``kcpo_gym.experts.label``.

Checked: the generated f, A, B against the env's numpy dynamics and torch autograd, an engine's
callbacks against its own batched dynamics and Jacobians; the solver against the retired torch
Box-DDP kept as the oracle (``tests/torch_box_ddp.py``: same flags, iterations, optimum), on the
analytic envs and through callbacks on both engine envs, and against an independent reference
(L-BFGS-B inside the box on the true cost, ``tests/mpc_support.py``); each element's answer the
same bits alone and in a batch (callbacks too); ``label`` against the published pendulum mpc set.
"""

import dataclasses
import warnings

import numpy as np
import pytest
import torch
from mpc_support import CONTRACT, descent_gain
from torch_box_ddp import torch_box_ddp

import kcpo_gym.data as kd
from kcpo_gym.control import box_ddp, compiled_box_ddp
from kcpo_gym.envs import system
from kcpo_gym.envs.compiled import compile_system, compiled_dynamics
from kcpo_gym.experts import label, mpc

ANALYTIC = ["KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
            "KCPO/DifferentialDrive-v0", "KCPO/DifferentialDrive-v1"]
PUBLISHED = "pendulum/mpc-H40-T10-v0"


def _states(env_id: str, count: int, seed: int) -> tuple[np.ndarray, np.ndarray | None]:
    drawn = system(env_id).sample_initial_states(count, np.random.default_rng(seed))
    return drawn if isinstance(drawn, tuple) else (drawn, None)


def _problem(env_id: str, count: int, H: int, seed: int, shrink: float = 1.0) -> dict:
    """The expert's problem (BoxDDPExpert.plan) on random states, goals and per-row boxes."""
    s = system(env_id)
    n, m = s.n_state, s.n_ctrl
    x0, goal = _states(env_id, count, seed)
    rng = np.random.default_rng(seed + 1)
    lo, hi = s.bounds_in_dist
    scale = shrink * rng.uniform(0.4, 1.0, (count, 2, m))
    lo_b, hi_b = lo * scale[:, 0], hi * scale[:, 1]
    C, c = s.quadratic_cost_terms(None if goal is None else torch.from_numpy(goal))
    c = c.expand(count, n + m) if c.ndim == 1 else c
    return {"x0": torch.from_numpy(x0), "C": C, "c": c,
            "u_lower": torch.from_numpy(lo_b)[:, None].expand(count, H, m),
            "u_upper": torch.from_numpy(hi_b)[:, None].expand(count, H, m),
            "horizon": H, "C_final": C[:n, :n], "c_final": c[:, :n]}


@pytest.mark.parametrize("env_id", ANALYTIC)
def test_generated_dynamics_match_numpy_and_autograd(env_id):
    s = system(env_id)
    dyn = compiled_dynamics(env_id)
    x, _ = _states(env_id, 64, 3)
    u = np.random.default_rng(4).uniform(-3, 3, (64, s.n_ctrl)) * \
        np.abs(s.bounds_in_dist[1])
    f = dyn.dynamics(x, u)
    A, B = dyn.jacobians(x, u)
    f_np = s.dynamics(x, u)
    xt = torch.tensor(x, requires_grad=True)
    ut = torch.tensor(u, requires_grad=True)
    rows = [torch.autograd.grad(s.dynamics(xt, ut)[:, i].sum(), (xt, ut)) for i in
            range(s.n_state)]
    A_ag = torch.stack([r[0] for r in rows], 1).numpy()
    B_ag = torch.stack([r[1] for r in rows], 1).numpy()
    for got, want in ((f, f_np), (A, A_ag), (B, B_ag)):
        assert np.all(np.abs(got - want) <= 1e-12 * (1.0 + np.abs(want)))
    assert "def step(" in dyn.source and "def step_jac(" in dyn.source


ENGINES = ["KCPO/ReacherMujoco-v0", "KCPO/CartpoleSwingUpPymunk-v0"]


@pytest.mark.parametrize("env_id", ENGINES)
def test_engine_callbacks_are_the_engines_own_numbers(env_id):
    """An engine env's compiled dynamics call back into its one-row step and its finite
    differences: the same bits as its batched ``dynamics`` and ``jacobians``; NaN for a
    non-finite row, as ``dynamics``."""
    s = system(env_id)
    dyn = compiled_dynamics(env_id)
    assert dyn.python and compiled_box_ddp is box_ddp
    x, _ = _states(env_id, 6, 3)
    u = np.random.default_rng(4).uniform(-1, 1, (6, s.n_ctrl)) * np.abs(s.bounds_in_dist[1])
    assert np.array_equal(dyn.dynamics(x, u), s.dynamics(x, u))
    A, B = dyn.jacobians(x, u)
    A_e, B_e = s.jacobians(x, u)
    assert np.array_equal(A, A_e) and np.array_equal(B, B_e)
    x[2, 0] = np.nan
    f = dyn.dynamics(x, u)
    assert np.isnan(f[2]).all() and np.array_equal(f, s.dynamics(x, u), equal_nan=True)


def test_callback_errors_are_raised_by_the_solver():
    """An exception inside a Python dynamics (or its jacobians) reaches the caller of
    ``box_ddp`` as itself, after the kernel returns; bad types and shapes name ``dynamics``."""
    calls = []

    def flaky(x, u):
        calls.append(1)
        if len(calls) > 5:
            raise RuntimeError("engine lost")
        return x + 0.1 * u

    C, c = torch.eye(4, dtype=torch.float64), torch.zeros(4, dtype=torch.float64)
    x0 = torch.ones(2, 2, dtype=torch.float64)
    with pytest.raises(RuntimeError, match="engine lost"):
        box_ddp(flaky, x0, C, c, -1.0, 1.0, horizon=3)
    with pytest.raises(TypeError, match="dynamics must return a torch.Tensor"):
        box_ddp(lambda x, u: x.numpy(), x0, C, c, -1.0, 1.0, horizon=3)
    with pytest.raises(ValueError, match="jacobians must return"):
        box_ddp(lambda x, u: x + u, x0, C, c, -1.0, 1.0, horizon=3,
                jacobians=lambda x, u: (x, u))
    with pytest.raises(TypeError, match="jacobians"):
        box_ddp("pendulum", torch.zeros(1, 3), torch.eye(4), torch.zeros(4), -1.0, 1.0,
                horizon=3, jacobians=lambda x, u: (x, u))
    # the callbacks recover: the next solve runs normally
    sol = box_ddp(lambda x, u: x + 0.1 * u, x0, C, c, -1.0, 1.0,
                  horizon=3, tol=1e-8)
    assert bool(sol.converged.all())


@pytest.mark.parametrize("env_id", ENGINES)
def test_engine_envs_match_the_oracle(env_id):
    """Through callbacks, the one solver gives the torch oracle's answers on an engine env (the
    oracle batches the engine's own dynamics and finite differences), and each element's bits
    do not depend on its batch mates or on the numba thread count."""
    import numba

    s = system(env_id)
    p = _problem(env_id, 3, 10, seed=7)
    kw = {"max_iter": 40, "tol": s.expert_tol}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ref = torch_box_ddp(s.dynamics, **p, jacobians=s.jacobians, **kw)
        got = box_ddp(env_id, **p, **kw)
        before = numba.get_num_threads()
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        try:
            threads = box_ddp(env_id, **p, **kw)
        finally:
            numba.set_num_threads(before)
        one = {k: (v[1:2] if k in ("x0", "c", "u_lower", "u_upper", "c_final") else v)
               for k, v in p.items()}
        alone = box_ddp(env_id, **one, **kw)
    assert int(ref.iterations.min()) >= 2
    for field in ("converged", "stuck", "iterations", "active"):
        assert torch.equal(getattr(got, field), getattr(ref, field)), field
    scale = 1.0 + torch.maximum(p["u_lower"].abs(), p["u_upper"].abs())
    assert float(((got.u - ref.u).abs() / scale).max()) <= 1e-9
    assert torch.allclose(got.cost, ref.cost, rtol=1e-10, atol=1e-10)
    for field in ("x", "u", "cost", "iterations", "converged"):
        assert torch.equal(getattr(threads, field), getattr(got, field)), field
        assert torch.equal(getattr(alone, field)[0], getattr(got, field)[1]), field


def test_a_python_callable_matches_the_env_id():
    """A torch callable (autograd Jacobians, through callbacks) and the env's generated
    dynamics (symbolic Jacobians) give the same plans to round-off."""
    env_id = "KCPO/CartpoleSwingUp-v0"
    s = system(env_id)
    p = _problem(env_id, 2, 10, seed=3)
    kw = {"max_iter": 100, "tol": 1e-6}
    by_id = box_ddp(env_id, **p, **kw)
    by_callable = box_ddp(s.dynamics, **p, **kw)
    assert bool(by_id.converged.all()) and torch.equal(by_id.iterations, by_callable.iterations)
    assert float((by_id.u - by_callable.u).abs().max()) <= 1e-9


#: box scale per env for the comparison: a mix of free and saturated controls, several steps
#: (and on differential-drive-v1 one element stopped at the cap)
SHRINK = {"KCPO/Pendulum-v0": 3.0, "KCPO/CartpoleSwingUp-v0": 1.0, "KCPO/Reacher-v0": 6.0,
          "KCPO/DifferentialDrive-v0": 1.0, "KCPO/DifferentialDrive-v1": 3.0}


@pytest.mark.parametrize("env_id", ANALYTIC)
def test_same_answers_as_the_oracle(env_id):
    s = system(env_id)
    p = _problem(env_id, 3, 12, seed=7, shrink=SHRINK[env_id])
    kw = {"max_iter": 60, "tol": 1e-6, "decrease_tol": 1e-7}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ref = torch_box_ddp(s.dynamics, **p, **kw)
        got = box_ddp(env_id, **p, **kw)
    assert int(ref.iterations.min()) >= 2
    assert torch.equal(got.converged, ref.converged)
    assert torch.equal(got.stuck, ref.stuck)
    assert torch.equal(got.iterations, ref.iterations)
    assert torch.equal(got.active, ref.active)
    scale = 1.0 + torch.maximum(p["u_lower"].abs(), p["u_upper"].abs())
    assert float(((got.u - ref.u).abs() / scale).max()) <= 1e-9
    assert torch.allclose(got.x, ref.x, rtol=0, atol=1e-9)
    assert torch.allclose(got.cost, ref.cost, rtol=1e-11, atol=1e-11)
    assert torch.allclose(got.kkt_residual, ref.kkt_residual, rtol=1e-5, atol=1e-12)


def test_the_general_box_qp_path_matches_the_oracle():
    # m = 3 (no closed form): a planar point with three thrusters, traced like any env
    def thrusters(xp, x, u):
        px, py, vx, vy = xp.unstack(x, axis=-1)
        a, b, c = xp.unstack(u, axis=-1)
        ax, ay = a - 0.5 * b * xp.cos(py), b * xp.sin(0.3 * px) + c
        return xp.stack([px + 0.1 * vx, py + 0.1 * vy, vx + 0.1 * ax, vy + 0.1 * ay], axis=-1)

    base = system("reacher")
    s = dataclasses.replace(base, env_id="test/Thrusters", n_ctrl=3, step_fn=thrusters)
    dyn = compile_system(s)
    N, H, n, m = 3, 10, 4, 3
    rng = np.random.default_rng(0)
    x0 = torch.from_numpy(rng.uniform(-2, 2, (N, n)))
    C = torch.diag(torch.tensor([1.0, 1.0, 0.1, 0.1, 1e-2, 1e-2, 1e-2], dtype=torch.float64))
    c = torch.zeros(n + m, dtype=torch.float64)
    kw = {"horizon": H, "C_final": 10 * C[:n, :n], "max_iter": 80, "tol": 1e-6,
          "decrease_tol": 1e-7}
    lo, hi = -0.3 * torch.ones(N, H, m, dtype=torch.float64), torch.ones(N, H, m,
                                                                        dtype=torch.float64)
    ref = torch_box_ddp(s.dynamics, x0, C, c, lo, hi, **kw)
    got = box_ddp(dyn, x0, C, c, lo, hi, **kw)
    assert bool(ref.converged.all()) and torch.equal(got.converged, ref.converged)
    assert bool(ref.active.any())  # the box binds: the QP of each step is a real box QP
    assert float((got.u - ref.u).abs().max()) <= 1e-8
    assert torch.allclose(got.cost, ref.cost, rtol=1e-10)


@pytest.mark.parametrize("env_id", ["KCPO/Pendulum-v0", "KCPO/DifferentialDrive-v1"])
def test_certified_plans_pass_the_independent_descent(env_id):
    s = system(env_id)
    H = 20
    p = _problem(env_id, 2, H, seed=11)
    tol, max_iter = mpc.mpc_settings(env_id)
    sol = box_ddp(env_id, **p, max_iter=max_iter, tol=tol,
                           decrease_tol=mpc.DECREASE_TOL)
    assert bool(sol.converged.all())
    for i in range(2):
        d = descent_gain(env_id, p["x0"][i].numpy(), p["u_lower"][i, 0].numpy(),
                         p["u_upper"][i, 0].numpy(), sol.u[i].numpy())
        assert d.gain <= CONTRACT
        const = (H + 1) * 0.5 * float((s.weights * s.goal ** 2).sum())
        assert abs(d.J - (float(sol.cost[i]) + const)) <= 1e-9 * max(1.0, abs(d.J))


def test_each_element_is_its_own_bit_for_bit():
    env_id = "KCPO/Reacher-v0"
    p = _problem(env_id, 6, 15, seed=5, shrink=0.3)
    kw = {"max_iter": 40, "tol": 1e-7, "decrease_tol": 1e-8}
    rng = np.random.default_rng(9)
    warm = torch.from_numpy(rng.uniform(-1, 1, (6, 15, 2)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        batch = box_ddp(env_id, **p, u_init=warm, **kw)
        assert bool(batch.active.any())
        for i in range(6):
            one = {k: (v[i:i + 1] if k in ("x0", "c", "u_lower", "u_upper", "c_final") else v)
                   for k, v in p.items()}
            alone = box_ddp(env_id, **one, u_init=warm[i:i + 1], **kw)
            for field in ("x", "u", "cost", "kkt_residual", "iterations", "converged",
                          "active", "stuck"):
                assert torch.equal(getattr(alone, field)[0], getattr(batch, field)[i]), field
    # and in another batch: the element's mates changed, its bits did not
    perm = [3, 0, 5]
    other = {k: (v[perm] if k in ("x0", "c", "u_lower", "u_upper", "c_final") else v)
             for k, v in p.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        again = box_ddp(env_id, **other, u_init=warm[perm], **kw)
    assert torch.equal(again.u, batch.u[perm]) and torch.equal(again.x, batch.x[perm])


def test_unconverged_elements_are_flagged_and_counted():
    p = _problem("KCPO/CartpoleSwingUp-v0", 2, 30, seed=2)
    with pytest.warns(RuntimeWarning, match="not certified"):
        sol = box_ddp("KCPO/CartpoleSwingUp-v0", **p, max_iter=1, tol=1e-12)
    assert not bool(sol.converged.any())
    assert sol.iterations.tolist() == [1, 1]
    with pytest.raises(ValueError, match="n=3"):
        box_ddp("pendulum", torch.zeros(1, 5), torch.eye(6), torch.zeros(6), -1.0,
                         1.0, horizon=4)
    with pytest.raises(ValueError, match="tol"):
        box_ddp("pendulum", torch.zeros(1, 3), torch.eye(4), torch.zeros(4), -1.0,
                         1.0, horizon=4, tol=0.0)


def test_label_reproduces_the_published_cold_labels():
    # the generator solved each episode's t = 0 state from zeros: so does label, with the v0
    # certificate the file records (no decrease test)
    ds = kd.load(PUBLISHED)
    params = ds.metadata["expert"]["parameters"]
    s = ds["val"]
    rows = np.flatnonzero(s["t"] == 0)
    got = label(s["x_init"][rows], (s["u_lower"][rows], s["u_upper"][rows]),
                env_id=ds.env_id, horizon=params["horizon"], tol=params["tol"],
                max_iter=params["max_iter"], decrease_tol=0.0)
    J = s["cost"][rows]
    assert got.converged.all() and got.solves == rows.size and got.retried == 0
    assert np.all(np.abs(got.cost - J) <= 1e-4 * np.maximum(1.0, np.abs(J)))
    assert np.abs(got.u - s["u_plan"][rows]).max() <= 1e-6
    assert got.x.shape == (rows.size, params["horizon"] + 1, 3)
    np.testing.assert_array_equal(got.x[:, 0], s["x_init"][rows])


def test_label_recertifies_the_published_labels_at_their_states():
    ds = kd.load(PUBLISHED)
    params = ds.metadata["expert"]["parameters"]
    s = ds["test"]
    warm = s["u_plan"][:]
    got = label(s["x_init"][:], (s["u_lower"][:], s["u_upper"][:]), env_id=ds.env_id,
                horizon=params["horizon"], warm_start=warm, tol=params["tol"],
                max_iter=params["max_iter"], decrease_tol=0.0)
    J = s["cost"][:]
    assert got.converged.all() and (got.iterations == 0).all()
    np.testing.assert_array_equal(got.u, warm)
    assert np.all(np.abs(got.cost - J) <= 1e-4 * np.maximum(1.0, np.abs(J)))


def test_label_counts_its_solves_and_retries_and_checks_its_input():
    x0, _ = _states("KCPO/Pendulum-v0", 3, 1)
    lo, hi = system("pendulum").bounds_ood
    plain = label(x0, (lo, hi), env_id="pendulum", horizon=20)
    assert plain.converged.all() and plain.retried == 0 and plain.solves == 3
    # one capped step leaves every row uncertified: each is re-solved from zeros, on the very
    # path of the plain solve
    first = label(x0, (lo, hi), env_id="pendulum", horizon=20, max_iter=1)
    assert first.converged.all()
    assert first.retried == 3 and first.solves == 6
    np.testing.assert_array_equal(first.iterations, 1 + plain.iterations)
    np.testing.assert_array_equal(first.u, plain.u)
    assert first.total_iterations == int(plain.iterations.sum()) + 3
    warm = label(x0, (lo, hi), env_id="pendulum", horizon=20, warm_start=plain.u)
    assert (warm.iterations == 0).all()
    with pytest.raises(ValueError, match="warm_start"):
        label(x0, (lo, hi), env_id="pendulum", horizon=20, warm_start=plain.u[:, :5])
    with pytest.raises(ValueError, match="boxes"):
        label(x0, (hi, lo), env_id="pendulum", horizon=20)
    with pytest.raises(ValueError, match="states"):
        label(np.ones((2, 3)), (-1.0, 1.0), env_id="pendulum", horizon=5)
    xr, goal = _states("KCPO/Reacher-v0", 2, 1)
    with pytest.raises(ValueError, match="goal"):
        label(xr, (-1.0, 1.0), goal[:, :2], env_id="reacher", horizon=5)
