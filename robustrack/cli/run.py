"""``robustrack run``: one scenario's closed loop, its metrics and its HDF5 log."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from robustrack.cli.common import (
    EXIT_FAILED,
    check_seed,
    emit,
    err_console,
    fail,
    guarded,
    load,
    overridden,
    run_progress,
    show,
    summary_table,
)
from robustrack.config.scenario import Scenario
from robustrack.core import interrupt
from robustrack.io import jsonout, outnames


def run(
    scenario: Annotated[Path | None, typer.Argument(help="scenario YAML file; none: the paper's default")] = None,
    out: Annotated[
        Path | None,
        typer.Option(help="HDF5 log path [default: results/<scenario>.h5 for configs/<scenario>.yaml, else beside it]"),
    ] = None,
    duration: Annotated[float | None, typer.Option(help="override simulation.duration_s [s]")] = None,
    trials: Annotated[int | None, typer.Option(help="override simulation.trials")] = None,
    seed: Annotated[int | None, typer.Option(help="override simulation.seed")] = None,
    log_every: Annotated[int | None, typer.Option(help="override simulation.log_every [steps]")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the metrics as JSON on stdout, nothing else")] = False,
    no_log: Annotated[bool, typer.Option("--no-log", help="write no HDF5 log")] = False,
    backend: Annotated[
        str,
        typer.Option(
            help="auto (JAX for runs large enough to repay its start-up, when installed), numpy (the reference) "
            "or jax (pip install 'robustrack[jax]')"
        ),
    ] = "auto",
    workers: Annotated[
        int | None,
        typer.Option(min=1, max=1024, help="numpy: worker processes [default: one per core for large runs, else 1]"),
    ] = None,
) -> None:
    """Simulate a scenario's closed loop and write an HDF5 log.

    Examples:

      robustrack run                                  # the paper's both-sensor case

      robustrack run configs/perfect.yaml --json      # Fig. 3, metrics as JSON

      robustrack run configs/both_sensors.yaml --trials 20 --duration 100
    """
    _check_backend(backend, workers)
    check_seed(seed)
    sc = overridden(load(scenario), scenario, duration_s=duration, trials=trials, seed=seed, log_every=log_every)
    log_path = None if no_log else (out or outnames.log_path(scenario))
    report = _execute(sc, scenario, log_path, backend, workers)
    if json_out:
        emit(jsonout.dumps(report, indent=2) + "\n")
    else:
        _print_run(report, log_path)
    if interrupt.requested():  # a signal after the work had finished: still the signal's exit code
        interrupt.hard_exit()
    _fail_if_all_failed(report["run"], json_out)


def _check_backend(backend: str, workers: int | None) -> None:
    import importlib.util

    if backend not in ("auto", "numpy", "jax"):
        fail(f"--backend: '{backend}' is not one of auto, numpy, jax")
    if workers is not None and backend == "jax":
        fail("--workers is a numpy option; the JAX backend splits the trials over its devices itself")
    if backend == "jax" and importlib.util.find_spec("jax") is None:  # not imported: XLA flags come first
        fail("--backend jax needs JAX: pip install 'robustrack[jax]'")


def _execute(
    sc: Scenario, scenario: Path | None, log_path: Path | None, backend: str, workers: int | None
) -> dict[str, Any]:
    """Run ``sc`` with a progress bar, signals stopping it (one line saying what is on disk); its report."""
    progress, on_progress = run_progress(scenario.stem if scenario is not None else "paper", sc)
    state = {"committed": False}

    def work() -> dict[str, Any]:
        # scipy's import in the work thread: signals seen at once
        from robustrack.sim.runner import execute, large_log_warning, unreachable_note

        for warning in (large_log_warning(sc, log_path), unreachable_note(sc)):
            if warning is not None:  # before any simulation: Ctrl-C now costs nothing
                err_console.print(warning, markup=False, soft_wrap=True)
        with progress, interrupt.on_hard_exit(progress.stop):
            report = execute(
                sc,
                log_path,
                progress=on_progress,
                scenario_source=str(scenario or "<default>"),
                backend=backend,
                **({"workers": workers} if workers is not None else {}),
            )
        state["committed"] = True
        return report

    def message() -> str:
        if log_path is None:
            return "interrupted: no log written (--no-log)"
        if state["committed"]:
            return f"interrupted after the run had finished: the log {log_path} is complete"
        return "interrupted: no log written" + (" (the existing log at that path is untouched)" * log_path.exists())

    return guarded(work, message)


def _fail_if_all_failed(r: dict[str, Any], json_out: bool) -> None:
    """Exit 1 when every trial failed (the report is printed first)."""
    if r["trials_failed"] != r["trials"]:
        return
    where = (
        f"; the run stopped at t = {r['stopped_early_at_s']:.2f} s, the end of the chunk in which the last trial failed"
        if r["stopped_early_at_s"]
        else ""
    )
    see = "per_trial[*].status in the JSON" if json_out else "the status above"
    fail(f"every trial failed (see {see}){where}", code=EXIT_FAILED)


def _jax_once(r: dict[str, Any]) -> str:
    """JAX's one-off costs in words: its start-up, and where the program came from."""
    how = {"compiled": "compiling the program", "cache": "loading the program from the compilation cache"}
    if r.get("jax_program") not in how:
        return f"JAX start-up and compile {r['compile_s']:.1f} s"
    return f"JAX start-up {r['jax_startup_s']:.1f} s, {how[r['jax_program']]} {r['jax_program_s']:.1f} s"


def _print_run(report: dict[str, Any], log_path: Path | None) -> None:
    show(summary_table(report))
    r = report["run"]
    line = (
        f"backend {r['backend']} ({r['backend_reason']}) on {r['device']}: wall time {r['wall_time_s']:.2f} s, "
        f"{r['us_per_trial_step']:.3g} us per trial-step" + (f" ({_jax_once(r)})" if r["compile_s"] else "")
    )
    if r.get("nees_mean") is not None:
        from robustrack.loop.metrics import nees_verdict

        lo, hi = r["nees_band_95"]
        verdict = nees_verdict(r["nees_mean"], (lo, hi))
        line += f"; NEES mean {r['nees_mean']:.3g} (95 % band {lo:.3g}-{hi:.3g}; {verdict})"
    show(line)
    if r.get("xla_flags_skipped"):
        show("XLA flags not set: " + ", ".join(r["xla_flags_skipped"]))
    if log_path is not None:
        from robustrack.sim.runner import fmt_bytes

        size = log_path.stat().st_size if log_path.is_file() else None
        show(f"log: {log_path}" + (f" ({fmt_bytes(size)})" if size is not None else ""))
    for i, s in enumerate(report["per_trial"]):
        if s["status"] != "ok":
            err_console.print(f"trial {i} failed: {s['status']}", markup=False)
