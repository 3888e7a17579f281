"""Control solvers: the exact differentiable box-constrained LQ layer and batched Box-DDP.

- :func:`box_lq` — exact, differentiable box-constrained LQ (see :mod:`kcpo_gym.control.lq`).
- :func:`box_ddp` — batched control-limited iLQR / Box-DDP, compiled, on any env's dynamics or
  a Python callable (the method: :mod:`kcpo_gym.control.ddp`; the solver:
  :mod:`kcpo_gym.control.compiled_ddp`). ``compiled_box_ddp`` is the same function under the
  name its files' recipes record.
"""

from kcpo_gym.control.compiled_ddp import box_ddp, compiled_box_ddp
from kcpo_gym.control.ddp import BoxDDPResult
from kcpo_gym.control.lq import BoxLQResult, box_lq

__all__ = ["box_lq", "BoxLQResult", "box_ddp", "BoxDDPResult", "compiled_box_ddp"]
