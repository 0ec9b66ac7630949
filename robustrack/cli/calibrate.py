"""``robustrack calibrate``: the parameters' random walk that makes the filter's NEES consistent, as a scenario."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.table import Table

from robustrack.cli.common import (
    EXIT_FAILED,
    check_seed,
    emit,
    err_console,
    fail,
    fmt_number,
    guarded,
    load,
    overridden,
    progress_bar,
    show,
)
from robustrack.config.scenario import Scenario
from robustrack.io import jsonout
from robustrack.io.outnames import study_path

if TYPE_CHECKING:  # the study's modules load numpy and the loop: only when the command runs
    from robustrack.io.outpath import Claim
    from robustrack.studies.calibrate import Calibration, Point

#: The first line of a calibrated scenario: what robustrack replaces at --out (nothing else).
HEADER = "# robustrack calibrate:"


def calibrate_command(
    scenario: Annotated[
        Path | None, typer.Argument(help="scenario YAML file (mode 'filter'); none: the paper's")
    ] = None,
    duration: Annotated[float | None, typer.Option(help="override simulation.duration_s [s]")] = None,
    trials: Annotated[
        int | None, typer.Option(help="override simulation.trials (the NEES band narrows with more)")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="override simulation.seed")] = None,
    budget: Annotated[int, typer.Option(min=2, max=100, help="closed-loop runs of the search")] = 12,
    backend: Annotated[str, typer.Option(help="auto, numpy or jax, as for 'robustrack run'")] = "auto",
    out: Annotated[
        Path | None, typer.Option(help="the calibrated scenario [default: results/<scenario>_calibrated.yaml]")
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the result as JSON on stdout, nothing else")] = False,
) -> None:
    """Scale the parameters' random walk until the filter's NEES is inside its 95 % band over sampled truths.

    Each trial's true parameters are drawn from the filter's prior (or the scenario's uncertainty box:
    simulation.truth 'sampled'); the search runs the closed loop at walk variances decades apart, then bisects,
    and writes the scenario with the consistent walk and sampled truths (what 'robustrack run' of it replays).
    Prints the NEES, the steps in band and the tracking error for the given walk and the calibrated one. Exit 1
    when no walk puts the NEES in its band. docs/filter.md.

    Examples:

      robustrack calibrate configs/both_sensors.yaml --trials 200 --duration 20

      robustrack run results/both_sensors_calibrated.yaml
    """
    check_seed(seed)
    if backend not in ("auto", "numpy", "jax"):
        fail(f"--backend: '{backend}' is not one of auto, numpy, jax")
    sc = overridden(load(scenario), scenario, duration_s=duration, trials=trials, seed=seed)
    if sc.mode != "filter":
        fail("calibrate: mode 'perfect' runs no filter: nothing to calibrate (give mode 'filter')")
    default = Path("results/paper_calibrated.yaml")
    path = out or (study_path(scenario, "_calibrated.yaml") if scenario is not None else default)
    with _claim(path) as claimed:  # before the search: a path it cannot write fails now, not after it
        cal = _search(sc, budget, backend)
        report = _report(cal, sc, path)
        if json_out:
            emit(jsonout.dumps(report, indent=2) + "\n")
        if not cal.consistent:
            fail(_why(cal), EXIT_FAILED)
        from robustrack.studies.calibrate import sampled

        # The file runs what was calibrated: sampled truths, so that 'robustrack run' replays the NEES.
        _write(claimed, sampled(sc).with_param_noise(cal.unit * cal.best.scale), cal)
    if not json_out:
        show(_table(report))
        if cal.at_limit:
            emit(f"note: {cal.best.scale:g} x the walk is an end of the range searched: the best may lie beyond it\n")
        emit(f"calibrated: {path} (robustrack run {path})\n")


def _why(cal: Calibration) -> str:
    """The one line of a search that found no consistent walk."""
    if not math.isfinite(cal.best.nees):
        return f"calibrate: every trial failed in each of the {len(cal.points)} runs: nothing to calibrate"
    lo, hi = cal.band
    side = "conservative" if cal.best.nees < lo else "overconfident"
    failed = f", {cal.best.failed} trial(s) failed" if cal.best.failed else ""
    return (
        f"calibrate: no random walk puts the NEES mean in its band {lo:.3g}..{hi:.3g} in {len(cal.points)} runs; "
        f"the nearest, {cal.best.nees:.3g} at {cal.best.scale:g} x the walk{failed}, is {side}: nothing written"
    )


def _claim(path: Path) -> Claim:
    """The locked partial file of the scenario at ``path`` (exit 2 when it may not or cannot be written)."""
    from robustrack.io import scenario_file
    from robustrack.io.outpath import OutputError

    try:
        return scenario_file.claim(path, HEADER, "calibrated scenario")
    except OutputError as exc:
        fail(str(exc))
        raise  # unreachable


def _search(sc: Scenario, budget: int, backend: str) -> Calibration:
    """The search under a progress bar; a signal stops it with one line."""
    progress = progress_bar("nees")
    task = progress.add_task("calibrate", total=budget, nees="")

    def step(p: Point) -> None:
        progress.update(task, advance=1, nees=f"NEES {p.nees:.4g} at {p.scale:g} x the walk")

    def work() -> Calibration:
        from robustrack.sim.runner import unreachable_note
        from robustrack.studies.calibrate import calibrate, sampled

        note = unreachable_note(sampled(sc))
        if note is not None:  # their trials fail, and the NEES is over the others
            err_console.print(note, markup=False, soft_wrap=True)
        with progress:
            return calibrate(sc, budget, backend, step)

    return guarded(work, lambda: "interrupted: no calibrated scenario written")


def _write(claimed: Claim, calibrated: Scenario, cal: Calibration) -> None:
    """The calibrated scenario, its first line the header with the NEES it was calibrated to."""
    from robustrack.io import scenario_file

    t = calibrated.simulation
    line = f"NEES {cal.best.nees:.4g} in {cal.band[0]:.3g}..{cal.band[1]:.3g} at {t.trials} trials x {t.duration_s:g} s"
    guarded(
        lambda: scenario_file.write(claimed, HEADER, line + " (truth sampled)", calibrated.to_yaml()),
        lambda: "interrupted: no calibrated scenario written",
    )


def _report(cal: Calibration, sc: Scenario, path: Path) -> dict[str, Any]:
    """The JSON report: the given and the calibrated walk's runs, the band, the tracking error's cost."""
    names = sc.spec().names

    def one(p: Point) -> dict[str, Any]:
        return {
            "walk_scale": p.scale,
            "param_noise_var": dict(zip(names, (float(v) for v in cal.unit * p.scale), strict=True)),
            "nees_mean": _num(p.nees),
            "nees_in_band_fraction": p.in_band,
            "tracking_error_final_median_m": _num(p.tracking_m),
            "trials_failed": p.failed,
        }

    return {
        "nees_expected": cal.target,
        "nees_band_95": list(cal.band),
        "consistent": cal.consistent,
        "at_limit": cal.at_limit,
        "runs": len(cal.points),
        "given": one(cal.given),
        "calibrated": one(cal.best),
        "tracking_cost": _num(cal.best.tracking_m / cal.given.tracking_m) if cal.given.tracking_m else None,
        "calibrated_file": str(path) if cal.consistent else None,
    }


def _num(v: float) -> float | None:
    """``v``, or None (JSON null) when it is not finite."""
    return v if math.isfinite(v) else None


def _table(rep: dict[str, Any]) -> Table:
    """The given walk beside the calibrated one."""
    lo, hi = rep["nees_band_95"]
    t = Table(title=f"NEES over sampled truths: expected {rep['nees_expected']:g}, 95 % band {lo:.3g}..{hi:.3g}")
    t.add_column("", no_wrap=True)
    t.add_column("given walk", justify="right")
    t.add_column("calibrated", justify="right")
    g, c = rep["given"], rep["calibrated"]
    rows = (
        ("walk variance (first parameter) per step", lambda p: next(iter(p["param_noise_var"].values()))),
        ("NEES mean", lambda p: p["nees_mean"]),
        ("steps with the mean NEES in band", lambda p: p["nees_in_band_fraction"]),
        ("final tracking error, median [m]", lambda p: p["tracking_error_final_median_m"]),
        ("failed trials", lambda p: p["trials_failed"]),
    )
    for label, get in rows:
        t.add_row(label, fmt_number(get(g)), fmt_number(get(c)))
    return t
