"""What the study commands (sweep, sensitivity, worst-case) share: scenarios, executors, output directories,
progress.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import Progress

from robustrack.cli.common import (
    EXIT_FAILED,
    T,
    check_seed,
    err_console,
    fail,
    fmt_number,
    guarded,
    load,
    progress_bar,
)
from robustrack.config.scenario import Scenario, ScenarioError
from robustrack.io.outpath import OutputError
from robustrack.sim.executor import EngineError


def guarded_long(work: Callable[[], T], message: Callable[[], str]) -> T:
    """:func:`guarded` with the grace a cluster needs to shut down (about 2 s for a local Dask cluster)."""
    return guarded(work, message, grace_s=SWEEP_GRACE_S)


SWEEP_GRACE_S = 5.0


def say(line: str) -> None:
    err_console.print(line, markup=False)


def prepare_cluster(kind: str) -> None:
    """``--cluster``: its submit command on PATH, and dask-jobqueue imported here, in the main thread
    (robustrack.sim.executor.import_jobqueue: it sets a signal handler when imported), before the work thread."""
    from robustrack.sim import executor

    try:
        executor.check_cluster(kind)
        executor.import_jobqueue()
    except EngineError as exc:
        fail(str(exc), exc.code)


def study_scenario(scenario: Path, duration: float | None, seed: int | None) -> Scenario:
    """The scenario of a study, with its overrides; one line and exit 2 without an uncertainty section."""
    check_seed(seed)
    sc = load(scenario)
    overrides = {k: v for k, v in {"duration_s": duration, "seed": seed}.items() if v is not None}
    if overrides:
        try:
            sc = sc.with_overrides(simulation=overrides)
        except ScenarioError as exc:
            fail(str(exc).replace("<overrides>", f"{scenario} with command-line overrides"))
    if sc.uncertainty is None:
        fail(
            f"{scenario}: has no uncertainty section; add 'uncertainty: parameters:' listing the true parameters "
            "that vary and their ranges (docs/robustness.md)"
        )
    return sc


def study_options(sc: Scenario, metrics: list[str], backend: str, scheduler: str | None, workers: int | None) -> None:
    import importlib.util

    from robustrack.studies.robust import check_metric

    if backend not in ("numpy", "jax"):
        fail(f"--backend: '{backend}' is not one of numpy, jax")
    if backend == "jax" and importlib.util.find_spec("jax") is None:
        fail("--backend jax needs JAX: pip install 'robustrack[jax]'")
    if scheduler is not None and workers is not None:
        fail("--scheduler and --workers exclude each other: a running cluster has its own workers")
    if scheduler is not None and not scheduler.strip():
        fail("--scheduler: give the address of a running Dask scheduler, e.g. tcp://127.0.0.1:8786")
    for m in metrics:
        why = check_metric(sc, m)
        if why is not None:
            fail(f"--metric: {why}")


@contextlib.contextmanager
def study_executor(scheduler: str | None, workers: int | None, backend: str) -> Any:
    """A study's run options: this process, or a Dask run (``--scheduler``'s cluster or a local one of
    ``--workers`` processes) with its executor, threads and stop event."""
    if scheduler is None and workers is None:
        yield {"backend": backend}
        return
    from robustrack.sim.executor import dask_executor

    with dask_executor(scheduler, None, workers) as dask:
        yield {"backend": backend, "executor": dask.executor, "workers": dask.workers, "stop_event": dask.stop_event}


#: Options sensitivity and worst-case share.
StudyForce = Annotated[
    bool, typer.Option("--force", help="replace a store that holds another study's results (other options)")
]


StudySeeds = Annotated[int, typer.Option(min=1, max=4096, help="noise seeds per point, the same for every point")]


StudyWorkers = Annotated[
    int | None, typer.Option(min=1, max=4096, help="run on a local Dask cluster of this many processes")
]
StudyDuration = Annotated[float | None, typer.Option(help="override simulation.duration_s [s]")]
StudyBackend = Annotated[str, typer.Option(help="numpy or jax")]
StudyScheduler = Annotated[str | None, typer.Option(help="address of a running Dask scheduler")]


def check_out_dir(out: Path, files: list[str], stores: list[str]) -> None:
    from robustrack.io.outpath import check as check_file
    from robustrack.io.store import StoreError, check_study
    from robustrack.plot.figures import _is_figure

    if out.exists() and not out.is_dir():
        fail(f"--out: {out} is a file; give a directory for the study's outputs")
    try:
        for name in stores:
            check_study(out / name)
        for name in files:
            check_file(out / name, _is_figure if name.endswith(".png") else is_robustrack_yaml, "study output")
    except (StoreError, OutputError) as exc:
        fail(str(exc))


def over_seeds(k: int) -> str:
    return "one noise seed" if k == 1 else f"mean over {k} noise seeds"


def is_robustrack_yaml(path: Path) -> bool:
    try:
        return path.read_text(errors="replace").startswith("# robustrack")
    except OSError:
        return False


def run_study(
    work: Callable[[], T],
    scheduler: str | None,
    workers: int | None,
    state: dict[str, Any],
    failures: tuple[type[Exception], ...] = (RuntimeError,),
) -> T:
    """Run a study's ``work`` (a cluster's grace to unwind when ``scheduler`` or ``workers`` is given); interrupted,
    say what its store keeps (``state``: 'book', 'store'); one of ``failures``: its one line, exit 1."""

    def message() -> str:
        book = state.get("book")
        if book is None or not book.points_done:
            return "interrupted: no point done"
        return (
            f"interrupted: {book.points_done} of {book.points_total} points done and kept in {state['store']}; "
            "run the same command again to go on from there"
        )

    distributed = scheduler is not None or workers is not None
    try:
        return guarded_long(work, message) if distributed else guarded(work, message)
    except typer.Exit:  # a RuntimeError too: the one line is printed already
        raise
    except failures as exc:
        fail(str(exc), code=EXIT_FAILED)
        raise  # unreachable


def study_attrs(kind: str, sc: Scenario, scenario: Path, backend: str, settings: dict[str, Any]) -> dict[str, Any]:
    """A study store's attributes: what made it (robustrack.io.store.study_attrs, this command line) and the
    fingerprint of the scenario and ``settings`` that a rerun must match to resume it."""
    import json
    import shlex
    import sys

    from robustrack.io import store
    from robustrack.studies import study_store

    text = sc.to_yaml()
    attrs = store.study_attrs(kind, text, str(scenario), shlex.join(["robustrack", *sys.argv[1:]]), backend)
    attrs["fingerprint"] = study_store.fingerprint(kind, text, settings)
    attrs["settings_json"] = json.dumps(settings, sort_keys=True)
    return attrs


def study_bar(name: str, state: dict[str, Any]) -> tuple[Progress, Any]:
    """A study's progress bar (points, the search's generation, the worst value so far, time left) and its book."""
    from robustrack.studies.robust import FAILED_VALUE, Book

    bar = progress_bar("points", "worst")
    task = bar.add_task(name, total=None, points="", worst="", eta=None)

    def on_progress(book: Any) -> None:
        gen = f"generation {book.generation}/{book.generations}, " if book.generations else ""
        worst = (
            ""
            if book.worst is None
            else "worst so far " + ("failed" if book.worst >= FAILED_VALUE else fmt_number(book.worst))
        )
        bar.update(
            task,
            total=book.points_total,
            completed=book.points_done,
            points=f"{gen}{book.points_done}/{book.points_total} points",
            worst=worst,
            eta=book.eta,
        )

    book = Book(on_progress=on_progress)
    state["book"] = book
    return bar, book
