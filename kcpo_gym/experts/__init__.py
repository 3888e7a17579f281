"""Box-DDP experts on the true dynamics, and expert-dataset generation.

- :class:`BoxDDPExpert` — open-loop Box-DDP plans on an env's own dynamics (its closed-loop use is
  :class:`kcpo_gym.policies.ExpertPolicy`).
- :mod:`~kcpo_gym.experts.generation` — the default dataset protocol, chunked and resumable.
- :func:`label` — certified H-step plans of the mpc family's expert for any batch of states,
  boxes and goals (the compiled Box-DDP; :mod:`~kcpo_gym.experts.label`).
"""

from kcpo_gym.experts.box_ddp_expert import BoxDDPExpert
from kcpo_gym.experts.generation import (
    dataset_id_for,
    default_dataset_ids,
    draw_initial_states,
    generate_dataset,
    generate_splits,
    resolve_dataset_id,
)
from kcpo_gym.experts.label import LabelResult, label

__all__ = ["BoxDDPExpert", "LabelResult", "dataset_id_for", "default_dataset_ids",
           "draw_initial_states", "generate_dataset", "generate_splits", "label",
           "resolve_dataset_id"]
