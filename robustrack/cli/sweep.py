"""``robustrack sweep``: a sweep file's points into a resumable Zarr store."""

from __future__ import annotations

import contextlib
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from robustrack.cli.common import emit, err_console, fail, progress_bar, show
from robustrack.cli.study import guarded_long, prepare_cluster, say
from robustrack.config.scenario import ScenarioError
from robustrack.core import interrupt
from robustrack.io import outnames
from robustrack.sim.eta import ScheduleEta
from robustrack.sim.executor import WORKER_TIMEOUT_S, EngineError


def sweep_command(
    file: Annotated[Path, typer.Argument(help="sweep YAML file (docs/sweeps.md)")],
    out: Annotated[
        Path | None,
        typer.Option(help="Zarr store to write [default: configs/sweeps/X.yaml -> results/sweeps/X.zarr, README]"),
    ] = None,
    scheduler: Annotated[
        str | None, typer.Option(help="address of a running Dask scheduler [default: $DASK_SCHEDULER_ADDRESS]")
    ] = None,
    cluster: Annotated[
        str | None, typer.Option(help="slurm or pbs: jobs through dask-jobqueue (jobqueue.yaml)")
    ] = None,
    workers: Annotated[
        int | None, typer.Option(min=1, max=4096, help="local worker processes, or cluster jobs [default: cores]")
    ] = None,
    backend: Annotated[str, typer.Option(help="numpy or jax, on every worker")] = "numpy",
    logs: Annotated[Path | None, typer.Option(help="also write each task block's HDF5 log into this folder")] = None,
    force: Annotated[bool, typer.Option("--force", help="replace a store that holds another sweep's results")] = False,
    dashboard: Annotated[bool, typer.Option("--dashboard", help="serve Dask's dashboard (local cluster)")] = False,
    worker_timeout: Annotated[
        float,
        typer.Option(
            min=1, help="with --cluster: give up (exit 2) if no job has started a Dask worker after this long [s]"
        ),
    ] = WORKER_TIMEOUT_S,
    point: Annotated[
        int | None, typer.Option(help="only print point K's scenario as YAML (robustrack run it alone)")
    ] = None,
) -> None:
    """Run a study over many scenarios on Dask into one xarray dataset (Zarr); resumable.

    Rerunning the same command computes only the points not done yet.

    Examples:

      robustrack sweep configs/sweeps/noise.yaml --out results/noise.zarr

      robustrack sweep configs/sweeps/noise.yaml --point 7 > point7.yaml && robustrack run point7.yaml

      robustrack sweep study.yaml --scheduler tcp://head:8786      # a running cluster

      robustrack sweep study.yaml --cluster slurm --workers 8      # 8 Slurm jobs (jobqueue.yaml, docs/sweeps.md)
    """
    from robustrack.io.store import StoreError

    _check_engine(backend, cluster, scheduler)
    resolved = _load_sweep(file)
    if point is not None:
        return _print_point(resolved, point)
    workers, env = _jax_workers(backend, scheduler, cluster, workers)
    args = SweepArgs(scheduler, cluster, workers, backend, logs, force, dashboard, worker_timeout, env)
    store = out or outnames.study_path(file, ".zarr")
    bar = _SweepBar(file.stem, resolved.trial_steps)
    try:
        prog = guarded_long(lambda: _run(resolved, store, args, bar), lambda: _interrupted(bar.prog, store))
    except StoreError as exc:
        fail(str(exc))
    _report(prog, bar.where, store, backend)
    if interrupt.requested():
        interrupt.hard_exit()


@dataclass(frozen=True)
class SweepArgs:
    """The sweep command's engine options (its parameters of the same names; ``env`` for the workers)."""

    scheduler: str | None
    cluster: str | None
    workers: int | None
    backend: str
    logs: Path | None
    force: bool
    dashboard: bool
    worker_timeout: float
    env: dict[str, str]


def _sweep_module() -> Any:
    from robustrack.studies import sweep

    return sweep


def _print_point(resolved: Any, point: int) -> None:
    if not 0 <= point < len(resolved.points):
        fail(f"--point: {point} is outside 0 .. {len(resolved.points) - 1}")
    emit(_sweep_module().point_yaml(resolved, point))


def _check_engine(backend: str, cluster: str | None, scheduler: str | None) -> None:
    if backend not in ("numpy", "jax"):
        fail(f"--backend: '{backend}' is not one of numpy, jax")
    if cluster not in (None, "slurm", "pbs"):
        fail(f"--cluster: '{cluster}' is not one of slurm, pbs")
    if scheduler and cluster:
        fail("--scheduler and --cluster exclude each other: give one")
    if cluster is not None:
        prepare_cluster(cluster)


