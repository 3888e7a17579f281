"""Per-env defaults of the learned policies: one table, looked up one way.

The keys are dataset-id env parts (``system.short_name``). An env not in the table takes the
entry of the longest key its short name starts with (``cartpole-swingup-pymunk`` and
``differential-drive-v1`` take ``cartpole-swingup`` and ``differential-drive``), else the
fallback.
"""

from __future__ import annotations

from typing import Any

__all__ = ["LATENT_DIMS", "default_latent_dim"]

#: Default latent size z per policy and env (the paper's code; RiccatiNet uses 6 on the
#: differential drive where KCPO uses 4).
LATENT_DIMS: dict[str, dict[str, int]] = {
    "kcpo": {"pendulum": 2, "cartpole-swingup": 8, "reacher": 4, "differential-drive": 4},
    "riccatinet": {"pendulum": 2, "cartpole-swingup": 8, "reacher": 4, "differential-drive": 6},
}
FALLBACK_LATENT_DIM = 4


def default_latent_dim(policy: str, system: Any) -> int:
    """The default latent size of ``policy`` on ``system`` (a :class:`ControlSystem`)."""
    table = LATENT_DIMS[policy]
    name = system.short_name
    keys = sorted((k for k in table if name == k or name.startswith(k + "-")), key=len)
    return table[keys[-1]] if keys else FALLBACK_LATENT_DIM
