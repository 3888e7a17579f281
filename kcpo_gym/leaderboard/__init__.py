"""The leaderboard: every registered policy on every env, by one protocol, on one machine or a
Ray cluster — and whether it generalises to control bounds it never saw in training.

```python
from kcpo_gym import leaderboard
board = leaderboard.run(preset="quick", executor="process")   # or envs=, policies=, seeds=, ...
proto = leaderboard.build_protocol("mpc-dense", envs=["pendulum"])   # the protocol, one value
board = leaderboard.run(proto, ["kcpo", "reflexnet"], "results/pendulum")
board.rows                                # the aggregate rows of leaderboard.json
print(leaderboard.show("results/leaderboard"))                 # the markdown table
```

- :func:`run` — train and score a sweep (resumable; local, process or Ray executor).
- :class:`Protocol` — what every run of a sweep is asked (envs, seeds, epochs, horizon, data
  family, tracks, batch size, data budget, box families, curve scales, control rows), one
  frozen value; :func:`build_protocol` — a
  preset's, with explicit fields in place of its own.
- :func:`show` — the markdown table of a finished sweep.
- :data:`PRESETS` — ``smoke`` (1 seed, 2 epochs), ``quick`` (3 seeds, 30 epochs), ``paper``
  (10 seeds, 250 epochs), ``mpc`` (the receding-horizon data, 5 seeds, 225 epochs),
  ``mpc-dense`` (its every-step v1, 10 seeds, 40 epochs at batch 250, with the data budget);
  all envs of the data family and all registered policies; ``mpc-boxes`` (the box board: the
  box-randomized data, KCPO and the rows that read the box × 10 seeds, the blind baselines × 3
  as a control, every box family, 20 epochs at batch 250).
- :mod:`~kcpo_gym.leaderboard.tracks` — what is measured; :mod:`~.metrics` — the metric
  definitions; :mod:`~.references` — the closed-loop 0 and 100 marks; :mod:`~.schema` — the
  results layout; :mod:`~.protocol`, :mod:`~.executors`, :mod:`~.report`, :mod:`~.figures`.
- The sweep itself: :mod:`~.presets` (the presets, the data families' envs), :mod:`~.sweep`
  (:func:`run`: specs, resume, execution), :mod:`~.baseline` (``--baseline``: its protocol and
  runs reused), :mod:`~.journal` (the journaled temporary names every write goes through),
  :mod:`~.board` (the board's files, :func:`show`), :mod:`~.rescore`.
"""

from __future__ import annotations

# an import ``x as x``: a name still importable from here, as before the split, not in __all__
from kcpo_gym.leaderboard.board import Leaderboard, show
from kcpo_gym.leaderboard.board import board_files as board_files
from kcpo_gym.leaderboard.board import write_board as write_board
from kcpo_gym.leaderboard.journal import TemporaryNames as TemporaryNames
from kcpo_gym.leaderboard.metrics import (
    ClosedLoopResult,
    closed_loop,
    closed_loop_metrics,
    imitation_metrics,
    imitation_mse,
    max_violation,
    plan_split,
)
from kcpo_gym.leaderboard.presets import BUDGET_SEEDS as BUDGET_SEEDS
from kcpo_gym.leaderboard.presets import DEFAULT_TRACKS as DEFAULT_TRACKS
from kcpo_gym.leaderboard.presets import FAMILY_ENVS as FAMILY_ENVS
from kcpo_gym.leaderboard.presets import PRESETS, default_envs
from kcpo_gym.leaderboard.protocol import Protocol, build_protocol
from kcpo_gym.leaderboard.protocol import budget_epochs as budget_epochs
from kcpo_gym.leaderboard.sweep import run

__all__ = ["PRESETS", "ClosedLoopResult", "Leaderboard", "Protocol", "build_protocol",
           "closed_loop", "closed_loop_metrics", "default_envs", "imitation_metrics",
           "imitation_mse", "max_violation", "plan_split", "run", "show"]
