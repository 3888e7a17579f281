"""The sweeps' protocols by name: :data:`PRESETS` (seeds, epochs and the rest of each preset),
the envs each data family covers (:data:`FAMILY_ENVS`, :func:`default_envs`), the default
tracks and the data-budget seeds, and the policies a preset sweeps (:func:`preset_policies`)."""

from __future__ import annotations

from typing import Any

from kcpo_gym.envs.box_families import CURVE_SCALES, FAMILIES

__all__ = ["BOX_BOARD_POLICIES", "BUDGET_SEEDS", "DEFAULT_TRACKS", "FAMILY_ENVS", "PRESETS",
           "default_envs", "preset_policies"]

#: The box board's main rows: KCPO (it reads the box through its MPC layer) and the three
#: baselines that read the box; their blind twins run beside them as the control.
BOX_BOARD_POLICIES = ("kcpo", "reflexnet+box", "riccatinet+box", "rnn+box")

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
    # the box board (leaderboards/mpc-boxes-T10-v0): the box-randomized dense sets,
    # KCPO and the box-reading rows x 10 seeds, the blind baselines x 3 seeds as a control,
    # every box family and the closed-loop curve down to where the MPC fails. Epochs: the
    # dense board's 1,600 gradient updates at batch 250 (its 100 train episodes x 100 steps
    # = 10,000 samples = 40 updates an epoch, x 40 epochs); here 200 train episodes x 100
    # steps = 20,000 samples = 80 updates an epoch, so 20 epochs
    "mpc-boxes": {"seeds": tuple(range(10)), "epochs": 20, "batch_size": 250,
                  "data": "mpc-boxes",
                  "tracks": ("imitation", "closed_loop", "closed_loop_curve",
                             "closed_loop_families", "timing"),
                  "families": tuple(FAMILIES),
                  "family_episodes": 40, "family_seed": 0,
                  "curve_scales": CURVE_SCALES,
                  "policies": BOX_BOARD_POLICIES,
                  "control": ("reflexnet", "riccatinet", "rnn"), "control_seeds": (0, 1, 2)},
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
    "mpc-boxes": ("KCPO/Pendulum-v0", "KCPO/CartpoleSwingUp-v0", "KCPO/Reacher-v0",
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


def preset_policies(preset: str | None) -> list[str] | None:
    """The policies ``preset`` sweeps when none are named (None: every registered policy)."""
    names = PRESETS.get(preset or "", {}).get("policies")
    return None if names is None else list(names)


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
