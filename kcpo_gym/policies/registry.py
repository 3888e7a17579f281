"""The policy registry: built-ins in a dict, plug-ins from the entry-point group, one lookup.

A plug-in is any installed distribution that declares, in its metadata,

.. code-block:: toml

    [project.entry-points."kcpo_gym.policies"]
    mypolicy = "mypackage.module:MyPolicy"

where ``MyPolicy`` subclasses :class:`kcpo_gym.policies.Policy` (constructor ``MyPolicy(env_id,
horizon=10, **config)``). It then appears in :func:`list_policies` and works with :func:`make`,
:func:`~kcpo_gym.policies.fit`, checkpoints and the zoo, with no change to kcpo-gym. Entry points
are read at every call, so a distribution installed while Python runs is seen.
"""

from __future__ import annotations

import importlib
import inspect
import warnings
from importlib import metadata
from typing import Any

import torch

from kcpo_gym.core.validation import check_int
from kcpo_gym.envs import canonical_env_id
from kcpo_gym.policies.base import Policy

__all__ = ["BOX_READING_ROWS", "BOX_SUFFIX", "BUILTIN_POLICIES", "ENTRY_POINT_GROUP", "blind_row",
           "list_policies", "make", "policy_class", "require_box_input"]

ENTRY_POINT_GROUP = "kcpo_gym.policies"

#: name -> "module:Class" of the built-in learned policies (imported on first use).
BUILTIN_POLICIES: dict[str, str] = {
    "kcpo": "kcpo_gym.policies.kcpo:KCPOPolicy",
    "reflexnet": "kcpo_gym.policies.reflexnet:ReflexNetPolicy",
    "riccatinet": "kcpo_gym.policies.riccatinet:RiccatiNetPolicy",
    "rnn": "kcpo_gym.policies.rnn:RNNPolicy",
}

#: name -> "module:Class" of the rows that read the box: each blind baseline with
#: ``bounds_input=True``, a row of its own (docs/leaderboard.md, "Box families"). Not in
#: :func:`list_policies`'s default answer (every preset sweeps that list); resolvable by
#: :func:`make`, :func:`policy_class`, checkpoints and the sweep by name.
BOX_READING_ROWS: dict[str, str] = {
    "reflexnet+box": "kcpo_gym.policies.reflexnet:ReflexNetBoxPolicy",
    "riccatinet+box": "kcpo_gym.policies.riccatinet:RiccatiNetBoxPolicy",
    "rnn+box": "kcpo_gym.policies.rnn:RNNBoxPolicy",
}


#: The suffix of a row that reads the box: ``<blind row>+box``.
BOX_SUFFIX = "+box"


def blind_row(row: str) -> str | None:
    """The blind network of a box-reading row (``"rnn+box"`` -> ``"rnn"``), None for another
    name."""
    return row.removesuffix(BOX_SUFFIX) if row.endswith(BOX_SUFFIX) else None


def require_box_input(row: str, bounds_input: Any) -> bool:
    """``True``, the only ``bounds_input`` of the box-reading row ``row``; ``ValueError``
    naming ``bounds_input`` otherwise (the blind network is the row without ``+box``)."""
    if bounds_input is not True:
        raise ValueError(f"bounds_input: {row} reads the box (True), got {bounds_input!r}; the "
                         f"blind network is {blind_row(row)!r}")
    return True


def _plugins() -> dict[str, metadata.EntryPoint]:
    found: dict[str, metadata.EntryPoint] = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in BUILTIN_POLICIES or ep.name in BOX_READING_ROWS:
            warnings.warn(f"policy plug-in {ep.name!r} ({ep.value}) is shadowed by the built-in "
                          f"policy of that name", RuntimeWarning, stacklevel=3)
            continue
        found.setdefault(ep.name, ep)
    return found


def list_policies(variants: bool = False) -> list[str]:
    """The names of the learned policies: the built-ins and the installed plug-ins, sorted;
    with ``variants``, also the rows that read the box (:data:`BOX_READING_ROWS`)."""
    names = set(BUILTIN_POLICIES) | set(_plugins())
    return sorted(names | set(BOX_READING_ROWS) if variants else names)


def policy_class(name: str) -> type[Policy]:
    """The class registered as ``name``; ``ValueError`` listing the known names."""
    if not isinstance(name, str):
        raise TypeError(f"name must be a str, got {type(name).__name__}")
    if name in BUILTIN_POLICIES or name in BOX_READING_ROWS:
        module, attr = {**BUILTIN_POLICIES, **BOX_READING_ROWS}[name].split(":")
        return getattr(importlib.import_module(module), attr)
    plugins = _plugins()
    if name not in plugins:
        raise ValueError(f"unknown policy {name!r}; known: "
                         f"{', '.join(list_policies(variants=True))}")
    cls = plugins[name].load()
    if not (isinstance(cls, type) and issubclass(cls, Policy)):
        raise TypeError(f"policy plug-in {name!r} ({plugins[name].value}) is not a subclass of "
                        f"kcpo_gym.policies.Policy")
    return cls


def make(name: str, env_id: str, horizon: int = 10, seed: int = 0, **config: Any) -> Policy:
    """A fresh policy ``name`` for ``env_id`` (an id or short name), its weights initialised from
    ``seed`` (the global torch generator is left as it was).

    ``config``: the policy's keyword arguments (see its class docstring); ``TypeError`` naming
    the ones it does not take.
    """
    cls = policy_class(name)
    env_id = canonical_env_id(env_id)
    horizon = check_int("horizon", horizon, minimum=1)
    seed = check_int("seed", seed, minimum=0)
    params = inspect.signature(cls.__init__).parameters
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        unknown = sorted(set(config) - set(params) - {"self"})
        if unknown or "env_id" in config or "horizon" in config:
            accepted = [k for k in params if k not in ("self", "env_id", "horizon")]
            raise TypeError(f"policy {name!r} takes no config {unknown or ['env_id/horizon']}; "
                            f"its options: {', '.join(accepted) or 'none'}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        policy = cls(env_id, horizon=horizon, **config)
    policy.seed = seed
    return policy
