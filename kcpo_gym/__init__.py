"""kcpo-gym: constrained-control environments, exact box-constrained solvers, expert datasets.

``import kcpo_gym`` registers the ``KCPO/*`` Gymnasium environments.
"""

__version__ = "0.1.0"

from kcpo_gym.envs import register_envs as _register_envs  # noqa: E402

_register_envs()
