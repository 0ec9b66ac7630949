"""Where parallel work runs: a ``concurrent.futures.Executor``, local processes or a Dask cluster.

robustrack writes its parallel work as plain functions submitted to an
executor and never talks to worker processes itself:

* :func:`process_pool`: the standard library's ``ProcessPoolExecutor`` on
  this machine (``robustrack run --workers N``): worker processes started by
  ``forkserver`` (not ``fork``, which is unsafe once BLAS, JAX or the
  progress bar run threads), robustrack preloaded in the server so a worker
  starts in milliseconds;
* :func:`dask_executor`: a ``dask.distributed`` client's
  ``concurrent.futures``-compatible executor, on a ``LocalCluster`` by
  default or on a running cluster (``robustrack sweep``).

Both honour :mod:`robustrack.interrupt`: :func:`result` waits in short slices
with a checkpoint between them, and an interrupt (or an error) raises the
pool's shared stop flag, which the workers' own checkpoints see within one
simulation step, so their tasks end and the pool shuts down cleanly.

Worker processes ignore SIGINT (a Ctrl-C in a terminal reaches the whole
process group, and the parent decides what stops) and exit when the
robustrack process that started them is gone, also after a SIGKILL.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import os
import select
import signal
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor, wait
from typing import Any

from robustrack import interrupt

__all__ = ["DaskRun", "dask_executor", "jobqueue_cluster", "process_pool", "result", "watch_stop_event", "worker_init"]

POLL_S = 0.05


def worker_init(stop: Any, parent: int) -> None:
    """Initialiser of a local worker process: SIGINT ignored, stop with the parent, die when it is gone.

    The parent (``parent``, a pid) handles SIGINT: a Ctrl-C in a terminal
    reaches the whole process group. The worker's own parent is the
    forkserver, which the workers themselves keep alive, so they watch the
    robustrack process: when it dies (even by SIGKILL), they exit.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    interrupt.follow(stop)
    threading.Thread(target=_exit_with, args=(parent,), name="robustrack-parent-watch", daemon=True).start()


def _exit_with(pid: int) -> None:
    try:
        fd = os.pidfd_open(pid)  # readable when the process ends, reaped or not (Linux 5.3+)
    except (AttributeError, OSError):
        fd = None
    if fd is not None:
        select.select([fd], [], [])
        os._exit(1)
    while True:  # elsewhere: poll
        time.sleep(0.5)
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            os._exit(1)
        except PermissionError:
            pass


@contextlib.contextmanager
def process_pool(workers: int) -> Iterator[ProcessPoolExecutor]:
    """A ``ProcessPoolExecutor`` of ``workers`` processes that stops with this process's interrupts.

    The workers are never killed: a process killed while it writes a result
    leaves the pool's result pipe half-written, and ``shutdown`` then waits
    forever (CPython's ProcessPoolExecutor). Instead a shared event tells
    them to stop: their next checkpoint (within one simulation step) ends the
    task, and the pool shuts down cleanly.
    """
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["robustrack.simulate"])
    stop = ctx.Event()
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=worker_init, initargs=(stop, os.getpid())
    )
    _pools.append(stop)
    # A hard exit only raises the flag (never blocks): the workers end their task, then see their server go.
    with interrupt.on_hard_exit(stop.set):
        try:
            yield pool
        except BaseException:
            stop.set()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        finally:
            _pools.remove(stop)
        pool.shutdown(wait=True)


#: Stop flags of the pools open in this process (set by :func:`result` when a signal arrives).
_pools: list[Any] = []


def result(future: Future[Any]) -> Any:
    """``future.result()``, waiting in short slices so that an interrupt is seen within :data:`POLL_S`."""
    while True:
        done, _ = wait([future], timeout=POLL_S)
        if interrupt.requested() is not None:
            for stop in _pools:
                stop.set()
        interrupt.checkpoint()
        if done:
            return future.result()


def submit(executor: Executor, fn: Any, *args: Any) -> Future[Any]:
    """``executor.submit(fn, *args)`` after a checkpoint."""
    interrupt.checkpoint()
    return executor.submit(fn, *args)


#: How often Dask reschedules a task whose worker died before it gives up (distributed.scheduler.allowed-failures).
ALLOWED_FAILURES = 3
#: Dask settings of robustrack's clusters (local ones pass them to their workers). A task holds the GIL between
#: numpy's calls, so the worker's sampling profiler (every 10 ms) and system monitor cost it time: off.
WORKER_CONFIG = {
    "distributed.scheduler.allowed-failures": ALLOWED_FAILURES,
    # One task per worker thread, none queued behind it: when a task kills its worker, Dask counts every task
    # the worker held as suspicious, so with the default 1.1 (two tasks on a one-thread worker) an innocent
    # task queued behind a killer is recorded as failed too.
    "distributed.scheduler.worker-saturation": 1.0,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.system-monitor.interval": "2s",
    # Not Dask's MALLOC_TRIM_THRESHOLD_: any value set turns off glibc's adaptive mmap threshold, so every
    # array above 128 KiB (the loop makes thousands a step) is mmapped and unmapped again. Measured: a task
    # ran 2.1 times slower, half its time in the kernel (scripts/bench_sweep.py, docs/sweeps.md).
    "distributed.nanny.pre-spawn-environ": {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1},
}


