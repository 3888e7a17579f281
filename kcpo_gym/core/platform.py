"""The one record of what a result was computed with: package versions and the machine.

Results differ per CPU (which kernels torch, numpy and the BLAS dispatch to decides the last
float32 bits, and training is chaotic in them), so run files and checkpoints record the CPU's
vendor, family, model and stepping, the flags that decide kernels, torch's CPU capability and
the BLAS libraries. :func:`platform_difference` compares two records on the fields that decide
floating point (:data:`FLOAT_FIELDS`), for the one-line warning of a resumed or reused run.
"""

from __future__ import annotations

import os
import platform as _platform
import re
from functools import lru_cache
from typing import Any

__all__ = ["FLOAT_FIELDS", "PlatformWarning", "platform_difference", "platform_info", "versions"]

_PACKAGES = ("kcpo_gym", "torch", "numpy", "gymnasium", "numba", "scipy")
#: the packages whose version decides a result's floating point (``versions`` in the record)
_FLOAT_PACKAGES = ("torch", "numpy", "numba", "scipy")
#: the /proc/cpuinfo flags that decide which kernels run (SIMD width, FMA contraction)
#: (arm: ``Features``' SIMD extensions)
_KERNEL_FLAGS = re.compile(r"^(sse4_1|sse4_2|avx|avx2|fma|fma4|f16c|avx_vnni|avx512.*|amx.*|"
                           r"asimd.*|sve\d*|sme\d*)$")
#: The platform fields on which two results can differ in floating point: the CPU (vendor,
#: family, model, stepping, kernel flags), the ISA torch dispatches to, the BLAS and the
#: numerical packages' versions. The thread count is not one: the protocol sets it.
FLOAT_FIELDS: tuple[str, ...] = ("cpu_vendor", "cpu_family", "cpu_model_number", "cpu_stepping",
                                 "cpu_flags", "torch_cpu_capability", "blas", "versions")


class PlatformWarning(UserWarning):
    """A stored result was computed on another platform (:func:`platform_difference`)."""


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


def _parse_cpuinfo(text: str) -> dict[str, Any]:
    """The first processor's vendor, family, model, stepping, model name and kernel flags in
    ``/proc/cpuinfo`` text (x86: ``vendor_id``, ``cpu family``, ``model``, ``stepping``,
    ``flags``; arm: ``CPU implementer``, ``CPU architecture``, ``CPU part``, ``CPU variant``,
    ``Features``)."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break  # the first processor is enough: they are all alike
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip().lower(), value.strip())

    def first(*keys: str) -> str | None:
        return next((fields[k] for k in keys if fields.get(k)), None)

    flags = (first("flags", "features") or "").split()
    return {"cpu_model": first("model name"),
            "cpu_vendor": first("vendor_id", "cpu implementer"),
            "cpu_family": first("cpu family", "cpu architecture"),
            "cpu_model_number": first("model", "cpu part"),
            "cpu_stepping": first("stepping", "cpu variant"),
            "cpu_flags": sorted(f for f in flags if _KERNEL_FLAGS.match(f))}


@lru_cache(maxsize=1)
def _cpu() -> dict[str, Any]:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            cpu = _parse_cpuinfo(fh.read())
    except OSError:
        cpu = _parse_cpuinfo("")
    if not cpu["cpu_model"]:
        cpu["cpu_model"] = _platform.processor() or _platform.machine()
    return cpu


def _torch_blas(config: str) -> dict[str, Any]:
    """torch's BLAS from ``torch.__config__.show()``: ``BLAS_INFO`` and its library's line
    (torch links MKL statically, so threadpoolctl never sees it)."""
    blas = re.search(r"BLAS_INFO=([^,\s]+)", config)
    out: dict[str, Any] = {"user": "torch", "name": blas.group(1) if blas else None}
    line = next((ln.strip(" -") for ln in config.splitlines()
                 if re.search(r"Math Kernel Library|OpenBLAS|BLIS|Accelerate", ln)), None)
    if line:
        out["version"] = line
    return out


@lru_cache(maxsize=1)
def _blas() -> tuple[dict[str, Any], ...]:
    """The BLAS libraries: torch's (its build config), numpy's (its build config) and, where
    threadpoolctl is installed, every BLAS loaded in this process with the kernel architecture
    it dispatched to. Thread counts are left out (the protocol sets them)."""
    import numpy as np
    import torch

    out = [_torch_blas(torch.__config__.show())]
    try:
        numpy_blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        out.append({"user": "numpy", "name": numpy_blas.get("name"),
                    "version": numpy_blas.get("version")})
    except (KeyError, TypeError, ValueError):
        pass
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return tuple(out)
    out += [{"user": "threadpoolctl", **{k: lib.get(k) for k in (
        "internal_api", "version", "architecture") if lib.get(k) is not None}}
            for lib in threadpool_info() if lib.get("user_api") == "blas"]
    return tuple(out)


def platform_info() -> dict[str, Any]:
    """The machine a result was computed on: the CPU (model name, vendor, family, model number,
    stepping, the flags that decide kernels), core count, torch threads and CPU capability
    (``torch.backends.cpu.get_cpu_capability()``), BLAS libraries, OS and Python, and
    :func:`versions`."""
    import torch

    cpu = _cpu()
    return {**cpu, "cpu_flags": list(cpu["cpu_flags"]), "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "blas": [dict(b) for b in _blas()],
            "system": f"{_platform.system()} {_platform.release()}",
            "python": _platform.python_version(), "versions": versions()}


def platform_difference(stored: Any, current: dict[str, Any] | None = None) -> str | None:
    """The first field of :data:`FLOAT_FIELDS` where the ``stored`` platform record differs
    from ``current`` (default this machine's :func:`platform_info`), as ``"<field>: X here, Y
    stored"`` (``"<field>: not recorded"`` when the record lacks it); None if they agree on
    every field that decides floating point."""
    current = platform_info() if current is None else current
    stored = stored if isinstance(stored, dict) else {}
    for key in FLOAT_FIELDS:
        if key not in stored:
            return f"{key}: not recorded"
        have, want = stored[key], current.get(key)
        if key == "versions":
            have = {k: v for k, v in (have or {}).items() if k in _FLOAT_PACKAGES}
            want = {k: v for k, v in (want or {}).items() if k in _FLOAT_PACKAGES}
        if have != want:
            return f"{key}: {want!r} here, {have!r} stored"
    return None
