"""The one record of what a result was computed with: package versions and the machine.

Results differ per CPU model (numpy's transcendental functions and BLAS kernels differ in the
last bits), so run files and checkpoints record both.
"""

from __future__ import annotations

import os
import platform as _platform
from functools import lru_cache
from typing import Any

__all__ = ["platform_info", "versions"]

_PACKAGES = ("kcpo_gym", "torch", "numpy", "gymnasium", "numba", "scipy")


def versions() -> dict[str, str]:
    """``{package: version}`` of kcpo-gym and the libraries its numbers depend on (installed
    ones only)."""
    from importlib import import_module

    out: dict[str, str] = {}
    for name in _PACKAGES:
        try:
            out[name] = str(import_module(name).__version__)
        except (ImportError, AttributeError):
            continue
    return out


@lru_cache(maxsize=1)
def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return _platform.processor() or _platform.machine()


def _blas() -> list[dict[str, Any]]:
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return []
    return [{k: lib.get(k) for k in ("internal_api", "version", "num_threads",
                                     "architecture") if lib.get(k) is not None}
            for lib in threadpool_info() if lib.get("user_api") == "blas"]


def platform_info() -> dict[str, Any]:
    """The machine a result was computed on: CPU model, core count, torch threads, BLAS
    libraries (threadpoolctl, where installed), OS and Python, and :func:`versions`."""
    import torch

    return {"cpu_model": _cpu_model(), "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "blas": _blas(),
            "system": f"{_platform.system()} {_platform.release()}",
            "python": _platform.python_version(), "versions": versions()}
