"""Dask for the long stages (dask.distributed, an optional package): the client (a local cluster or
a scheduler's address), the options' checks, shards and running tasks as they complete.

Used by the sharded stores (``rord.pipelines.stores.distributed``) and the orientation estimates
(``rord.pipelines.rotation.orient``); nothing here knows what a task computes.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
from collections.abc import Callable, Iterator
from typing import Any

from rord.errors import RordError


def default_workers() -> int:
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, n or 1)


def check_scheduler(scheduler: str | None, workers: int | None) -> None:
    """Fail on bad options before anything is started or written."""
    if workers is not None and workers < 1:
        raise RordError(f"--workers must be at least 1 (got {workers})")
    schemes = ("tcp://", "tls://", "ws://", "wss://", "inproc://")
    if scheduler not in (None, "local") and not scheduler.startswith(schemes):
        raise RordError(
            f"--scheduler must be 'local' or an address like tcp://host:8786: {scheduler}"
        )


@contextlib.contextmanager
def get_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A client for ``scheduler`` ('tcp://host:port'), or a local cluster ('local' / None)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise RordError(
            "--scheduler/--workers need dask: pip install 'distributed>=2024.1'"
        ) from None
    check_scheduler(scheduler, workers)
    if scheduler in (None, "local"):
        cluster = LocalCluster(
            n_workers=workers or default_workers(),
            threads_per_worker=1,  # one torch thread per process: no oversubscription
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        )
        try:
            with Client(cluster) as client:
                yield client
        finally:
            cluster.close()
        return
    try:
        client = Client(scheduler, timeout="20s")
    except (OSError, TimeoutError) as e:
        raise RordError(f"cannot reach Dask scheduler {scheduler}: {e}") from None
    with client:
        yield client


def worker_threads() -> int:
    try:
        from distributed import get_worker

        w = get_worker()
        return int(getattr(getattr(w, "state", w), "nthreads", 1) or 1)
    except (ImportError, ValueError):
        return 1


def shard_size(n_items: int, n_workers: int, cap: int) -> int:
    """About four shards per worker (load balance, small redo on a lost worker), at most ``cap``."""
    return max(1, min(cap, math.ceil(n_items / (4 * max(1, n_workers)))))


def run_tasks(
    client: Any,
    fn: Callable,
    tasks: list[dict],
    kind: str,
    on_done: Callable[[dict, Any], None] | None,
) -> list[dict]:
    from distributed import as_completed

    futures = [client.submit(fn, t, key=f"rord-{kind}-{t['part']}", pure=False) for t in tasks]
    results = []
    try:
        for fut in as_completed(futures):
            res = fut.result()  # a task's exception (e.g. RordError) is raised here
            results.append(res)
            if on_done is not None:
                on_done(res, client)
    except BaseException:
        client.cancel(futures)
        raise
    return results
