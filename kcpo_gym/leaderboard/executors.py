"""Executors: where the runs of a sweep execute. Each yields ``(spec, run, checkpoint)`` as runs
finish; the driver writes the files.

* ``local`` — one after another in this process;
* ``process`` — a pool of worker processes (``concurrent.futures``, spawned), one torch thread
  each; ``workers`` defaults to the machine's core count;
* ``ray`` — one Ray task per run (1 CPU each): ``ray.init(address)`` joins an existing cluster,
  or starts a local one when ``address`` is None (``workers`` CPUs; default all).

The same sweep gives the same metrics (timings aside) on each: every run seeds itself and uses
one torch thread (:func:`kcpo_gym.leaderboard.protocol.execute_run`). The BLAS/OpenMP thread
limits (:data:`THREAD_LIMITS`) are in the environment of every worker from its start. A run that
raises, or whose worker dies, comes back as a failed run (:func:`~.protocol.failed_run`); the
sweep goes on.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import socket
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

from kcpo_gym.leaderboard.protocol import RunSpec, execute_run, failed_run

__all__ = ["EXECUTORS", "THREAD_LIMITS", "execute", "probe_ray_address", "process_pool"]

EXECUTORS = ("local", "process", "ray")
#: The environment of every worker: one thread for each numeric library.
THREAD_LIMITS = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                  "NUMBA_NUM_THREADS")}
#: How long an unreachable Ray address may take to fail.
RAY_CONNECT_TIMEOUT_S = 10.0


def _init_worker() -> None:
    import torch

    os.environ.update(THREAD_LIMITS)
    torch.set_num_threads(1)


@contextlib.contextmanager
def process_pool(workers: int) -> Iterator[ProcessPoolExecutor]:
    """A spawned pool of ``workers`` processes whose environment holds :data:`THREAD_LIMITS`
    for the pool's whole life (the pool spawns its workers lazily, on the first submits, so
    the limits must still be set then); the driver's environment is restored afterwards."""
    saved = {k: os.environ.get(k) for k in THREAD_LIMITS}
    os.environ.update(THREAD_LIMITS)
    try:
        with ProcessPoolExecutor(max_workers=workers, initializer=_init_worker,
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            yield pool
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _local(specs: Sequence[RunSpec]) -> Iterator[tuple[RunSpec, dict, bytes]]:
    for spec in specs:
        run, checkpoint = execute_run(spec)
        yield spec, run, checkpoint


def _process(specs: Sequence[RunSpec], workers: int) -> Iterator[tuple[RunSpec, dict, bytes]]:
    with process_pool(workers) as pool:
        pending = {pool.submit(execute_run, spec): spec for spec in specs}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    spec = pending.pop(future)
                    try:
                        run, checkpoint = future.result()
                    except Exception as exc:  # noqa: BLE001 - a dead worker fails its run
                        run, checkpoint = failed_run(spec, exc), None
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
        else:
            probe_ray_address(address)
        ray.init(address=address, **kwargs)
        started = True
    task = ray.remote(num_cpus=1, runtime_env={"env_vars": THREAD_LIMITS})(execute_run)
    try:
        pending = {task.remote(spec): spec for spec in specs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                spec = pending.pop(ref)
                try:
                    run, checkpoint = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a lost task fails its run
                    run, checkpoint = failed_run(spec, exc), None
                yield spec, run, checkpoint
    finally:
        if started:
            ray.shutdown()


def probe_ray_address(address: str, timeout: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """Fail fast when a Ray address (``host:port`` or ``ray://host:port``; ``auto`` and
    ``local`` are Ray's own and not probed) does not answer: ``ConnectionError`` within
    ``timeout`` seconds, where ``ray.init`` would wait for minutes."""
    if address in ("auto", "local"):
        return
    target = address.split("://", 1)[-1]
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"address {address!r}: expected host:port (or ray://host:port)")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ConnectionError(f"Ray address {address} does not answer "
                              f"({exc.strerror or exc}); is the cluster running?") from None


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
