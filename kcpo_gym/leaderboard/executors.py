"""Executors: where the runs of a sweep execute. Each yields ``(spec, run, checkpoint)`` as runs
finish; the driver writes the files.

* ``local`` — one after another in this process;
* ``process`` — a pool of worker processes (``concurrent.futures``, spawned), one torch thread
  each; ``workers`` defaults to the machine's core count;
* ``ray`` — one Ray task per run (1 CPU each): ``ray.init(address)`` joins an existing cluster,
  or starts a local one when ``address`` is None (``workers`` CPUs; default all).

The same sweep gives the same metrics (timings aside) on each: every run seeds itself and uses
one torch thread (:func:`kcpo_gym.leaderboard.protocol.execute_run`).
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

from kcpo_gym.leaderboard.protocol import RunSpec, execute_run

__all__ = ["EXECUTORS", "execute"]

EXECUTORS = ("local", "process", "ray")
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                "NUMBA_NUM_THREADS")


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _local(specs: Sequence[RunSpec]) -> Iterator[tuple[RunSpec, dict, bytes]]:
    for spec in specs:
        run, checkpoint = execute_run(spec)
        yield spec, run, checkpoint


def _process(specs: Sequence[RunSpec], workers: int) -> Iterator[tuple[RunSpec, dict, bytes]]:
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})  # inherited by the spawned workers
    try:
        pool = ProcessPoolExecutor(max_workers=workers, initializer=_init_worker,
                                   mp_context=multiprocessing.get_context("spawn"))
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    with pool:
        pending = {pool.submit(execute_run, spec): spec for spec in specs}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    spec = pending.pop(future)
                    run, checkpoint = future.result()
                    yield spec, run, checkpoint
        except BaseException:
            for future in pending:
                future.cancel()
            raise


def _ray(specs: Sequence[RunSpec], workers: int | None, address: str | None
         ) -> Iterator[tuple[RunSpec, dict, bytes]]:
    try:
        import ray
    except ModuleNotFoundError:
        raise ValueError("the ray executor needs Ray: pip install 'kcpo-gym[ray]'") from None
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address is None:
            kwargs["num_cpus"] = workers or os.cpu_count()
        ray.init(address=address, **kwargs)
        started = True
    env = {k: "1" for k in _THREAD_VARS}
    task = ray.remote(num_cpus=1, runtime_env={"env_vars": env})(execute_run)
    try:
        pending = {task.remote(spec): spec for spec in specs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                spec = pending.pop(ref)
                run, checkpoint = ray.get(ref)
                yield spec, run, checkpoint
    finally:
        if started:
            ray.shutdown()


def execute(specs: Sequence[RunSpec], executor: str = "process", workers: int | None = None,
            address: str | None = None) -> Iterator[tuple[RunSpec, dict[str, Any], bytes]]:
    """Run ``specs`` on ``executor``; yields ``(spec, run, checkpoint bytes)`` as they finish."""
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if address is not None and executor != "ray":
        raise ValueError("address is only for the ray executor")
    if not specs:
        return iter(())
    if executor == "local":
        return _local(specs)
    if executor == "process":
        return _process(specs, min(workers or os.cpu_count() or 1, len(specs)))
    return _ray(specs, workers, address)
