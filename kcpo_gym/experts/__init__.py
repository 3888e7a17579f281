"""Box-DDP experts on the true dynamics, and expert-dataset generation (SPEC §4)."""

from kcpo_gym.experts.box_ddp_expert import EXPERT_DEFAULTS, BoxDDPExpert
from kcpo_gym.experts.generation import (
    dataset_id_for,
    default_dataset_ids,
    draw_initial_states,
    generate_dataset,
    generate_splits,
    parse_dataset_id,
)

__all__ = ["EXPERT_DEFAULTS", "BoxDDPExpert", "dataset_id_for", "default_dataset_ids",
           "draw_initial_states", "generate_dataset", "generate_splits", "parse_dataset_id"]
