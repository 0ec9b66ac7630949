"""The ``robustrack`` command line (Typer): a thin layer over runner, gain, plot and config."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from robustrack.config import Scenario, ScenarioError, load_scenario

app = typer.Typer(
    help="Robust output-feedback tracking of a 2-DOF arm with an augmented UKF in the loop.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
config_app = typer.Typer(help="Inspect scenarios.", no_args_is_help=True)
app.add_typer(config_app, name="config")

err_console = Console(stderr=True)
out_console = Console()

EXIT_USER_ERROR = 2


def _fail(message: str, code: int = EXIT_USER_ERROR) -> None:
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, markup=True, soft_wrap=True)
    raise typer.Exit(code)


def _load(scenario: Path | None) -> Scenario:
    try:
        return load_scenario(scenario)
    except ScenarioError as exc:
        _fail(str(exc))
        raise  # unreachable


def _fmt(v: float) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "nan"
    return f"{v:.4g}"


def _summary_table(report: dict[str, Any]) -> Table:
    table = Table(title=f"{report['scenario']}: {report['run']['trials']} trial(s), mode {report['mode']}")
    for col in ("metric", "mean", "std", "median", "worst", "worst trial"):
        table.add_column(col, justify="left" if col == "metric" else "right", no_wrap=col == "metric")
    for key, s in report["summary"].items():
        table.add_row(key, _fmt(s["mean"]), _fmt(s["std"]), _fmt(s["median"]), _fmt(s["worst"]), str(s["worst_trial"]))
    return table


@app.command()
def run(
    scenario: Annotated[Path | None, typer.Argument(help="scenario YAML file; none: the paper's default")] = None,
    out: Annotated[Path | None, typer.Option(help="HDF5 log path [default: results/<scenario>.h5]")] = None,
    duration: Annotated[float | None, typer.Option(help="override simulation.duration_s [s]")] = None,
    trials: Annotated[int | None, typer.Option(help="override simulation.trials")] = None,
    seed: Annotated[int | None, typer.Option(help="override simulation.seed")] = None,
    log_every: Annotated[int | None, typer.Option(help="override simulation.log_every")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the metrics as JSON on stdout, nothing else")] = False,
    no_log: Annotated[bool, typer.Option("--no-log", help="write no HDF5 log")] = False,
) -> None:
    """Simulate a scenario's closed loop and write an HDF5 log.

    Examples:

      robustrack run                                  # the paper's both-sensor case

      robustrack run configs/perfect.yaml --json      # Fig. 3, metrics as JSON

      robustrack run configs/both_sensors.yaml --trials 20 --duration 100
    """
    from robustrack.runner import execute

    sc = _load(scenario)
    overrides = {
        k: v
        for k, v in {"duration_s": duration, "trials": trials, "seed": seed, "log_every": log_every}.items()
        if v is not None
    }
    if overrides:
        try:
            sc = sc.with_overrides(simulation=overrides)
        except ScenarioError as exc:
            _fail(str(exc).replace("<overrides>", f"{scenario or '<default>'} with command-line overrides"))
    name = scenario.stem if scenario is not None else "paper"
    log_path = None if no_log else (out or Path("results") / f"{name}.h5")
    n_records = sc.simulation.n_steps + 1
    progress = Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[simt]}"),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=True,
    )
    task = progress.add_task(f"{name}", total=n_records, simt="", rate="")

    def on_progress(done: int) -> None:
        elapsed = progress.tasks[0].elapsed or 1e-9
        progress.update(
            task,
            completed=done,
            simt=f"t = {(done - 1) * sc.simulation.dt_s:.1f} / {sc.simulation.duration_s:g} s",
            rate=f"{done * sc.simulation.trials / elapsed:,.0f} trial-steps/s",
        )

    try:
        with progress:
            report = execute(sc, log_path, progress=on_progress, scenario_source=str(scenario or "<default>"))
    except KeyboardInterrupt:
        err_console.print("interrupted: no log written (its partial file was removed)")
        raise typer.Exit(130) from None
    if json_out:
        sys.stdout.write(json.dumps(report, indent=2, allow_nan=True) + "\n")
    else:
        out_console.print(_summary_table(report))
        r = report["run"]
        line = (
            f"backend {r['backend']} on {r['device']}: wall time {r['wall_time_s']:.2f} s, "
            f"{r['us_per_trial_step']:.2f} us per trial-step"
        )
        if "nees_mean" in r:
            line += (
                f"; NEES mean {r['nees_mean']:.3g} (95 % band {r['nees_band_95'][0]:.3g}-{r['nees_band_95'][1]:.3g})"
            )
        out_console.print(line)
        if log_path is not None:
            out_console.print(f"log: {log_path}")
        for i, s in enumerate(report["per_trial"]):
            if s["status"] != "ok":
                err_console.print(f"trial {i} failed: {s['status']}")
    if report["run"]["trials_failed"] == report["run"]["trials"]:
        _fail("every trial failed (see the status above)", code=1)


@config_app.command("show")
def config_show(
    scenario: Annotated[Path | None, typer.Argument(help="scenario YAML file; none: the paper's default")] = None,
) -> None:
    """Print the fully resolved scenario as YAML.

    Example: robustrack config show configs/joint_only.yaml
    """
    sys.stdout.write(_load(scenario).to_yaml())


@config_app.command("schema")
def config_schema() -> None:
    """Print the scenario's JSON schema (every field, its unit and default).

    Example: robustrack config schema > scenario.schema.json
    """
    sys.stdout.write(json.dumps(Scenario.model_json_schema(), indent=2) + "\n")


def main() -> None:
    """Console-script entry point."""
    app()
