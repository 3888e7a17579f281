"""Shared benchmark helpers: machine description, medians, result files."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numpy
    import torch

    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "torch": torch.__version__, "numpy": numpy.__version__,
            "torch_threads": torch.get_num_threads(), "platform": platform.platform()}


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
