"""Systems whose true dynamics are a physics engine (MuJoCo, pymunk), not a formula.

An engine system is a :class:`~kcpo_gym.envs.system.ControlSystem` whose

* :meth:`EngineSystem.dynamics` steps the engine from a set state, batched on numpy float64
  (torch tensors on the CPU without ``requires_grad`` are converted and the result returned as a
  tensor of the input's dtype; so are numpy float32 arrays);
* :meth:`EngineSystem.step_one` steps one system on Python floats (what ``env.step`` calls) and
  gives exactly what :meth:`dynamics` gives for that row;
* :meth:`EngineSystem.jacobians` linearises :meth:`dynamics` by the engine's own finite
  differences (torch autograd does not reach an engine: ``differentiable`` is False; the
  compiled :func:`kcpo_gym.control.box_ddp` calls :meth:`step_one` and these Jacobians back one
  row at a time, :func:`kcpo_gym.envs.compiled.engine_dynamics`).

The engine is imported lazily: ``import kcpo_gym`` works without it, and the first use of the
system (``gym.make``, ``dynamics``, ...) raises :class:`gymnasium.error.DependencyNotInstalled`
naming the pip extra that installs it. Subclasses implement ``_step_batch`` and
``_jacobians_batch`` on float64 numpy arrays ``[K, n]``, ``[K, m]`` of finite rows.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from kcpo_gym.envs.system import ControlSystem

__all__ = ["EngineSystem"]


def _version_tuple(version: str) -> tuple[int, ...]:
    """``"3.1.6"`` -> (3, 1, 6); stops at the first non-numeric part (``"7.4.0rc1"`` -> (7, 4))."""
    parts = []
    for p in version.split("."):
        if not p.isdigit():
            break
        parts.append(int(p))
    return tuple(parts)


@dataclass(frozen=True, eq=False)
class EngineSystem(ControlSystem, ABC):
    """A :class:`ControlSystem` stepped by a physics engine (see the module docstring).

    Attributes:
        engine: the engine's importable module (``"mujoco"``, ``"pymunk"``).
        engine_min_version: the lowest supported engine version (``"3.1.6"``).
        extra: the pip extra of kcpo-gym that installs it (``pip install "kcpo-gym[extra]"``).
        substeps: engine steps per env step (each of ``dt / substeps`` seconds).
    """

    engine: str = ""
    engine_min_version: str = "0.0"
    extra: str = ""
    substeps: int = 1

    differentiable = False

    # -- the engine, lazily --------------------------------------------------------------------
    def require_engine(self) -> ModuleType:
        """The engine module; :class:`gymnasium.error.DependencyNotInstalled` naming the extra
        when it is missing or too old."""
        hint = f'pip install "kcpo-gym[{self.extra}]"'
        try:
            module = importlib.import_module(self.engine)
        except ImportError as err:
            raise gym.error.DependencyNotInstalled(
                f"{self.env_id} needs the {self.engine} engine, which is not installed: "
                f"{hint}") from err
        try:
            version = importlib.metadata.version(self.engine)
        except importlib.metadata.PackageNotFoundError:
            version = str(getattr(module, "__version__", getattr(module, "version", "0")))
        have = _version_tuple(version)
        want = _version_tuple(self.engine_min_version)
        if have < want:
            raise gym.error.DependencyNotInstalled(
                f"{self.env_id} needs {self.engine}>={self.engine_min_version}, found "
                f"{version}: {hint}")
        return module

    def _scratch(self, key: str, build: Any) -> Any:
        """The engine's scratch object ``key`` (built by ``build()`` on first use). Scratch
        objects live on the instance but are not pickled (a copy rebuilds its own)."""
        store = self.__dict__.setdefault("_engine_scratch", {})
        obj = store.get(key)
        if obj is None:
            obj = store[key] = build()
        return obj

    def _drop_scratch(self, key: str) -> None:
        """Forget scratch object ``key`` (rebuilt on next use), e.g. after a NaN poisoned it."""
        self.__dict__.get("_engine_scratch", {}).pop(key, None)

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items()
                if k not in ("_engine_scratch", "_engine_lock")}

    @property
    def _lock(self) -> threading.Lock:
        """Guards the engine's scratch state (one call at a time per system)."""
        lock = self.__dict__.get("_engine_lock")
        if lock is None:
            lock = self.__dict__.setdefault("_engine_lock", threading.Lock())
        return lock

    # -- numpy / torch in, same kind out -------------------------------------------------------
    def _as_numpy(self, x: Any, u: Any) -> tuple[np.ndarray, np.ndarray, Any]:
        """x, u as contiguous float64 numpy, and how to return a result like the input."""
        self._check_xu(x, u)
        if isinstance(x, torch.Tensor):
            if x.requires_grad or u.requires_grad:
                raise TypeError(f"{self.env_id}: autograd does not reach the {self.engine} "
                                f"engine; pass tensors without requires_grad (the "
                                f"linearisation is system.jacobians)")
            if x.device.type != "cpu" or u.device.type != "cpu":
                raise TypeError(f"{self.env_id}: the {self.engine} engine takes CPU tensors, "
                                f"got {x.device} and {u.device}")
            like = (torch, torch.promote_types(x.dtype, u.dtype))
            x, u = x.detach().numpy(), u.detach().numpy()
        else:
            like = (np, np.result_type(x.dtype, u.dtype))
        return (np.ascontiguousarray(x, dtype=np.float64),
                np.ascontiguousarray(u, dtype=np.float64), like)

    @staticmethod
    def _like(a: np.ndarray, like: Any) -> Any:
        kind, dtype = like
        if kind is torch:
            return torch.from_numpy(np.ascontiguousarray(a)).to(dtype)
        return a.astype(dtype, copy=False)

    def dynamics(self, x: Any, u: Any) -> Any:
        """x' = f(x, u) by the engine. x: [..., n], u: [..., m] (numpy, or CPU torch without
        grad; same kind out, in the input's dtype; computed in float64). A row with a
        non-finite entry gives a NaN row."""
        xn, un, like = self._as_numpy(x, u)
        lead = xn.shape[:-1]
        xf = xn.reshape(-1, self.n_state)
        uf = un.reshape(-1, self.n_ctrl)
        out = np.full_like(xf, np.nan)
        ok = np.isfinite(xf).all(axis=1) & np.isfinite(uf).all(axis=1)
        if ok.any():
            with self._lock:
                out[ok] = self._step_batch(xf[ok], uf[ok])
        return self._like(out.reshape(*lead, self.n_state), like)

    def jacobians(self, x: Any, u: Any) -> tuple[Any, Any]:
        """``(A [B, n, n], B [B, n, m])``: the Jacobians of :meth:`dynamics` at ``x [B, n]``,
        ``u [B, m]`` by the engine's own finite differences (same kind as the input)."""
        xn, un, like = self._as_numpy(x, u)
        if xn.ndim != 2:
            raise ValueError(f"{self.env_id}: jacobians takes x [B, {self.n_state}], "
                             f"got {list(xn.shape)}")
        if not (np.isfinite(xn).all() and np.isfinite(un).all()):
            raise ValueError(f"{self.env_id}: jacobians needs finite x and u")
        with self._lock:
            A, B = self._jacobians_batch(xn, un)
        return self._like(A, like), self._like(B, like)

    def step_one(self, x: tuple[float, ...], u: Any) -> tuple[float, ...]:
        """One step on Python floats (what ``env.step`` calls): :meth:`dynamics` of one row.
        Subclasses may override it with a faster path that gives exactly the same result."""
        return tuple(self.dynamics(np.array([x], dtype=np.float64),
                                   np.array([u], dtype=np.float64))[0].tolist())

    # -- engine-specific -----------------------------------------------------------------------
    @abstractmethod
    def _step_batch(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One env step of K systems with finite x [K, n], u [K, m] (float64) -> [K, n]."""

    @abstractmethod
    def _jacobians_batch(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Finite-difference Jacobians at finite x [K, n], u [K, m] -> [K, n, n], [K, n, m]."""
