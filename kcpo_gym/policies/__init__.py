"""Policies: one acting protocol (:class:`BasePolicy`) for everything that acts in a kcpo-gym env.

- :class:`BasePolicy` — the interface (``act(obs)``, ``reset()``, ``name``, ``env_id``).
- :class:`FeedbackController`, :class:`RandomPolicy`, :class:`ExpertPolicy` — the reference
  policies (the env's controller, random actions in the box, the Box-DDP expert in closed loop).
"""

from kcpo_gym.policies.base import BasePolicy, Observation, parse_observation
from kcpo_gym.policies.reference import ExpertPolicy, FeedbackController, RandomPolicy

__all__ = ["BasePolicy", "ExpertPolicy", "FeedbackController", "Observation", "RandomPolicy",
           "parse_observation"]
