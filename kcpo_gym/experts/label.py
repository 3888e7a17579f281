"""``label``: certified H-step plans for any batch of states, boxes and goals, on the compiled
Box-DDP (:func:`~kcpo_gym.control.box_ddp`): the primitive of data generation,
references and the expert in the loop.

The plans are those of the mpc family's expert (:mod:`kcpo_gym.experts.mpc`): the H-step
Box-DDP on the env's true dynamics and cost (stage cost c(x, u), its state part at x_H), with
the family's certificate (:func:`~kcpo_gym.experts.mpc.mpc_settings` tolerance and iteration
cap, :data:`~kcpo_gym.experts.mpc.DECREASE_TOL`) and its retry rule: a plan left uncertified
is solved again from zeros with :data:`~kcpo_gym.experts.mpc.RETRY_MAX_ITER` iterations, then
continued from its best plan so far up to :data:`~kcpo_gym.experts.mpc.RETRY_CONTINUATIONS`
times; the certified (else the cheapest) plan is kept and ``iterations`` counts every attempt.
The solver is the package's one Box-DDP (:func:`kcpo_gym.control.compiled_ddp.solve_arrays`,
:func:`kcpo_gym.control.box_ddp`) on the env's compiled dynamics (an engine env's through
callbacks, on one thread); every row's answer is its own, bit for bit, in any batch.

The mpc family's new files are labelled with it (their recipe's ``solver`` is
:data:`~kcpo_gym.experts.mpc.COMPILED_SOLVER`); the published v0/v1 ones were written with the
retired torch Box-DDP, and a label of this module agrees with theirs to the certificate's
tolerance, not bit for bit.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import numpy as np

from kcpo_gym.control.compiled_ddp import solve_arrays
from kcpo_gym.core.validation import check_finite, check_int
from kcpo_gym.envs import system as get_system

__all__ = ["LabelResult", "label"]


class LabelResult(NamedTuple):
    """What :func:`label` returns (numpy).

    Attributes:
        x: ``[B, H+1, n]`` the states the plan predicts (``x[:, 0]`` the given states).
        u: ``[B, H, m]`` the plans, inside each row's box.
        cost: ``[B]`` the env's H-step cost of each plan (Σ_{t<H} c(x_t, u_t) + the state part
            of c at x_H, constants included, as the datasets' ``cost``).
        converged: ``[B]`` bool, the certificate holds.
        kkt_residual: ``[B]`` the scaled projected-gradient residual of the kept plan.
        iterations: ``[B]`` int64, Box-DDP steps spent on each row over all its attempts.
        solves: the Box-DDP solves spent, summed over rows (each row's first solve plus every
            retry attempt).
        retried: rows that the first solve left uncertified.
    """

    x: np.ndarray
    u: np.ndarray
    cost: np.ndarray
    converged: np.ndarray
    kkt_residual: np.ndarray
    iterations: np.ndarray
    solves: int
    retried: int

    @property
    def total_iterations(self) -> int:
        return int(self.iterations.sum())


@functools.cache
def _env_terms(env_id: str) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
    """``(compiled dynamics, C [1, 1, d, d], Cm [1, 1, d, d], w [n])`` of an env."""
    from kcpo_gym.control.lq import prepare_cost
    from kcpo_gym.envs.compiled import compiled_dynamics

    sys_ = get_system(env_id)
    C, _ = sys_.quadratic_cost_terms()
    Csym = 0.5 * (C + C.T)
    Cm = prepare_cost(Csym, sys_.n_state)
    return (compiled_dynamics(env_id), Csym.numpy()[None, None].copy(),
            Cm.numpy()[None, None].copy(), np.asarray(sys_.weight_values, np.float64))


def label(states: Any, boxes: tuple[Any, Any], goal: Any = None, *, env_id: str, horizon: int,
          warm_start: Any = None, tol: float | None = None, max_iter: int | None = None,
          decrease_tol: float | None = None, retry: bool = True,
          retry_max_iter: int | None = None, retry_continuations: int | None = None
          ) -> LabelResult:
    """Certified H-step plans of the mpc family's expert (module docstring).

    Args:
        states: ``[B, n]`` (or ``[n]``) states in the env's representation.
        boxes: ``(lo, hi)``, each ``[B, m]``, ``[m]`` or a scalar: each row's control box.
        goal: ``[B, n]``, ``[n]`` or None (the env's default goal).
        env_id: an env id or short name (a physics-engine env through callbacks).
        horizon: H (≥ 1).
        warm_start: ``[B, H, m]`` or None (zeros); clipped into each row's box.
        tol, max_iter, decrease_tol: the certificate's tolerance, the first solve's iteration
            cap and the decrease bound (defaults: the mpc family's,
            :func:`~kcpo_gym.experts.mpc.mpc_settings` and
            :data:`~kcpo_gym.experts.mpc.DECREASE_TOL`; ``decrease_tol=0`` switches the
            decrease test off, the v0 files' certificate).
        retry: re-solve uncertified rows (the family's rule); False: one solve per row.
        retry_max_iter, retry_continuations: the re-solves' iteration cap and the number of
            warm continuations after the cold one (defaults: the family's
            :data:`~kcpo_gym.experts.mpc.RETRY_MAX_ITER`,
            :data:`~kcpo_gym.experts.mpc.RETRY_CONTINUATIONS`; a file's recipe records its own).

    Returns:
        :class:`LabelResult`.
    """
    from kcpo_gym.experts import mpc

    sys_ = get_system(env_id)
    n, m = sys_.n_state, sys_.n_ctrl
    H = check_int("horizon", horizon, minimum=1)
    x = sys_.check_state(states, name="states")
    x = np.ascontiguousarray(x.reshape(-1, n))
    B = x.shape[0]
    if not (isinstance(boxes, (tuple, list)) and len(boxes) == 2):
        raise TypeError("boxes must be a pair (lo, hi)")
    lo, hi = sys_.check_box(boxes[0], boxes[1], shape=(B,), name="boxes")
    if goal is None:
        g = np.broadcast_to(np.asarray(sys_.goal_values, np.float64), (B, n))
    else:
        check_finite("goal", goal)
        g = np.asarray(goal, np.float64)
        if g.shape not in ((n,), (B, n)):
            raise ValueError(f"goal must have shape [{B}, {n}] or [{n}], got {list(g.shape)}")
        g = np.broadcast_to(g, (B, n))
    d_tol, d_iter = mpc.mpc_settings(sys_.env_id)
    tol = float(d_tol if tol is None else tol)
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol!r}")
    max_iter = check_int("max_iter", d_iter if max_iter is None else max_iter, minimum=1)
    dec = mpc.DECREASE_TOL if decrease_tol is None else float(decrease_tol)
    if not dec >= 0:
        raise ValueError(f"decrease_tol must be >= 0, got {decrease_tol!r}")
    dec = None if dec == 0 else dec
    r_iter = check_int("retry_max_iter",
                       mpc.RETRY_MAX_ITER if retry_max_iter is None else retry_max_iter, minimum=1)
    r_cont = check_int("retry_continuations", mpc.RETRY_CONTINUATIONS
                       if retry_continuations is None else retry_continuations, minimum=0)
    lo3 = np.ascontiguousarray(np.broadcast_to(lo[:, None], (B, H, m)))
    hi3 = np.ascontiguousarray(np.broadcast_to(hi[:, None], (B, H, m)))
    if warm_start is None:
        U = np.zeros((B, H, m))
    else:
        check_finite("warm_start", warm_start)
        U = np.asarray(warm_start, np.float64)
        if U.shape != (B, H, m):
            raise ValueError(f"warm_start must have shape [{B}, {H}, {m}], got {list(U.shape)}")
    dyn, C, Cm, w = _env_terms(sys_.env_id)
    c = np.zeros((B, 1, n + m))
    c[:, 0, :n] = -w * g
    cf = np.ascontiguousarray(c[:, 0, :n])
    Cf = np.ascontiguousarray(C[0, :, :n, :n])

    def solve(rows: np.ndarray | None, u0: np.ndarray, cap: int) -> dict[str, np.ndarray]:
        sel = slice(None) if rows is None else rows
        out = solve_arrays(dyn, x[sel], u0, C, Cm, c[sel], Cf, cf[sel], lo3[sel], hi3[sel],
                           cap, tol, dec)
        if out["diverged"].any():
            raise ValueError(f"{sys_.env_id}: states/warm_start: the initial rollout is not "
                             "finite")
        X, Uo, gs = out["x"], out["u"], g[sel]
        stage = sys_.stage_cost(X[:, :-1], Uo, gs[:, None]).sum(axis=1)
        out["cost"] = stage + sys_.final_cost(X[:, -1], gs)
        return out

    sol = solve(None, U, max_iter)
    solves, retried = B, 0
    if retry:
        bad = np.flatnonzero(~sol["converged"])
        retried = int(bad.size)
        for attempt in range(1 + r_cont):
            rows_left = np.flatnonzero(~sol["converged"])
            if rows_left.size == 0:
                break
            warm = np.zeros((rows_left.size, H, m)) if attempt == 0 else sol["u"][rows_left]
            again = solve(rows_left, warm, r_iter)
            solves += int(rows_left.size)
            ok = again["converged"] | (again["cost"] < sol["cost"][rows_left])
            rows = rows_left[ok]
            spent = sol["iterations"][rows_left].copy()
            for key in ("x", "u", "cost", "converged", "kkt_residual", "iterations"):
                sol[key][rows] = again[key][ok]
            sol["iterations"][rows_left] = spent + again["iterations"]
    return LabelResult(sol["x"], sol["u"], sol["cost"], sol["converged"], sol["kkt_residual"],
                       sol["iterations"], solves, retried)
