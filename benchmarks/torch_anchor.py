"""The retired torch Box-DDP as the benchmarks' anchor.

The package has one Box-DDP (the compiled :func:`kcpo_gym.control.box_ddp`); the torch
implementation that made the published files up to the mpc v1 sets lives in
``tests/torch_box_ddp.py`` as the tests' oracle. The benchmarks that compare the two import it
from there through this module:

- :func:`oracle`: while active, :class:`kcpo_gym.experts.BoxDDPExpert` plans with the torch
  oracle (the env's batched ``dynamics``, autograd or an engine's ``jacobians``), as it did
  before the retirement;
- :func:`certified_plans`: the mpc family's torch planner of that time (a warm solve, then the
  cold re-solve and warm continuations of the uncertified rows), the same signature as
  :func:`kcpo_gym.experts.mpc.certified_plans`;
- :func:`mpc_planner`: while active, :func:`kcpo_gym.experts.mpc.run_mpc_episodes` plans with
  :func:`certified_plans`.
"""

from __future__ import annotations

import contextlib
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from torch_box_ddp import torch_box_ddp  # noqa: E402

__all__ = ["certified_plans", "mpc_planner", "oracle"]


@contextlib.contextmanager
def oracle() -> Iterator[None]:
    """``BoxDDPExpert.plan`` on the torch oracle while active."""
    from kcpo_gym.envs import system
    from kcpo_gym.experts import box_ddp_expert

    def box_ddp(dynamics: str, *args: Any, **kwargs: Any) -> Any:
        s = system(dynamics)
        return torch_box_ddp(s.dynamics, *args, **kwargs,
                             jacobians=None if s.differentiable else s.jacobians)

    real = box_ddp_expert.box_ddp
    box_ddp_expert.box_ddp = box_ddp
    try:
        yield
    finally:
        box_ddp_expert.box_ddp = real


def _plan(expert: Any, x, lo, hi, goal, warm) -> dict[str, np.ndarray]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sol = expert.plan(x, lo, hi, goal, u_init=warm)
    return {"x": sol.x.numpy().copy(), "u": sol.u.numpy().copy(),
            "cost": sol.cost.numpy().copy(), "converged": sol.converged.numpy().astype(bool),
            "iterations": sol.iterations.numpy().astype(np.int64)}


def certified_plans(env_id: str, plan_horizon: int, x: np.ndarray, lo: np.ndarray,
                    hi: np.ndarray, goal: np.ndarray | None = None,
                    warm: np.ndarray | None = None, recipe: Any = None
                    ) -> tuple[dict[str, np.ndarray], int]:
    """The mpc family's torch planner: ``({"x", "u", "cost", "converged", "iterations"},
    rows retried)`` as :func:`kcpo_gym.experts.mpc.certified_plans`."""
    from kcpo_gym.experts import mpc

    rc = mpc.current_recipe(env_id) if recipe is None else recipe
    expert, retry = mpc.mpc_experts(env_id, plan_horizon, rc)
    with oracle():
        sol = _plan(expert, x, lo, hi, goal, warm)
        bad = np.flatnonzero(~sol["converged"])
        for attempt in range(1 + rc.retry_continuations):
            rows = np.flatnonzero(~sol["converged"])
            if rows.size == 0:
                break
            again = _plan(retry, x[rows], lo[rows], hi[rows],
                          None if goal is None else goal[rows],
                          None if attempt == 0 else sol["u"][rows])
            ok = again["converged"] | (again["cost"] < sol["cost"][rows])
            spent = sol["iterations"][rows].copy()
            for key in ("x", "u", "cost", "converged", "iterations"):
                sol[key][rows[ok]] = again[key][ok]
            sol["iterations"][rows] = spent + again["iterations"]
    return sol, int(bad.size)


@contextlib.contextmanager
def mpc_planner() -> Iterator[None]:
    """``kcpo_gym.experts.mpc.run_mpc_episodes`` on :func:`certified_plans` while active."""
    from kcpo_gym.experts import mpc

    def planner(env_id: str, plan_horizon: int, recipe: Any):
        return lambda x, lo, hi, goal, warm: certified_plans(env_id, plan_horizon, x, lo, hi,
                                                            goal, warm, recipe)

    real = mpc._planner
    mpc._planner = planner
    try:
        yield
    finally:
        mpc._planner = real
