"""Policies: one acting protocol for everything that acts in a kcpo-gym env, and the learned
policies (KCPO and its three baselines), their training, checkpoints, registry and zoo.

```python
from kcpo_gym import policies
policies.list_policies()              # ["kcpo", "reflexnet", "riccatinet", "rnn"] + plug-ins
p = policies.make("kcpo", "pendulum", horizon=10, seed=0)
history = policies.fit(p, "pendulum/boxddp-T10-v0", epochs=250)
u = p.plan(x_init, u_lower, u_upper)             # [B, T, m], inside each box exactly
a = p.act(obs)                                   # the env's observation -> action(s)
p.save("kcpo.safetensors"); q = policies.load("kcpo.safetensors")
q = policies.load_pretrained("kcpo", "pendulum")  # the zoo
```

Acting protocol:
- :class:`BasePolicy` — ``act(obs)``, ``reset()``, ``name``, ``env_id``.
- :class:`FeedbackController`, :class:`RandomPolicy`, :class:`ZeroPolicy`, :class:`ExpertPolicy`
  — reference policies.

Learned policies:
- :class:`Policy` — the base (``plan``, ``loss``, ``save``, ``config``, ``horizon``).
- :class:`KCPOPolicy`, :class:`RNNPolicy`, :class:`ReflexNetPolicy`, :class:`RiccatiNetPolicy`.
- :class:`ReflexNetBoxPolicy`, :class:`RNNBoxPolicy`, :class:`RiccatiNetBoxPolicy` — the rows
  that read the box (``reflexnet+box``, ``rnn+box``, ``riccatinet+box``: ``bounds_input=True``).
- :func:`list_policies`, :func:`make`, :func:`policy_class` — the registry (entry-point group
  ``kcpo_gym.policies`` for plug-ins; :data:`BOX_READING_ROWS`).
- :func:`fit` — imitation training; :func:`load` — checkpoints; :func:`load_pretrained`,
  :func:`list_pretrained` — the zoo; :func:`resolve` — any policy from a string.
"""

from kcpo_gym.policies.base import BasePolicy, Observation, Policy, parse_observation
from kcpo_gym.policies.checkpoint import CheckpointError, load, read_metadata
from kcpo_gym.policies.kcpo import KCPOPolicy
from kcpo_gym.policies.reference import (
    ExpertPolicy,
    FeedbackController,
    RandomPolicy,
    ZeroPolicy,
)
from kcpo_gym.policies.reflexnet import ReflexNetBoxPolicy, ReflexNetPolicy
from kcpo_gym.policies.registry import (
    BOX_READING_ROWS,
    ENTRY_POINT_GROUP,
    list_policies,
    make,
    policy_class,
)
from kcpo_gym.policies.riccatinet import RiccatiNetBoxPolicy, RiccatiNetPolicy
from kcpo_gym.policies.rnn import RNNBoxPolicy, RNNPolicy
from kcpo_gym.policies.training import fit
from kcpo_gym.policies.zoo import ZooError, list_pretrained, load_pretrained, resolve

__all__ = [
    # acting protocol
    "BasePolicy", "Observation", "parse_observation",
    "FeedbackController", "RandomPolicy", "ZeroPolicy", "ExpertPolicy",
    # learned policies
    "Policy", "KCPOPolicy", "RNNPolicy", "ReflexNetPolicy", "RiccatiNetPolicy",
    "RNNBoxPolicy", "ReflexNetBoxPolicy", "RiccatiNetBoxPolicy",
    # registry, training, checkpoints
    "BOX_READING_ROWS", "ENTRY_POINT_GROUP", "list_policies", "make", "policy_class", "fit",
    "load", "read_metadata", "CheckpointError",
    # zoo
    "load_pretrained", "list_pretrained", "resolve", "ZooError",
]
