"""The reference policies: the env's feedback controller, uniform random actions, the zero
action clipped into the box, and the Box-DDP expert in closed loop. They present the same
:class:`~kcpo_gym.policies.base.BasePolicy` interface as the learned policies.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kcpo_gym.policies.base import BasePolicy

__all__ = ["ExpertPolicy", "FeedbackController", "RandomPolicy", "ZeroPolicy"]


class FeedbackController(BasePolicy):
    """The env's hand-designed feedback law (``system.feedback_law``), e.g. energy-shaping
    swing-up with PD balance for the pendulum; see each env module."""

    name = "controller"

    def _act(self, state, u_lower, u_upper, goal):
        return self.system.feedback_law(state, u_lower, u_upper, goal)


class RandomPolicy(BasePolicy):
    """Controls drawn uniformly from each observation's box. ``seed`` seeds its generator;
    :meth:`reset` does not reseed (episodes differ)."""

    name = "random"

    def __init__(self, env_id: str, seed: int | None = 0):
        super().__init__(env_id)
        self.seed = seed
        self._rng = np.random.default_rng(seed)

    def _act(self, state, u_lower, u_upper, goal):
        return self._rng.uniform(u_lower, u_upper)


class ZeroPolicy(BasePolicy):
    """Doing nothing: the zero action clipped into each observation's box (``[B, m]``). With
    :class:`RandomPolicy` it sets the closed-loop score's zero (the better of the two)."""

    name = "zero"

    def _act(self, state, u_lower, u_upper, goal):
        return np.clip(np.zeros_like(u_lower), u_lower, u_upper)


class ExpertPolicy(BasePolicy):
    """The Box-DDP expert as a closed-loop policy: receding horizon, replanning every step from
    the observed state and box, warm-started from the previous plan shifted by one step.

    Args:
        env_id: the env.
        horizon: planning horizon T (10 is the datasets' default).
        solver: the solver a recipe names (:data:`kcpo_gym.experts.generation.SOLVERS`; None:
            none recorded). The package's one Box-DDP plans either way, one warm-started solve
            per step: through :class:`~kcpo_gym.experts.BoxDDPExpert` (``last_plan`` its
            result), or for :data:`~kcpo_gym.experts.generation.SOLVER` through
            :func:`kcpo_gym.experts.label.label` without its re-solves (``last_plan`` a
            :class:`~kcpo_gym.experts.label.LabelResult`).
        **expert_kwargs: passed to :class:`kcpo_gym.experts.BoxDDPExpert` (``tol``,
            ``max_iter``, ``decrease_tol``).
    """

    name = "expert"

    def __init__(self, env_id: str, horizon: int = 10, solver: str | None = None,
                 **expert_kwargs: Any):
        super().__init__(env_id)
        from kcpo_gym.experts import BoxDDPExpert
        from kcpo_gym.experts.generation import RETIRED_SOLVER, SOLVER, SOLVERS

        self.solver = RETIRED_SOLVER if solver is None else solver
        if self.solver not in SOLVERS:
            raise ValueError(f"solver: expected one of {', '.join(map(repr, SOLVERS))}, got "
                             f"{solver!r}")
        self.expert = BoxDDPExpert(self.env_id, horizon=horizon, **expert_kwargs)
        self._compiled = self.solver == SOLVER
        self.horizon = self.expert.horizon
        self._warm: np.ndarray | None = None
        self.last_plan = None  #: the Box-DDP result of the latest step (diagnostics)

    @classmethod
    def from_dataset_metadata(cls, metadata: dict[str, Any]) -> ExpertPolicy:
        """The closed-loop expert of a dataset: its env, horizon, tolerance, iteration cap and
        solver (``metadata`` as :attr:`kcpo_gym.data.Dataset.metadata`; a recipe without
        ``solver`` was made by the retired torch Box-DDP, and the one solver plans for it).
        For a Box-DDP dataset the horizon is the dataset's T; for a receding-horizon dataset
        (expert ``"mpc"``, ids ``<env>/mpc-H<H>-T<T>-v0``) it is the MPC's H
        (``parameters["horizon"]``), so this is the H-step MPC that labelled it. The
        ``BoxDDPExpert`` entry point of the ``kcpo_gym.dataset_policies`` group (the Minari
        export uses it)."""
        expert = metadata["expert"]
        params = expert["parameters"]
        horizon = params["horizon"] if expert.get("name") == "mpc" else metadata["horizon"]
        return cls(metadata["env_id"], horizon=int(horizon), solver=params.get("solver"),
                   tol=params.get("tol"), max_iter=params.get("max_iter"),
                   decrease_tol=params.get("decrease_tol"))

    def reset(self) -> None:
        self._warm = None

    def _act(self, state, u_lower, u_upper, goal):
        warm = self._warm
        if warm is not None and warm.shape[0] == state.shape[0]:
            warm = np.concatenate([warm[:, 1:], warm[:, -1:]], axis=1)
        else:
            warm = None
        if not self._compiled:
            sol = self.expert.plan(state, u_lower, u_upper, goal, u_init=warm)
            self._warm = sol.u.detach().numpy()
        else:
            from kcpo_gym.experts.label import label

            e = self.expert
            sol = label(state, (u_lower, u_upper), goal, env_id=self.env_id,
                        horizon=self.horizon, warm_start=warm, tol=e.tol, max_iter=e.max_iter,
                        decrease_tol=0.0 if e.decrease_tol is None else e.decrease_tol,
                        retry=False)
            self._warm = np.array(sol.u)
        self.last_plan = sol
        return self._warm[:, 0]

