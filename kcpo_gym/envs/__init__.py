"""The four constrained-control environments, their systems, and the batched rollout helper.

``import kcpo_gym`` registers the Gymnasium ids ``KCPO/Pendulum-v0``, ``KCPO/CartpoleSwingUp-v0``,
``KCPO/Reacher-v0`` and ``KCPO/DifferentialDrive-v0``. A fifth env plugs in by adding a module that
defines its ``SYSTEM`` (a :class:`ControlSystem`), its env class and ``feedback_controller``, and
one entry in ``_MODULES`` below.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from kcpo_gym.envs.base import BoxConstrainedEnv, parse_bounds
from kcpo_gym.envs.system import ControlSystem, RolloutResult

# env id -> (module, env class name)
_MODULES: dict[str, tuple[str, str]] = {
    "KCPO/Pendulum-v0": ("kcpo_gym.envs.pendulum", "PendulumEnv"),
    "KCPO/CartpoleSwingUp-v0": ("kcpo_gym.envs.cartpole_swingup", "CartpoleSwingUpEnv"),
    "KCPO/Reacher-v0": ("kcpo_gym.envs.reacher", "ReacherEnv"),
    "KCPO/DifferentialDrive-v0": ("kcpo_gym.envs.differential_drive", "DifferentialDriveEnv"),
}
ENV_IDS: tuple[str, ...] = tuple(_MODULES)


def _canonical_id(env_id: str) -> str:
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a str, got {type(env_id).__name__}")
    key = env_id.split(":", 1)[1] if env_id.startswith("kcpo_gym:") else env_id
    if key in _MODULES:
        return key
    for eid in _MODULES:  # short names: "pendulum", "cartpole-swingup", ...
        if importlib.import_module(_MODULES[eid][0]).SYSTEM.short_name == key:
            return eid
    raise ValueError(f"unknown env_id {env_id!r}; known: {', '.join(ENV_IDS)}")


def _module(env_id: str):
    return importlib.import_module(_MODULES[_canonical_id(env_id)][0])


def system(env_id: str) -> ControlSystem:
    """The :class:`ControlSystem` of an env id (``"KCPO/Pendulum-v0"``) or short name."""
    return _module(env_id).SYSTEM


def feedback_controller(env_id: str) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
    """A simple hand-designed feedback law for the env: obs dict (numpy, [n] or [B, n]) -> u."""
    return _module(env_id).feedback_controller


def rollout(env_id: str, policy_fn: Callable[[dict[str, Any]], Any], x0: Any,
            bounds: tuple[Any, Any] | None = None, steps: int | None = None,
            goal: Any = None) -> RolloutResult:
    """Batched torch rollout of B systems; see :meth:`ControlSystem.rollout`. x0: [B, n]."""
    return system(env_id).rollout(policy_fn, x0, bounds, steps, goal)


def register_envs() -> None:
    """Register the four ids with Gymnasium (idempotent)."""
    for env_id, (module, cls) in _MODULES.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=f"{module}:{cls}",
                         max_episode_steps=importlib.import_module(module).SYSTEM.max_episode_steps)


__all__ = ["ENV_IDS", "BoxConstrainedEnv", "ControlSystem", "RolloutResult", "feedback_controller",
           "parse_bounds", "register_envs", "rollout", "system"]
