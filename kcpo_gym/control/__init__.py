"""Control solvers: the exact differentiable box-constrained LQ layer and batched Box-DDP.

- :func:`box_lq` — exact, differentiable box-constrained LQ (see :mod:`kcpo_gym.control.lq`).
- :func:`box_ddp` — batched control-limited iLQR / Box-DDP (see :mod:`kcpo_gym.control.ddp`).
- :func:`compiled_box_ddp` — the same Box-DDP compiled, on an analytic env's generated dynamics
  (see :mod:`kcpo_gym.control.compiled_ddp`).
"""

from kcpo_gym.control.compiled_ddp import compiled_box_ddp
from kcpo_gym.control.ddp import BoxDDPResult, box_ddp
from kcpo_gym.control.lq import BoxLQResult, box_lq

__all__ = ["box_lq", "BoxLQResult", "box_ddp", "BoxDDPResult", "compiled_box_ddp"]
