"""The independent check of an MPC label (SPEC §4b, "converged is the H-step certificate"): how
much a bounded descent lowers the label's H-step cost.

Used by the tests (``test_mpc_certificate.py``, ``test_mpc_datasets.py``) and by
``benchmarks/mpc_label_check.py`` (which puts this folder on ``sys.path``). It shares nothing with
the solver but the env's one definition (``kcpo_gym.envs.system(env_id)``: ``dynamics``,
``stage_cost``, ``final_cost``): scipy's L-BFGS-B inside the box, in float64, started from the
label's ``u_plan``, on the true H-step cost ``J(u) = Σ_{t<H} c(x_t, u_t) + c_x(x_H)`` with its
exact gradient (the states rolled out on numpy; the Jacobians of ``dynamics`` and the cost
gradients by torch autograd along them, batched over the H steps; the costates backwards).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch
from scipy.optimize import minimize

from kcpo_gym.envs import system

#: L-BFGS-B's options: it stops when an iteration lowers J by less than ``ftol``·max(1, |J|)
#: or the projected gradient is below ``gtol``. Measured on the published sets: ftol 1e-12
#: finds what 1e-15 finds (differential-drive-v1 train 565: 3.1e-4, test 86: 1.4e-4; pendulum
#: test_ood 19: 1.1e-3) in a fifth of the time; ftol 1e-10 or gtol 1e-8 stop at the label there.
LBFGSB_OPTIONS = {"maxiter": 3000, "maxfun": 6000, "ftol": 1e-12, "gtol": 1e-12}
#: SPEC §4b: no bounded descent lowers a label's cost by more than this · max(1, |J|).
CONTRACT = 1e-4


class Descent(NamedTuple):
    """One label's check: ``J`` its H-step cost, ``J_descent`` after L-BFGS-B, ``gain`` =
    ``(J − min(J, J_descent)) / max(1, |J|)`` (the contract asks ``gain <= 1e-4``)."""

    gain: float
    J: float
    J_descent: float


def horizon_cost_and_grad(env_system: Any, x0: np.ndarray, u: np.ndarray,
                          goal: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """``(J, ∇_u J [H, m])`` of the plan ``u [H, m]`` from ``x0 [n]`` (goal ``[n]`` or None), in
    float64."""
    H, m = u.shape
    n = env_system.n_state
    xs = [np.asarray(x0, np.float64)[None]]
    for t in range(H):
        xs.append(np.asarray(env_system.dynamics(xs[-1], u[t:t + 1]), np.float64))
    X = np.concatenate(xs)  # [H+1, n]
    g = None if goal is None else torch.as_tensor(np.broadcast_to(goal, (H, n)).copy())
    gf = None if goal is None else torch.tensor(np.asarray(goal, np.float64)[None])
    with torch.enable_grad():
        # the stage costs and their gradients along the H steps at once
        xt = torch.tensor(X[:H], requires_grad=True)
        ut = torch.tensor(u, dtype=torch.float64, requires_grad=True)
        stage = env_system.stage_cost(xt, ut, g)
        cx, cu = torch.autograd.grad(stage.sum(), (xt, ut))
        xf = torch.tensor(X[H:], requires_grad=True)
        final = env_system.final_cost(xf, gf)
        (cf,) = torch.autograd.grad(final.sum(), (xf,))
        # the Jacobians of the dynamics at every step: row i of x' by one backward pass each
        xr = torch.tensor(np.repeat(X[None, :H], n, 0).reshape(n * H, n), requires_grad=True)
        ur = torch.tensor(np.repeat(u[None], n, 0).reshape(n * H, m), dtype=torch.float64,
                          requires_grad=True)
        y = env_system.dynamics(xr, ur).view(n, H, n)
        pick = torch.stack([y[i, :, i] for i in range(n)])
        gx, gu = torch.autograd.grad(pick.sum(), (xr, ur))
    A = gx.view(n, H, n).permute(1, 0, 2).numpy()  # A[t, i, j] = ∂x'_i/∂x_j
    B = gu.view(n, H, m).permute(1, 0, 2).numpy()
    cx, cu = cx.numpy(), cu.numpy()
    lam = cf.numpy()[0]
    grad = np.empty((H, m))
    for t in range(H - 1, -1, -1):
        grad[t] = cu[t] + B[t].T @ lam
        lam = cx[t] + A[t].T @ lam
    J = float(stage.sum().item() + final.sum().item())
    return J, grad


def descent_gain(env_id: str, x0: np.ndarray, u_lower: np.ndarray, u_upper: np.ndarray,
                 u_plan: np.ndarray, goal: np.ndarray | None = None) -> Descent:
    """L-BFGS-B inside ``[u_lower, u_upper]`` (``[m]`` each) from the label ``u_plan [H, m]``
    of the state ``x0 [n]`` (goal ``[n]`` or None) on env ``env_id``'s true H-step cost."""
    env_system = system(env_id)
    u_plan = np.asarray(u_plan, np.float64)
    H, m = u_plan.shape
    lo, hi = np.asarray(u_lower, np.float64), np.asarray(u_upper, np.float64)

    def f(z: np.ndarray) -> tuple[float, np.ndarray]:
        J, grad = horizon_cost_and_grad(env_system, x0, z.reshape(H, m), goal)
        return J, grad.ravel()

    J0 = f(u_plan.ravel())[0]
    res = minimize(f, u_plan.ravel(), jac=True, method="L-BFGS-B",
                   bounds=[(lo[j], hi[j]) for _ in range(H) for j in range(m)],
                   options=LBFGSB_OPTIONS)
    J1 = float(res.fun)
    return Descent((J0 - min(J1, J0)) / max(1.0, abs(J0)), J0, J1)


def split_gains(env_id: str, split: Any, rows: Any = None) -> np.ndarray:
    """:func:`descent_gain` of the labels ``rows`` (default all) of a dataset split (a
    :class:`kcpo_gym.data.Dataset` split or a dict of its arrays) -> ``gain [len(rows)]``."""
    n = split["x_init"].shape[0]
    rows = range(n) if rows is None else rows
    goals = split["goal"] if "goal" in split else None
    return np.array([descent_gain(env_id, split["x_init"][i], split["u_lower"][i],
                                  split["u_upper"][i], split["u_plan"][i],
                                  None if goals is None else goals[i]).gain for i in rows])
