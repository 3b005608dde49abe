"""Dask on the client side: a local cluster or a remote scheduler's client, and `execute`, which keeps
one task per worker thread in flight and yields each Outcome as it finishes."""

from __future__ import annotations

import contextlib
import logging
import os
import uuid
from collections import deque

from .records import OTHER, WORKER_CRASH, BatchError, Outcome, Settings, _one_line
from .task import rig_task

ALLOWED_FAILURES = 1  # Dask retries a task whose worker died once; the second death fails it


#: dask settings of a local cluster (a remote scheduler keeps its own: see the README)
DASK_CONFIG = {
    "distributed.scheduler.allowed-failures": ALLOWED_FAILURES,
    # one task per worker thread at a time, so a dying worker takes only the task it was running
    "distributed.scheduler.worker-saturation": 1.0,
}


@contextlib.contextmanager
def local_cluster(n_workers: int | None = None, memory_limit="auto"):
    """A Client on a LocalCluster of `n_workers` (default: one per core) single-threaded worker
    processes, with the batch's Dask settings (allowed failures, one task per worker at a time)."""
    import dask
    from distributed import Client, LocalCluster

    n = n_workers or _cores()
    with dask.config.set(DASK_CONFIG):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               memory_limit=memory_limit, dashboard_address=None,
                               silence_logs=logging.CRITICAL)
        try:
            client = Client(cluster)
        except BaseException:
            cluster.close()
            raise
    try:
        yield client
    finally:
        client.close()
        cluster.close()


def _cores() -> int:
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


@contextlib.contextmanager
def remote_client(address: str, timeout_s: float = 10.0):
    """A Client on a running scheduler; BatchError when it cannot be reached or has no worker."""
    from distributed import Client

    try:
        client = Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise BatchError(f"cannot connect to the Dask scheduler at {address}: {_one_line(exc)}") from None
    try:
        try:
            client.wait_for_workers(1, timeout=timeout_s)
        except (OSError, TimeoutError) as exc:
            raise BatchError(f"no Dask worker joined the scheduler at {address} "
                             f"within {timeout_s:g} s") from exc
        yield client
    finally:
        client.close()


def _slots(client) -> int:
    """How many tasks to keep submitted: the cluster's worker threads (at least 1)."""
    try:
        return max(1, sum(client.nthreads().values()))
    except Exception:  # noqa: BLE001 - a scheduler that went away: keep one in flight
        return 1


def _outcome(future) -> Outcome:
    """The task's Outcome, or a failed one when Dask gave up on it."""
    from distributed import KilledWorker

    try:
        return future.result()
    except KilledWorker as exc:
        last = getattr(exc.last_worker, "address", None)
        return Outcome(status="failed", kind=WORKER_CRASH, worker=last,
                       error=f"the Dask worker died {exc.allowed_failures + 1} time(s) while rigging this "
                             f"mesh (last on {last})")
    except Exception as exc:  # noqa: BLE001 - anything else about this one task is recorded
        return Outcome(status="failed", kind=OTHER, error=f"{type(exc).__name__}: {_one_line(exc)}")


def execute(client, jobs, outdir: str, settings: Settings):
    """Run jobs on the cluster, keeping one task per worker thread in flight; yield (job, Outcome)
    as each finishes."""
    from distributed import as_completed

    pending = deque(jobs)
    running = as_completed()
    job_of: dict = {}
    tag = uuid.uuid4().hex[:8]

    def submit() -> None:
        job = pending.popleft()
        future = client.submit(rig_task, job, outdir, settings, key=f"diffrig-rig-{tag}-{job.name}",
                               pure=False, retries=0)
        job_of[future.key] = job
        running.add(future)

    for _ in range(min(len(pending), _slots(client))):
        submit()
    for future in running:
        job = job_of.pop(future.key)
        outcome = _outcome(future)
        future.release()
        yield job, outcome
        while pending and running.count() < _slots(client):
            submit()



@contextlib.contextmanager
def _cluster(client, scheduler, workers, memory_limit):
    """The client to run on: `client` itself, else one on `scheduler`, else one on a new local cluster."""
    if client is not None:
        yield client
    elif scheduler:
        with remote_client(scheduler) as c:
            yield c
    else:
        with local_cluster(workers, memory_limit if memory_limit is not None else "auto") as c:
            yield c


def parse_memory(value) -> int | None:
    """Bytes of a memory limit given as '2GB', '512 MiB', a number of bytes, or None / 'auto'."""
    if value is None or value == "auto":
        return None
    if isinstance(value, (int, float)):
        return int(value)
    from dask.utils import parse_bytes

    try:
        n = parse_bytes(str(value))
    except (ValueError, TypeError):
        raise BatchError(f"bad memory limit {value!r} (e.g. 2GB, 512MiB)") from None
    if n <= 0:
        raise BatchError(f"bad memory limit {value!r} (must be positive)")
    return n
