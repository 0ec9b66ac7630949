"""``robustrack excite``: the path that teaches the filter fastest within a real arm's limits, as a scenario file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from robustrack.cli.common import (
    EXIT_FAILED,
    emit,
    fail,
    fmt_number,
    guarded,
    load,
    overridden,
    progress_bar,
    show,
)
from robustrack.config.scenario import Scenario, ScenarioError
from robustrack.io import jsonout
from robustrack.io.outnames import study_path

#: The first line of a design file: what robustrack replaces at --out (nothing else).
HEADER = "# robustrack excite:"


def excite_command(
    scenario: Annotated[
        Path | None, typer.Argument(help="scenario YAML file (mode 'filter'); none: the paper's")
    ] = None,
    criterion: Annotated[
        str, typer.Option(help="A: trace, D: log-determinant, E: largest eigenvalue of the relative bound")
    ] = "D",
    duration: Annotated[float, typer.Option(help="length of the excitation T, the criterion's time [s]")] = 20.0,
    harmonics: Annotated[int, typer.Option(min=1, max=8, help="harmonics per coordinate")] = 3,
    rate: Annotated[float | None, typer.Option(help="base rate of the harmonics [rad/s] [default: 4 pi / T]")] = None,
    max_torque: Annotated[float, typer.Option(help="peak joint torque allowed [N m]")] = 1.0,
    max_rate: Annotated[float, typer.Option(help="peak joint rate allowed [rad/s]")] = 1.5,
    budget: Annotated[
        int,
        typer.Option(min=1, max=10_000, help="closed-loop evaluations of the search (at least the coefficients + 2)"),
    ] = 60,
    trials: Annotated[
        int | None,
        typer.Option(
            help="override simulation.trials: the trials each candidate is scored on (the peak torque and rate"
            " are their largest, the criterion is that of their mean bound)"
        ),
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="the design scenario [default: results/<scenario>_excite.yaml]")
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the result as JSON on stdout, nothing else")] = False,
) -> None:
    """Choose the harmonics of the path that minimise a criterion of the parameters' Cramer-Rao bound at T.

    The paper's path plus harmonics of its radius, polar angle and (3 links) orientation (reference.kind
    'fourier'), within the peak torque and rate and the reachable annulus; the design file excites for T,
    then tracks the paper's path, and 'robustrack run' replays it. docs/identify.md.

    Examples:

      robustrack excite configs/both_sensors.yaml --criterion D --duration 20

      robustrack run results/both_sensors_excite.yaml
    """
    from robustrack.studies import excite

    sc = overridden(load(scenario), scenario, trials=trials)
    d, limits = _settings(sc, criterion, duration, harmonics, rate, budget, max_torque, max_rate)
    path = out or (study_path(scenario, "_excite.yaml") if scenario is not None else Path("results/paper_excite.yaml"))
    with _claim(path) as claimed:  # before the search: a path it cannot write fails now, not after it
        paper, best, evaluations = _search(sc, d, limits)
        if not best.feasible:
            fail(f"excite: no path within the limits, not even the paper's: {best.why}", EXIT_FAILED)
        design = excite.with_harmonics(sc, best.x, d, duration_s=max(sc.simulation.duration_s, d.duration_s))
        _write(claimed, design, d, best)
    report = _report(sc, paper, best, evaluations, d, limits, path)
    if json_out:
        emit(jsonout.dumps(report, indent=2) + "\n")
        return
    show(_table(report))
    emit(f"design: {path} (robustrack run {path})\n")


def _settings(
    sc: Scenario,
    criterion: str,
    duration: float,
    harmonics: int,
    rate: float | None,
    budget: int,
    max_torque: float,
    max_rate: float,
) -> tuple[Any, Any]:
    from robustrack.studies.excite import CRITERIA, Design, Limits

    if criterion not in CRITERIA:
        fail(f"--criterion: '{criterion}' is not one of A, D, E")
    for name, v in (("--duration", duration), ("--max-torque", max_torque), ("--max-rate", max_rate)):
        if not 0 < v < float("inf"):
            fail(f"{name}: give a positive finite number (got {v:g})")
    if rate is not None and not 0 < rate < 1e3:
        fail(f"--rate: give a positive base rate in rad/s (got {rate:g})")
    if sc.mode != "filter":
        fail("excite: mode 'perfect' runs no filter: nothing to learn (give mode 'filter')")
    try:  # the excitation's own time grid must be the scenario's (a whole number of steps)
        sc.with_overrides(simulation={"duration_s": duration})
    except ScenarioError as exc:
        fail(str(exc).replace("<overrides>", "--duration"))
    return Design(criterion, duration, harmonics, rate, budget), Limits(max_torque, max_rate)


def _claim(path: Path) -> Any:
    """The locked partial file of the design at ``path`` (exit 2 when it may not or cannot be written)."""
    from robustrack.io import scenario_file
    from robustrack.io.outpath import OutputError

    try:
        return scenario_file.claim(path, HEADER, "excite design")
    except OutputError as exc:
        fail(str(exc))


def _search(sc: Scenario, d: Any, limits: Any) -> Any:
    from robustrack.studies import excite

    progress = progress_bar("best")
    task = progress.add_task("excite", total=d.budget + 1, best="")

    def step(n: int, latest: Any, best: Any) -> None:
        progress.update(task, completed=n, best=f"criterion {best.value:.4g}")

    def work() -> Any:
        with progress:
            return excite.design(sc, d, limits, step)

    return guarded(work, lambda: "interrupted: no design written")


def _write(claimed: Any, design: Scenario, d: Any, best: Any) -> None:
    from robustrack.io import scenario_file

    line = f"criterion {d.criterion} at T = {d.duration_s:g} s, value {best.value:.6g}"
    guarded(
        lambda: scenario_file.write(claimed, HEADER, line, design.to_yaml()),
        lambda: "interrupted: no design written",
    )


def _report(sc: Scenario, paper: Any, best: Any, evaluations: list[Any], d: Any, limits: Any, path: Path) -> dict:
    names = list(sc.estimated_params())

    def one(e: Any) -> dict[str, Any]:
        std = [float(v) for v in e.bound_std] if len(e.bound_std) else None
        return {
            "criterion": float(e.value),
            "peak_torque_Nm": float(e.peak_torque),
            "peak_rate_rad_s": float(e.peak_rate),
            "bound_std": dict(zip(names, std, strict=True)) if std else None,
        }

    from robustrack.studies.excite import coordinates

    coeffs = best.x.reshape(len(coordinates(sc)), d.harmonics) if best.x.any() else None
    return {
        "criterion": d.criterion,
        "duration_s": d.duration_s,
        "harmonics_rate_rad_s": d.rate,
        "limits": {"torque_Nm": limits.torque_Nm, "rate_rad_s": limits.rate_rad_s},
        "evaluations": len(evaluations),
        "paper": one(paper),
        "design": one(best),
        "coefficients": None if coeffs is None else dict(zip(coordinates(sc), coeffs.tolist(), strict=True)),
        "design_file": str(path),
    }


def _table(rep: dict[str, Any]) -> Table:
    t = Table(title=f"criterion {rep['criterion']} of the bound at T = {rep['duration_s']:g} s")
    t.add_column("", no_wrap=True)
    t.add_column("paper's path", justify="right")
    t.add_column("design", justify="right")
    p, d = rep["paper"], rep["design"]
    t.add_row("criterion", fmt_number(p["criterion"]), fmt_number(d["criterion"]))
    t.add_row("peak torque [N m]", fmt_number(p["peak_torque_Nm"]), fmt_number(d["peak_torque_Nm"]))
    t.add_row("peak rate [rad/s]", fmt_number(p["peak_rate_rad_s"]), fmt_number(d["peak_rate_rad_s"]))
    for name, v in (p["bound_std"] or {}).items():
        t.add_row(f"bound std {name}", fmt_number(v), fmt_number((d["bound_std"] or {}).get(name)))
    return t