def jobqueue_cluster(kind: str, **kwargs: Any) -> Any:
    """A dask-jobqueue cluster (``slurm`` or ``pbs``) configured from Dask's config (``jobqueue.yaml``).

    Nothing is submitted until it is scaled; ``cluster.job_script()`` shows the batch script it would submit.
    """
    try:
        import dask_jobqueue
    except ImportError:  # pragma: no cover - a core dependency
        raise RuntimeError("--cluster needs dask-jobqueue: pip install dask-jobqueue") from None
    cls = {"slurm": dask_jobqueue.SLURMCluster, "pbs": dask_jobqueue.PBSCluster}[kind]
    return cls(**kwargs)


@dataclasses.dataclass
class DaskRun:
    """What :func:`dask_executor` yields: the executor, where it runs, its threads, and its stop event's name.

    Tasks given ``stop_event`` (robustrack.sweep.run_task) watch that ``distributed.Event``: when this process
    is interrupted, it sets the event and the workers' running tasks stop at their next step, so the cluster
    shuts down at once instead of waiting for them.
    """

    executor: Executor
    where: str
    workers: int
    stop_event: str


@contextlib.contextmanager
def dask_executor(
    scheduler: str | None = None,
    cluster: str | None = None,
    workers: int | None = None,
    dashboard: bool = False,
    env: dict[str, str] | None = None,
) -> Iterator[DaskRun]:
    """A ``concurrent.futures`` executor on a Dask cluster (:class:`DaskRun`).

    * ``scheduler`` (or ``DASK_SCHEDULER_ADDRESS``): a running cluster's address;
    * ``cluster`` 'slurm' or 'pbs': a dask-jobqueue cluster from ``jobqueue.yaml``, ``workers`` jobs;
    * otherwise a ``LocalCluster`` on this machine: ``workers`` single-threaded processes (default one per
      core), bound to 127.0.0.1, no dashboard unless ``dashboard``, Dask's own log lines hidden.

    ``env``: environment of the local workers (the JAX backend gets one XLA device per worker).
    """
    import logging
    import uuid

    import dask
    from dask.distributed import Client, Event, LocalCluster

    address = scheduler or dask.config.get("scheduler-address", None)
    owned = None
    with dask.config.set(WORKER_CONFIG):
        if address:
            client = Client(address, timeout="20s")
            where = f"the Dask scheduler at {address}"
        elif cluster is not None:
            owned = jobqueue_cluster(cluster)
            owned.scale(jobs=workers or 1)
            client = Client(owned)
            where = f"{cluster} jobs ({workers or 1}) through dask-jobqueue"
        else:
            n = workers or os.cpu_count() or 1
            # Another cluster on this machine holds Dask's default HTTP port: the scheduler takes a free one,
            # and its warning ("Port 8787 is already in use") is no news to the user.
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="Port .* is already in use", category=UserWarning)
                owned = LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address="127.0.0.1:8787" if dashboard else None,
                    env=env or {},
                    silence_logs=logging.CRITICAL,  # task errors are reported by robustrack (point_message)
                )
            client = Client(owned)
            where = f"a local Dask cluster of {n} worker process{'es' * (n > 1)}" + (
                f", dashboard {client.dashboard_link}" if dashboard else ""
            )
        name = f"robustrack-stop-{uuid.uuid4().hex}"
        stop = Event(name, client=client)
        try:
            yield DaskRun(client.get_executor(pure=False), where, max(1, sum(client.nthreads().values())), name)
        except BaseException:
            with contextlib.suppress(Exception):
                stop.set()
            raise
        finally:
            with contextlib.suppress(Exception):
                client.close(timeout=5)
            if owned is not None:
                with contextlib.suppress(Exception):
                    owned.close(timeout=5)


def watch_stop_event(name: str | None) -> Callable[[], None]:
    """In a Dask worker's task: stop this task (robustrack.interrupt) when the client sets event ``name``.

    Returns the function that ends the watch (call it when the task ends). Outside a Dask worker, or
    without a name, nothing is watched.
    """
    if name is None:
        return lambda: None
    try:
        from distributed import Event, get_client, get_worker

        get_worker()
        # The client bound here, in the task's thread: an Event used from another thread needs it given.
        event = Event(name, client=get_client())
    except (ImportError, ValueError):
        return lambda: None
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            with contextlib.suppress(Exception):
                if event.wait(timeout=0.5):
                    interrupt.stop_here(signal.SIGINT)
                    return

    threading.Thread(target=watch, name="robustrack-stop-watch", daemon=True).start()
    return done.set
