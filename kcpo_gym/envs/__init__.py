"""The constrained-control environments, their systems, native vector envs and the rollout helper.

``import kcpo_gym`` registers the Gymnasium ids ``KCPO/Pendulum-v0``, ``KCPO/CartpoleSwingUp-v0``,
``KCPO/Reacher-v0``, ``KCPO/DifferentialDrive-v0`` and ``KCPO/DifferentialDrive-v1`` (v0's system
with a wheel-speed box that binds), and the engine variants ``KCPO/ReacherMujoco-v0`` and
``KCPO/CartpoleSwingUpPymunk-v0``. :func:`twins` gives an env's declared engine twins
(``ControlSystem.twin_of``).

A fifth env plugs in by writing a module that defines its ``SYSTEM`` (a
:class:`~kcpo_gym.envs.system.ControlSystem` with its dynamics, cost, sampler, bounds, feedback
law and expert settings), its env class (``class XEnv(BoxConstrainedEnv): system = SYSTEM`` with
``_draw``) and, for analytic dynamics, its vector env class (``class XVectorEnv(
BoxConstrainedVectorEnv): system = SYSTEM``), and adding one entry to :data:`ENV_MODULES`
(``env id -> (module, env class, vector env class or None)``) before :func:`register_envs` runs.
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium as gym

from kcpo_gym.envs.base import BoxConstrainedEnv
from kcpo_gym.envs.rollout import RolloutResult
from kcpo_gym.envs.rollout import rollout as _rollout
from kcpo_gym.envs.system import ControlSystem
from kcpo_gym.envs.vector import BoxConstrainedVectorEnv

#: env id -> (module, env class, native vector env class or None)
ENV_MODULES: dict[str, tuple[str, str, str | None]] = {
    "KCPO/Pendulum-v0": ("kcpo_gym.envs.pendulum", "PendulumEnv", "PendulumVectorEnv"),
    "KCPO/CartpoleSwingUp-v0": ("kcpo_gym.envs.cartpole_swingup", "CartpoleSwingUpEnv",
                                "CartpoleSwingUpVectorEnv"),
    "KCPO/Reacher-v0": ("kcpo_gym.envs.reacher", "ReacherEnv", "ReacherVectorEnv"),
    "KCPO/DifferentialDrive-v0": ("kcpo_gym.envs.differential_drive", "DifferentialDriveEnv",
                                  "DifferentialDriveVectorEnv"),
    "KCPO/DifferentialDrive-v1": ("kcpo_gym.envs.differential_drive", "DifferentialDriveV1Env",
                                  "DifferentialDriveV1VectorEnv"),
    "KCPO/ReacherMujoco-v0": ("kcpo_gym.envs.reacher_mujoco", "ReacherMujocoEnv",
                              "ReacherMujocoVectorEnv"),
    "KCPO/CartpoleSwingUpPymunk-v0": ("kcpo_gym.envs.cartpole_swingup_pymunk",
                                      "CartpoleSwingUpPymunkEnv",
                                      "CartpoleSwingUpPymunkVectorEnv"),
}


def env_ids() -> tuple[str, ...]:
    """The registered kcpo-gym env ids, in registration order."""
    return tuple(ENV_MODULES)


def canonical_env_id(env_id: str) -> str:
    """The env id for an id (``"KCPO/Pendulum-v0"``, ``"kcpo_gym:KCPO/Pendulum-v0"``) or a short
    name (``"pendulum"``, the dataset-id prefix). ``ValueError`` listing the known ids."""
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a str, got {type(env_id).__name__}")
    key = env_id.split(":", 1)[1] if env_id.startswith("kcpo_gym:") else env_id
    if key in ENV_MODULES:
        return key
    for eid in ENV_MODULES:
        if _system_of(eid).short_name == key:
            return eid
    names = ", ".join(f"{e} ({_system_of(e).short_name})" for e in ENV_MODULES)
    raise ValueError(f"unknown env_id {env_id!r}; known: {names}")


def _load(env_id: str):
    return importlib.import_module(ENV_MODULES[env_id][0])


def _system_of(env_id: str) -> ControlSystem:
    """The system of a registered id: its env class's ``system`` (one module may hold several
    versions of an env, e.g. DifferentialDrive-v0 and -v1)."""
    return getattr(_load(env_id), ENV_MODULES[env_id][1]).system


def system(env_id: str) -> ControlSystem:
    """The :class:`ControlSystem` of an env id (``"KCPO/Pendulum-v0"``) or short name."""
    return _system_of(canonical_env_id(env_id))


def twins(env_id: str) -> tuple[str, ...]:
    """The declared twins of an env (id or short name), in both directions: the env its system
    names in ``twin_of`` and every env whose system names it, in registration order. A policy
    acts only in its own env or a twin (:meth:`kcpo_gym.policies.Policy.check_env`); equal
    dimensions are not enough. ``ValueError`` for an unknown id or a declaration that names an
    unknown env or one with other dimensions."""
    target = canonical_env_id(env_id)
    out = []
    for eid in ENV_MODULES:
        declared = system(eid).twin_of
        if declared is None:
            continue
        other = canonical_env_id(declared)
        if target in (eid, other) and eid != other:
            out.append(other if eid == target else eid)
    mine = system(target)
    for eid in out:
        theirs = system(eid)
        if (theirs.n_state, theirs.n_ctrl, theirs.goal_conditioned) != \
                (mine.n_state, mine.n_ctrl, mine.goal_conditioned):
            raise ValueError(f"{eid} and {target} are declared twins (twin_of) but their state/"
                             f"control dimensions differ")
    return tuple(dict.fromkeys(sorted(out, key=list(ENV_MODULES).index)))


def rollout(env_id: str, policy: Any, x0: Any, bounds: tuple[Any, Any] | None = None,
            steps: int | None = None, goal: Any = None) -> RolloutResult:
    """Closed-loop rollout of B systems at once; see :func:`kcpo_gym.envs.rollout.rollout`."""
    return _rollout(system(env_id), policy, x0, bounds, steps, goal)


def register_envs() -> None:
    """Register every id of :data:`ENV_MODULES` with Gymnasium (idempotent)."""
    for env_id, (module, cls, vector_cls) in ENV_MODULES.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=f"{module}:{cls}",
                         vector_entry_point=f"{module}:{vector_cls}" if vector_cls else None,
                         max_episode_steps=_system_of(env_id).max_episode_steps)


__all__ = ["ENV_MODULES", "BoxConstrainedEnv", "BoxConstrainedVectorEnv", "ControlSystem",
           "RolloutResult", "canonical_env_id", "env_ids", "register_envs", "rollout", "system",
           "twins"]
