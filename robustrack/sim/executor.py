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

Both honour :mod:`robustrack.core.interrupt`: :func:`result` waits in short slices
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
import logging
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

from robustrack.core import interrupt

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
    ctx.set_forkserver_preload(["robustrack.sim.simulate"])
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
    # A batch job's worker gone this long is forgotten and its job replaced (_replacing_lost_jobs): 15 s by default.
    "distributed.deploy.lost-worker-timeout": "5s",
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


class EngineError(Exception):
    """A cluster that cannot be reached or started: one line naming the address or command and what to do.

    ``code``: the command's exit code, 2 when found before any work (robustrack.cli.app's convention).
    """

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


#: How long connecting to a ``--scheduler`` may take before the command gives up [s] (a refused connection
#: fails at once; this bounds an address that never answers).
CONNECT_TIMEOUT_S = 10.0
#: How long a batch system may take to start the first Dask worker job before the command gives up [s]
#: (``robustrack sweep --worker-timeout``).
WORKER_TIMEOUT_S = 300.0
#: How often lost worker jobs (cancelled, past their walltime) are replaced by new ones [s].
REPLACE_INTERVAL_S = 2.0
#: The batch system's submit command, per ``--cluster``.
SUBMIT_COMMAND = {"slurm": "sbatch", "pbs": "qsub"}
BATCH_NAME = {"slurm": "Slurm", "pbs": "PBS"}
#: Where robustrack's jobqueue clusters listen unless Dask's config says otherwise: nothing is exposed to the
#: network (a Dask scheduler runs whatever it is sent). A batch system whose jobs run on other nodes needs
#: ``interface`` (or ``scheduler-options: {host: ...}``) in jobqueue.yaml (docs/sweeps.md).
LOOPBACK = "127.0.0.1"
#: robustrack's values for the keys of Dask's ``jobqueue.<kind>`` config that dask-jobqueue leaves unset:
#: one single-threaded worker process per job (robustrack's tasks hold the GIL), 2 GiB, and single-threaded
#: BLAS in the job as on local workers. Every key set in Dask's config wins.
JOBQUEUE_DEFAULTS: dict[str, Any] = {
    "cores": 1,
    "processes": 1,
    "memory": "2GiB",
    "job-script-prologue": ["export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1"],
}


def import_jobqueue() -> Any:
    """Import ``dask_jobqueue`` in the main thread, keeping this process's SIGINT handler; return the module.

    Its Slurm runner module calls ``signal.signal(SIGINT, ...)`` when imported, which raises ``ValueError``
    in any other thread (the command's work runs in one: robustrack.core.interrupt.run_interruptible) and, in the
    main thread, would replace the handler that lets robustrack stop cleanly on Ctrl-C. So the command
    imports it up front, before the work thread starts, and the handler in place before is put back.
    """
    import sys

    if "dask_jobqueue" in sys.modules:
        return sys.modules["dask_jobqueue"]
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("import_jobqueue: dask_jobqueue must be imported in the main thread first")
    previous = signal.getsignal(signal.SIGINT)
    try:
        import dask_jobqueue
    except ImportError:  # pragma: no cover - a core dependency
        raise EngineError("--cluster needs dask-jobqueue: pip install dask-jobqueue") from None
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    return dask_jobqueue


def check_cluster(kind: str) -> None:
    """Raise :class:`EngineError` when ``kind``'s submit command (sbatch, qsub) is not on PATH."""
    import shutil

    command = SUBMIT_COMMAND[kind]
    if shutil.which(command) is None:
        raise EngineError(
            f"--cluster {kind}: '{command}' is not on PATH; run robustrack where {BATCH_NAME[kind]}'s commands are "
            f"(a login node), add their folder to PATH, or drop --cluster to run on this machine"
        )


