"""The sweeps' protocols by name: :data:`PRESETS` (seeds, epochs and the rest of each preset),
the envs each data family covers (:data:`FAMILY_ENVS`, :func:`default_envs`), the default
tracks and the data-budget seeds."""

from __future__ import annotations

from typing import Any

__all__ = ["BUDGET_SEEDS", "DEFAULT_TRACKS", "FAMILY_ENVS", "PRESETS", "default_envs"]

#: preset -> seeds and epochs (every env with a default dataset, every registered policy).
PRESETS: dict[str, dict[str, Any]] = {
    "smoke": {"seeds": (0,), "epochs": 2},
    "quick": {"seeds": (0, 1, 2), "epochs": 30},
    "paper": {"seeds": tuple(range(10)), "epochs": 250},
    # the receding-horizon family; epochs: the largest val-MSE plateau over seed-0 runs, rounded
    # up to 25 (benchmarks/learning_curves.py --data mpc --epochs 250)
    "mpc": {"seeds": tuple(range(5)), "epochs": 225, "data": "mpc"},
    # the dense board (leaderboards/mpc-T10-v1): every step of the same MPC episodes, ten seeds,
    # the closed-loop OOD curve, and the data budget K = 10 and 30 train episodes (all = 100)
    "mpc-dense": {"seeds": tuple(range(10)), "epochs": 40, "batch_size": 250,
                  "data": "mpc-dense",
                  "tracks": ("imitation", "ood_curve", "closed_loop", "closed_loop_curve",
                             "timing"),
                  "budget": (10, 30)},
}
#: The envs each data family covers (``--data``): the paper's four for ``boxddp``; for ``mpc``
#: the differential drive whose box binds (v1) in place of v0.
FAMILY_ENVS: dict[str, tuple[str, ...]] = {
    "boxddp": ("KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
               "KCPO/DifferentialDrive-v0"),
    "mpc": ("KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
            "KCPO/DifferentialDrive-v1"),
    "mpc-dense": ("KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
                  "KCPO/DifferentialDrive-v1"),
}
DEFAULT_TRACKS = ("imitation", "ood_curve", "closed_loop", "timing", "mismatch")
#: The seeds of the data-budget sweeps (3 seeds per K; README "The dense board"); a board
#: whose protocol records no ``budget.seeds`` compares these.
BUDGET_SEEDS = (0, 1, 2)


def default_envs(horizon: int = 10, data: str = "boxddp") -> list[str]:
    """The envs of the data family (:data:`FAMILY_ENVS`) whose dataset at ``horizon`` is
    published (``<env>/boxddp-T<horizon>-v0``, or the ``mpc`` family's)."""
    from kcpo_gym.data import list_datasets
    from kcpo_gym.data.registry import family_dataset_id

    published = set(list_datasets())
    out = []
    for env_id in FAMILY_ENVS[_family(data)]:
        try:
            dataset_id = family_dataset_id(env_id, horizon, data)
        except ValueError:
            continue
        if dataset_id in published:
            out.append(env_id)
    return out


def _family_horizons(data: str) -> list[int]:
    """The horizons T at which the data family publishes a dataset for one of its envs."""
    from kcpo_gym.data import list_datasets
    from kcpo_gym.data.schema import parse_dataset_id

    horizons = set()
    for dataset_id in list_datasets():
        try:
            horizons.add(parse_dataset_id(dataset_id).horizon)
        except (ValueError, AttributeError):
            continue
    return [h for h in sorted(horizons) if default_envs(h, data)]


def _family(data: str) -> str:
    from kcpo_gym.data.registry import DATA_FAMILIES

    if data not in DATA_FAMILIES:
        raise ValueError(f"data: expected one of {', '.join(DATA_FAMILIES)}, got {data!r}")
    return data
