"""The leaderboard: scores any policy on any env with a dataset, by one protocol.

:mod:`~kcpo_gym.leaderboard.metrics` holds the metric definitions (imitation MSE, bound
violation, closed-loop cost in the Gymnasium env), shared by ``kcpo-gym evaluate``, the zoo and
the leaderboard.
"""

from kcpo_gym.leaderboard.metrics import (
    ClosedLoopResult,
    closed_loop,
    closed_loop_metrics,
    imitation_metrics,
    imitation_mse,
    max_violation,
    plan_split,
)

__all__ = ["ClosedLoopResult", "closed_loop", "closed_loop_metrics", "imitation_metrics",
           "imitation_mse", "max_violation", "plan_split"]