def jobqueue_options(kind: str, dashboard: bool = False) -> dict[str, Any]:
    """The keyword arguments robustrack gives a dask-jobqueue cluster: its defaults where Dask's config has none.

    :data:`JOBQUEUE_DEFAULTS`; the scheduler on :data:`LOOPBACK` with its HTTP server (the dashboard) on a
    free port there, or 8787 with ``dashboard``, unless ``interface`` or ``scheduler-options`` say where;
    and the workers (their nanny, worker and HTTP server) on the same loopback address when the scheduler is
    there. The job's Python is
    dask-jobqueue's default, the interpreter running robustrack (``sys.executable``), unless ``python`` is set.
    """
    import dask

    def get(key: str) -> Any:
        return dask.config.get(f"jobqueue.{kind}.{key}", None)

    options = {key.replace("-", "_"): v for key, v in JOBQUEUE_DEFAULTS.items() if get(key) in (None, [])}
    scheduler = dict(get("scheduler-options") or {})
    if get("interface") is None and "interface" not in scheduler:
        scheduler.setdefault("host", LOOPBACK)
    host = scheduler.get("host")
    if host is not None:
        scheduler.setdefault("dashboard_address", f"{host}:{8787 if dashboard else 0}")
    options["scheduler_options"] = scheduler
    if host == LOOPBACK and get("interface") is None and not get("worker-extra-args"):
        # --host alone leaves the worker's HTTP server on every address (dask worker's --dashboard-address :0).
        options["worker_extra_args"] = ["--host", LOOPBACK, "--dashboard-address", f"{LOOPBACK}:0"]
    return options


def jobqueue_cluster(kind: str, dashboard: bool = False, **kwargs: Any) -> Any:
    """A dask-jobqueue cluster (``slurm`` or ``pbs``) configured from Dask's config (``jobqueue.yaml``).

    robustrack's defaults fill what the config leaves unset (:func:`jobqueue_options`); ``kwargs`` win over
    both. Nothing is submitted until it is scaled; ``cluster.job_script()`` shows the batch script it would
    submit. Call :func:`import_jobqueue` in the main thread first when this runs in another.
    """
    dask_jobqueue = import_jobqueue()
    cls = {"slurm": dask_jobqueue.SLURMCluster, "pbs": dask_jobqueue.PBSCluster}[kind]
    # The scheduler runs in this process: its log lines hidden as a local cluster's (robustrack reports errors).
    quiet = {"silence_logs": logging.CRITICAL}
    return cls(**{**quiet, **jobqueue_options(kind, dashboard), **kwargs})


