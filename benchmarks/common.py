"""Shared benchmark helpers: machine description, medians, result files."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    """The machine description of a result (from :func:`kcpo_gym.core.platform.platform_info`,
    the one record of it)."""
    from kcpo_gym.core.platform import platform_info

    info = platform_info()
    cpu = info["cpu_model"]
    if info.get("cpu_family"):
        cpu += (f" ({info.get('cpu_vendor')}, family {info['cpu_family']}, model "
                f"{info.get('cpu_model_number')}, stepping {info.get('cpu_stepping')})")
    return {"cpu": cpu, "cores": info["cpu_count"], "python": info["python"],
            "torch": info["versions"].get("torch"), "numpy": info["versions"].get("numpy"),
            "torch_threads": info["torch_threads"], "blas": info["blas"],
            "platform": info["system"]}


def median_time(fn: Callable[[], object], repeats: int = 7, number: int = 1,
                warmup: int = 1) -> float:
    """Median over ``repeats`` of the mean seconds per call over ``number`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t) / number)
    return statistics.median(times)


def write_results(name: str, payload: dict, markdown: str) -> Path:
    """Write ``results/<name>.json`` (with the machine description) and ``results/<name>.md``,
    each atomically (:mod:`kcpo_gym.core.files`)."""
    from kcpo_gym.core.files import write_json, write_text

    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = {"machine": machine(), "recorded": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                               time.gmtime()), **payload}
    write_json(RESULTS / f"{name}.json", payload)
    write_text(RESULTS / f"{name}.md", markdown)
    return RESULTS / f"{name}.json"