def _load_sweep(file: Path) -> Any:
    try:
        return _sweep_module().load_sweep(file)
    except ScenarioError as exc:
        fail(str(exc))


def _jax_workers(
    backend: str, scheduler: str | None, cluster: str | None, workers: int | None
) -> tuple[int | None, dict[str, str]]:
    """The local workers and their environment: JAX splits a task's trials over its XLA devices itself, so by
    default one local worker with one device per core (one JAX start-up and compilation, the batch's layout), or
    the cores shared by --workers."""
    if backend != "jax" or scheduler is not None or cluster is not None:
        return workers, {}
    import os

    cores, workers = os.cpu_count() or 1, workers or 1
    # robustrack.sim.backend_jax.setup turns this into the XLA flag, where the installed jaxlib knows it.
    return workers, {"ROBUSTRACK_JAX_HOST_DEVICES": str(max(1, cores // workers))}


class _SweepBar:
    """The sweep's progress bar (trial-steps done, points, rate, time left laid out on the workers), and what the
    messages after it need: the last progress and where the sweep ran."""

    def __init__(self, name: str, trial_steps: int) -> None:
        self.bar = progress_bar("points", "rate")
        self.task = self.bar.add_task(name, total=trial_steps, points="", rate="", eta=None)
        self.prog: Any = None
        self.where, self.workers = "", 1

    def __call__(self, prog: Any) -> None:
        self.prog = prog
        eta = self.bar.tasks[0].fields["eta"]
        if eta is None:  # the first call: the tasks are being handed out to the workers
            eta = ScheduleEta([(0, n) for n in prog.task_steps], self.workers)
            eta.begin()
        eta.sync(prog.finished)
        elapsed = self.bar.tasks[0].elapsed or 1e-9
        self.bar.update(
            self.task,
            completed=prog.trial_steps_done,
            points=f"{prog.points_done}/{prog.points_total} points",
            rate=f"{prog.trials_done / elapsed:,.1f} trials/s",
            eta=eta,
        )


def _run(resolved: Any, store: Path, args: SweepArgs, bar: _SweepBar) -> Any:
    """The command's work: open the store (a wrong --out fails before any cluster starts, and a finished sweep
    needs none), start the engine, run the points not done yet."""
    import shlex

    from robustrack.sim.executor import dask_executor

    sw = _sweep_module()
    st = sw.open_for_run(resolved, store, args.force, shlex.join(["robustrack", *sys.argv[1:]]), args.backend)
    if len(st.done_points()) == len(resolved.points):
        bar.where = "nothing left to compute"
        return sw.run_sweep(resolved, st, None, backend=args.backend, progress=bar)
    with contextlib.ExitStack() as stack:
        stack.callback(st.lock.discard)
        try:
            dask = stack.enter_context(
                dask_executor(
                    args.scheduler, args.cluster, args.workers, args.dashboard, args.env, args.worker_timeout, say=say
                )
            )
        except (EngineError, interrupt.Interrupted):
            sw.discard_if_empty(st)  # nothing computed: no empty store left behind
            raise
        bar.where, bar.workers = dask.where, dask.workers
        with bar.bar, interrupt.on_hard_exit(bar.bar.stop):
            return sw.run_sweep(
                resolved,
                st,
                dask.executor,
                backend=args.backend,
                log_dir=args.logs,
                progress=bar,
                workers=dask.workers,
                stop_event=dask.stop_event,
            )


def _interrupted(prog: Any, store: Path) -> str:
    if prog is None:
        return "interrupted: no point done"
    return (
        f"interrupted: {prog.points_done} of {prog.points_total} points done and kept in {store}; "
        "run the same command again to compute the rest"
    )


def _report(prog: Any, where: str, store: Path, backend: str) -> None:
    failed = len(prog.failed_points)
    if where == "nothing left to compute":
        show(f"all {prog.points_total} points were already done in {store}")
    else:
        show(
            f"{prog.points_done} of {prog.points_total} points done ({failed} failed) on {where}; "
            f"results: {store} (xarray.open_zarr or robustrack.studies.sweep.open_store)"
        )
        if backend == "jax" and prog.tasks:
            compiled = sum(1 for _, _, c, _ in prog.tasks if c > 1.0)
            workers_seen = len({w for w, _, _, _ in prog.tasks})
            on = f"{workers_seen} worker{'s' * (workers_seen > 1)}"
            show(f"JAX: {compiled} of {len(prog.tasks)} tasks compiled or loaded a program, on {on}")
    if failed:
        err_console.print(f"failed points: {prog.failed_points[:20]}{' ...' * (failed > 20)}", markup=False)