def _test_job(kind: str, script: str) -> None:
    """Slurm: ``sbatch --test-only`` the worker's job script, so that a job Slurm refuses (no such partition,
    more memory or cores than a node has) is one line now, not a job that never starts."""
    import subprocess

    if kind != "slurm":  # qsub has no dry run
        return
    try:
        res = subprocess.run(["sbatch", "--test-only"], input=script, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise EngineError(f"--cluster slurm: 'sbatch --test-only' failed ({exc}); is Slurm running (sinfo)?") from None
    if res.returncode != 0:
        lines = [line.strip() for line in res.stderr.splitlines() if line.strip()] or [f"exit {res.returncode}"]
        raise EngineError(
            f"--cluster slurm: Slurm refuses robustrack's worker job ({lines[-1]}); set jobqueue.slurm's queue, "
            "cores, memory or walltime in Dask's config (docs/sweeps.md)"
        )


def connect(address: str, timeout_s: float | None = None) -> Any:
    """A ``distributed.Client`` of the running scheduler at ``address``, or :class:`EngineError` in one line.

    A TCP address is tried with a plain socket first: a refused connection (nothing listens) fails at once,
    an address that never answers within ``timeout_s`` (default :data:`CONNECT_TIMEOUT_S`).
    """
    import asyncio
    import socket

    from distributed import Client
    from distributed.comm.addressing import parse_address, parse_host_port

    timeout_s = CONNECT_TIMEOUT_S if timeout_s is None else timeout_s
    advice = "start one (dask scheduler --host 127.0.0.1) or give the address it prints"
    try:
        scheme, location = parse_address(address)
        host, port = parse_host_port(location, default_port=8786) if scheme in ("tcp", "tls") else (None, 0)
    except (ValueError, TypeError):
        raise EngineError(
            f"--scheduler: '{address}' is not a Dask scheduler address, e.g. tcp://127.0.0.1:8786"
        ) from None
    if host is not None:
        try:
            socket.create_connection((host, port), timeout=timeout_s).close()
        except socket.gaierror:
            raise EngineError(f"--scheduler {address}: unknown host '{host}'; {advice}") from None
        except ConnectionRefusedError:
            raise EngineError(f"--scheduler {address}: connection refused, no Dask scheduler there; {advice}") from None
        except OSError as exc:
            why = "no answer" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
            raise EngineError(
                f"--scheduler {address}: cannot connect ({why} within {timeout_s:g} s); {advice}"
            ) from None
    try:
        # Dask's own handshake first, bounded: Client() waits forever for a listener that never answers.
        asyncio.run(asyncio.wait_for(_handshake(address, timeout_s), timeout_s))
        return Client(address, timeout=f"{timeout_s}s")
    except Exception as exc:  # whatever answers there is no scheduler (met here: a "frame" of 3 EiB)
        if isinstance(exc, TimeoutError):
            why = f"no Dask handshake within {timeout_s:g} s"
        elif isinstance(exc, OSError):
            why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        else:
            why = f"it answers, but not as a Dask scheduler: {type(exc).__name__}"
        raise EngineError(f"--scheduler {address}: no Dask scheduler ({why}); {advice}") from None


async def _handshake(address: str, timeout_s: float) -> None:
    """Connect to ``address`` as Dask does (its handshake included), then hang up."""
    from distributed.comm import connect as dask_connect

    comm = await dask_connect(address, timeout=timeout_s)
    await comm.close()


def _job_states(kind: str, cluster: Any) -> str:
    """The cluster's jobs as ``job 12 PENDING (PartitionDown)`` (Slurm's squeue), or their ids."""
    import subprocess

    ids = [str(j.job_id) for j in cluster.workers.values() if getattr(j, "job_id", None)]
    if not ids:
        return f"no job was submitted: {SUBMIT_COMMAND[kind]} failed"
    if kind == "slurm":
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            out = subprocess.run(
                ["squeue", "-h", "-j", ",".join(ids), "-o", "%i %T %r"], capture_output=True, text=True, timeout=30
            ).stdout.split("\n")
            rows = [r.split() for r in out if len(r.split()) == 3]
            if rows:
                return ", ".join(f"job {i} {state} ({reason})" for i, state, reason in rows)
    return "jobs " + ", ".join(ids)


def _wait_for_worker(kind: str, cluster: Any, client: Any, timeout_s: float) -> None:
    """Wait until the cluster's first worker joins; :class:`EngineError` after ``timeout_s``; interruptible."""
    deadline = time.monotonic() + timeout_s
    while True:
        interrupt.checkpoint()
        with contextlib.suppress(TimeoutError):
            client.wait_for_workers(1, timeout=0.5)
            return
        if time.monotonic() > deadline:
            raise EngineError(
                f"--cluster {kind}: no job started a Dask worker within {timeout_s:g} s "
                f"({_job_states(kind, cluster)}); check the queue ({'squeue' if kind == 'slurm' else 'qstat'}) and "
                f"jobqueue.{kind}.queue in Dask's config, or wait longer with --worker-timeout"
            )


@contextlib.contextmanager
def _replacing_lost_jobs(cluster: Any, jobs: int) -> Iterator[None]:
    """Keep ``jobs`` worker jobs: one cancelled or past its walltime is replaced by a new one.

    dask-jobqueue forgets a lost job's worker (after ``distributed.deploy.lost-worker-timeout``, 5 s in
    :data:`WORKER_CONFIG`) but submits
    no new job until the cluster is scaled again, so this scales it to ``jobs`` every
    :data:`REPLACE_INTERVAL_S`.
    """
    done = threading.Event()

    def keep() -> None:
        while not done.wait(REPLACE_INTERVAL_S):
            with contextlib.suppress(Exception):
                cluster.scale(jobs=jobs)

    thread = threading.Thread(target=keep, name="robustrack-jobs", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        # A scale() under way ends before the cluster closes; the wait is bounded so an interrupt is not held up.
        thread.join(timeout=REPLACE_INTERVAL_S)


@dataclasses.dataclass
class DaskRun:
    """What :func:`dask_executor` yields: the executor, where it runs, its threads, and its stop event's name.

    Tasks given ``stop_event`` (robustrack.studies.sweep.run_task) watch that ``distributed.Event``: when this process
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
    worker_timeout_s: float = WORKER_TIMEOUT_S,
    say: Callable[[str], None] | None = None,
) -> Iterator[DaskRun]:
    """A ``concurrent.futures`` executor on a Dask cluster (:class:`DaskRun`).

    * ``scheduler`` (or ``DASK_SCHEDULER_ADDRESS``): a running cluster's address (:func:`connect`);
    * ``cluster`` 'slurm' or 'pbs': a dask-jobqueue cluster from ``jobqueue.yaml`` (:func:`jobqueue_cluster`),
      ``workers`` jobs, kept at that number (:func:`_replacing_lost_jobs`); yields once the first worker
      has joined, :class:`EngineError` if none has within ``worker_timeout_s``;
    * otherwise a ``LocalCluster`` on this machine: ``workers`` single-threaded processes (default one per
      core), bound to 127.0.0.1, no dashboard unless ``dashboard``, Dask's own log lines hidden.

    ``env``: environment of the local workers (the JAX backend gets one XLA device per worker). ``say``
    prints a progress line (waiting for the batch system). A scheduler that cannot be reached, a missing
    ``sbatch``/``qsub``, a job the batch system refuses or never starts: :class:`EngineError`.
    """
    import uuid

    import dask
    from dask.distributed import Event

    address = scheduler or dask.config.get("scheduler-address", None)
    with dask.config.set(WORKER_CONFIG), contextlib.ExitStack() as stack:
        if address:
            client = connect(address)
            stack.callback(_close, client)
            where = f"the Dask scheduler at {address}"
        elif cluster is not None:
            client = _jobqueue_client(stack, cluster, workers or 1, dashboard, worker_timeout_s, say)
            where = f"{cluster} jobs ({workers or 1}) through dask-jobqueue"
        else:
            client, where = _local_client(stack, workers or os.cpu_count() or 1, dashboard, env or {})
        name = f"robustrack-stop-{uuid.uuid4().hex}"
        stop = Event(name, client=client)
        try:
            yield DaskRun(client.get_executor(pure=False), where, max(1, sum(client.nthreads().values())), name)
        except BaseException:
            with contextlib.suppress(Exception):
                stop.set()
            raise


def _local_client(stack: contextlib.ExitStack[Any], n: int, dashboard: bool, env: dict[str, str]) -> tuple[Any, str]:
    """A client of a new LocalCluster of ``n`` single-threaded worker processes on 127.0.0.1, and where it runs.

    The cluster and the client are closed by ``stack``.
    """
    from dask.distributed import Client, LocalCluster

    # Dask's scheduler serves HTTP whatever dashboard_address says (None means its default, 8787): without
    # --dashboard on a free port, so that two runs on one machine do not contend for 8787. With it, another
    # cluster may hold 8787: the scheduler takes a free one, and Dask's warning is no news to the user.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Port .* is already in use", category=UserWarning)
        owned = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=f"127.0.0.1:{8787 if dashboard else 0}",
            env=env,
            silence_logs=logging.CRITICAL,  # task errors are reported by robustrack (point_message)
        )
    stack.callback(_close, owned)
    client = Client(owned)
    stack.callback(_close, client)
    where = f"a local Dask cluster of {n} worker process{'es' * (n > 1)}" + (
        f", dashboard {client.dashboard_link}" if dashboard else ""
    )
    return client, where


def _jobqueue_client(
    stack: contextlib.ExitStack[Any],
    kind: str,
    jobs: int,
    dashboard: bool,
    worker_timeout_s: float,
    say: Callable[[str], None] | None,
) -> Any:
    """A client of a new dask-jobqueue cluster of ``jobs`` worker jobs, once the first has joined.

    The cluster, the client and the job keeper are closed by ``stack``.
    """
    from dask.distributed import Client

    check_cluster(kind)
    cluster = jobqueue_cluster(kind, dashboard)
    stack.callback(_close, cluster)
    _test_job(kind, cluster.job_script())
    cluster.scale(jobs=jobs)
    client = Client(cluster)
    stack.callback(_close, client)
    if say is not None:
        jobs_text = f"{jobs} Dask worker job{'s' * (jobs > 1)}"
        say(f"waiting for {BATCH_NAME[kind]} to start {jobs_text} (at most {worker_timeout_s:g} s)")
    _wait_for_worker(kind, cluster, client, worker_timeout_s)
    stack.enter_context(_replacing_lost_jobs(cluster, jobs))
    return client


def _close(closable: Any) -> None:
    """Close a client or cluster on the way out, whatever state it is in."""
    with contextlib.suppress(Exception):
        closable.close(timeout=5)


def watch_stop_event(name: str | None) -> Callable[[], None]:
    """In a Dask worker's task: stop this task (robustrack.core.interrupt) when the client sets event ``name``.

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
