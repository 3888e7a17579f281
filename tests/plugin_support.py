"""Test helper: lay out a plug-in distribution as ``pip install --target`` would leave it, and the
one example plug-in policy (``affine``) that ``tests/test_leaderboard.py`` scores and
``benchmarks/main_job.py`` times against a published board."""

import textwrap
from pathlib import Path


def install_plugin(site: Path, package: str, source: str, entry_points: str) -> None:
    """Write ``site/<package>/__init__.py`` (``source``, dedented) and a ``<package>-0.1.dist-info``
    whose ``entry_points.txt`` is ``entry_points``; put ``site`` on ``sys.path`` to install it."""
    (site / package).mkdir(parents=True)
    (site / package / "__init__.py").write_text(textwrap.dedent(source))
    info = site / f"{package}-0.1.dist-info"
    info.mkdir()
    name = package.replace("_", "-")
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(entry_points)


#: The example plug-in policy: a linear map from the state to the whole plan, squashed into the
#: box (entry point ``affine`` of ``kcpo_gym.policies``).
AFFINE_SOURCE = '''
import torch

from kcpo_gym.policies import Policy
from kcpo_gym.policies.base import squash_into_box


class Affine(Policy):
    """A linear map from the state to the whole plan, squashed into the box."""

    name = "affine"

    def __init__(self, env_id, horizon=10):
        super().__init__(env_id, horizon)
        self.layer = torch.nn.Linear(self.input_dim, horizon * self.n_ctrl)

    def _plan(self, x_init, u_lower, u_upper, goal):
        y = self.layer(self.network_input(x_init, goal))
        return squash_into_box(y.view(-1, self.horizon, self.n_ctrl), u_lower, u_upper)
'''


def install_affine_plugin(site: Path) -> Path:
    """Install the ``affine`` plug-in (:data:`AFFINE_SOURCE`) under ``site``; returns ``site``
    (put it on ``sys.path`` or ``PYTHONPATH``)."""
    install_plugin(site, "affine_plugin", AFFINE_SOURCE,
                   "[kcpo_gym.policies]\naffine = affine_plugin:Affine\n")
    return site
