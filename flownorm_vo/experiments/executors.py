"""Executors: run tasks in this process, a local process pool, or on a Dask cluster.

All three call the same :func:`~flownorm_vo.experiments.runner.execute_task`, which writes
its own row into the shared store, and yield ``(task, row)`` as runs complete (in
completion order). A task whose worker dies is yielded with a failed row so the client
records it and goes on.

Dask: pass the scheduler address (``tcp://host:8786``) or any object with a
``scheduler_address`` (a ``distributed.LocalCluster``). Workers must see the dataset and
output folders at the same paths (a shared file system) and have flownorm-vo installed.
"""

from __future__ import annotations

import logging
import multiprocessing
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

from flownorm_vo.errors import ConfigError
from flownorm_vo.experiments.grid import RunTask
from flownorm_vo.experiments.runner import execute_task, failed_row
from flownorm_vo.experiments.store import ResultStore

log = logging.getLogger(__name__)

TaskFn = Callable[[RunTask], dict[str, Any]]
Results = Iterator[tuple[RunTask, dict[str, Any]]]


def _record_crash(task: RunTask, message: str) -> dict[str, Any]:
    row = failed_row(task, message)
    from pathlib import Path

    ResultStore(Path(task.store_dir).parent).put(row)
    return row


def run_serial(tasks: Sequence[RunTask], fn: TaskFn = execute_task) -> Results:
    """Run every task in this process, in order."""
    for t in tasks:
        yield t, fn(t)


def run_process_pool(tasks: Sequence[RunTask], workers: int, fn: TaskFn = execute_task
                     ) -> Results:
    """Run tasks on ``workers`` spawned processes (spawn: no forked numba/thread state).

    At most ``workers`` tasks are in flight, so an interrupted client leaves little
    half-done work behind.
    """
    ctx = multiprocessing.get_context("spawn")
    pending = list(tasks)[::-1]
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        running: dict[Future[dict[str, Any]], RunTask] = {}
        while pending or running:
            while pending and len(running) < workers:
                t = pending.pop()
                running[pool.submit(fn, t)] = t
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                t = running.pop(fut)
                try:
                    row = fut.result()
                except KeyboardInterrupt:
                    raise
                except BaseException as exc:  # BrokenProcessPool (worker died), SystemExit
                    row = _record_crash(t, f"worker process died: {type(exc).__name__}: {exc}")
                yield t, row


def _dask_client(scheduler: Any) -> Any:
    try:
        from distributed import Client
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ConfigError("--scheduler needs dask.distributed "
                          "(pip install 'dask[distributed]')") from exc
    address = getattr(scheduler, "scheduler_address", scheduler)
    if not isinstance(address, str):
        raise ConfigError(f"scheduler must be an address like tcp://host:8786, got {scheduler!r}")
    try:
        return Client(address, timeout="30s", set_as_default=False)
    except OSError as exc:
        raise ConfigError(f"cannot reach the Dask scheduler at {address}: {exc}") from exc


def run_dask(tasks: Sequence[RunTask], scheduler: Any, fn: TaskFn = execute_task) -> Results:
    """Submit every task to a Dask distributed scheduler; yield rows as they complete.

    Each task gets a unique, readable key (``flownorm-<run_id>``) and ``pure=False``; a
    task that raises inside Dask (e.g. ``KilledWorker``) is yielded as a failed row.
    """
    from distributed import as_completed

    client = _dask_client(scheduler)
    try:
        with client.as_current():
            futures = {}
            for t in tasks:
                fut = client.submit(fn, t, key=f"flownorm-{t.run_id}-{t.run_hash}", pure=False,
                                    retries=0)
                futures[fut.key] = (fut, t)
            for fut in as_completed([f for f, _ in futures.values()]):
                t = futures[fut.key][1]
                try:
                    row = fut.result()
                except Exception as exc:
                    row = _record_crash(t, f"dask task failed: {type(exc).__name__}: {exc}")
                yield t, row
    finally:
        client.close()


def execute(tasks: Sequence[RunTask], scheduler: Any = None, workers: int | None = None,
            fn: TaskFn = execute_task) -> Results:
    """Pick the executor: Dask when ``scheduler`` is given, else a pool of ``workers``
    processes (1, the default, runs in this process)."""
    if not tasks:
        return iter(())
    if scheduler is not None:
        return run_dask(tasks, scheduler, fn)
    n = 1 if workers is None else int(workers)
    if n < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    if n == 1:
        return run_serial(tasks, fn)
    return run_process_pool(tasks, min(n, len(tasks)), fn)
