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
    backend: Annotated[str, typer.Option(help="numpy (the reference) or jax (pip install 'robustrack[jax]')")] = (
        "numpy"
    ),
    workers: Annotated[
        int | None,
        typer.Option(min=1, help="numpy: worker processes [default: one per core for large runs, else 1]"),
    ] = None,
) -> None:
    """Simulate a scenario's closed loop and write an HDF5 log.

    Examples:

      robustrack run                                  # the paper's both-sensor case

      robustrack run configs/perfect.yaml --json      # Fig. 3, metrics as JSON

      robustrack run configs/both_sensors.yaml --trials 20 --duration 100
    """
    from robustrack.runner import execute

    if backend not in ("numpy", "jax"):
        _fail(f"--backend: '{backend}' is not one of numpy, jax")
    if backend == "jax":
        import importlib.util

        if importlib.util.find_spec("jax") is None:  # not imported here: XLA flags are set before JAX starts
            _fail("--backend jax needs JAX: pip install 'robustrack[jax]'")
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
            rate=f"{sc.simulation.trials * done / n_records / elapsed:,.2f} trials/s, "
            f"{done * sc.simulation.trials / elapsed:,.0f} trial-steps/s",
        )

    try:
        with progress:
            report = execute(
                sc,
                log_path,
                progress=on_progress,
                scenario_source=str(scenario or "<default>"),
                backend=backend,
                **({"workers": workers} if workers is not None and backend == "numpy" else {}),
            )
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
            + (f" (JAX start-up and compile {r['compile_s']:.1f} s)" if r["compile_s"] else "")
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


def _gain_table(report: dict[str, Any]) -> Table:
    import numpy as np

    from robustrack import control

    p, paper = report["poles"], report["paper"]
    cert = report["certificate"]
    table = Table(title=f"gain ({report['method']['kind']}): K = [K2 K1 K0]")
    table.add_column("quantity", no_wrap=True)
    table.add_column("this K", justify="right")
    table.add_column("paper", justify="right")
    K = np.asarray(report["K"])
    Kp = np.asarray(control.PAPER_K)
    for b, name in enumerate(("K2", "K1", "K0")):
        blk = K[:, 2 * b : 2 * b + 2]
        table.add_row(
            f"{name} (k11 k12 k21 k22)",
            " ".join(f"{v:.4f}" for v in blk.ravel()),
            " ".join(f"{v:.4g}" for v in Kp[:, 2 * b : 2 * b + 2].ravel()),
        )
    table.add_row(
        "LMI (15) certificate",
        f"{'feasible' if cert['feasible'] else 'NOT feasible'}, margin {_fmt(cert['margin'])}",
        "feasible",
    )
    if "max_certified_decay" in cert:
        table.add_row("max certified decay [1/s]", _fmt(cert["max_certified_decay"]), "")
    table.add_row("slowest pole [1/s]", _fmt(p["slowest"]), _fmt(paper["slowest"]))
    table.add_row("fastest pole [1/s]", _fmt(p["fastest"]), _fmt(paper["fastest"]))
    table.add_row("min damping [-]", _fmt(p["min_damping"]), _fmt(paper["min_damping"]))
    table.add_row("samples stable", f"{100 * p['stable_fraction']:.2f} %", "100 %")
    nominal = sorted({round(re, 4) for re, _ in p["nominal"]})
    table.add_row(
        "nominal poles (real parts)",
        ", ".join(f"{v:.4g}" for v in nominal),
        ", ".join(f"{v:.4g}" for v in paper["nominal"]),
    )
    if "poles_random_q1" in report:
        q = report["poles_random_q1"]
        table.add_row("at random q1: slowest / min damping", f"{_fmt(q['slowest'])} / {_fmt(q['min_damping'])}", "")
    c = report["cover"]
    table.add_row(
        "cover",
        f"{c['method']}: coverage {c['coverage']:.4f}, sigma_min ratio {c['singular_margin']:.3f}",
        "not stated",
    )
    return table


@app.command("synth-gain")
def synth_gain(
    scenario: Annotated[Path | None, typer.Argument(help="scenario YAML (its priors set the ranges)")] = None,
    out: Annotated[Path, typer.Option(help="gain file to write (YAML); the pole cloud goes beside it")] = Path(
        "results/gain.yaml"
    ),
    samples: Annotated[int, typer.Option(help="Monte Carlo samples of the uncertain input matrix")] = 10_000,
    seed: Annotated[int, typer.Option(help="seed of the samples")] = 0,
    decay: Annotated[float, typer.Option(help="decay rate alpha: A + B K + alpha I stable [1/s]")] = 0.25,
    objective: Annotated[str, typer.Option(help="min-gain or feasibility")] = "min-gain",
    structure: Annotated[str, typer.Option(help="isotropic (2x2 blocks multiples of I) or full")] = "isotropic",
    polytopic: Annotated[
        bool, typer.Option("--polytopic/--norm-bounded", help="common S over the hull vertices, or LMI (15)'s cover")
    ] = True,
    max_pole: Annotated[float | None, typer.Option(help="pole-magnitude bound |s| < r [1/s]")] = None,
    min_damping: Annotated[float | None, typer.Option(help="damping-sector bound zeta [-]")] = None,
    check: Annotated[str | None, typer.Option(help="only certify a K: 'paper' or a gain FILE")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the report as JSON on stdout, nothing else")] = False,
) -> None:
    """Synthesise the robust gain K from LMI (15), or certify one, with the Monte Carlo pole cloud (Fig. 2).

    Examples:

      robustrack synth-gain                         # default: min-gain, decay 0.25, polytopic

      robustrack synth-gain --check paper           # certify the paper's K

      robustrack synth-gain --norm-bounded --decay 0.2 --out results/nb.yaml
    """
    import numpy as np

    from robustrack import control, gain
    from robustrack.config import load_gain_file
    from robustrack.log import write_gain_file, write_pole_cloud

    if objective not in ("min-gain", "feasibility"):
        _fail(f"--objective: '{objective}' is not one of min-gain, feasibility")
    if structure not in ("isotropic", "full"):
        _fail(f"--structure: '{structure}' is not one of isotropic, full")
    if samples < 10:
        _fail("--samples: at least 10 samples are needed for a convex hull in 4 dimensions")
    sc = _load(scenario)
    given = None
    if check == "paper":
        given = np.asarray(control.PAPER_K)
    elif check is not None:
        try:
            given = np.asarray(load_gain_file(Path(check))["K"])
        except ValueError as exc:
            _fail(f"--check: {exc}")
    opts = gain.SynthesisOptions(
        objective=objective,  # type: ignore[arg-type]
        decay=decay,
        structure=structure,  # type: ignore[arg-type]
        polytopic=polytopic,
        max_pole_magnitude=max_pole,
        min_damping=min_damping,
    )
    try:
        report, poles = gain.design(sc, samples, seed, opts, given_K=given)
    except gain.CoverError as exc:
        _fail(f"uncertainty cover: {exc}", code=1)
    except gain.LMIError as exc:
        _fail(f"{exc} No gain file was written.", code=1)
    if check is not None:
        report["method"]["source"] = check
    poles_path = out.with_name(out.stem + ".poles.h5")
    report["pole_cloud_file"] = poles_path.name
    write_pole_cloud(poles_path, poles, report)
    write_gain_file(out, report)
    if json_out:
        sys.stdout.write(json.dumps(report, indent=2) + "\n")
    else:
        out_console.print(_gain_table(report))
        out_console.print(
            f"sampling + synthesis {report['time_s']['sampling_and_synthesis']:.2f} s, total "
            f"{report['time_s']['total']:.2f} s; gain file {out}; pole cloud {poles_path}"
        )
    if not report["certificate"]["feasible"] or report["poles"]["stable_fraction"] < 1.0:
        err_console.print("warning: this K is not certified by LMI (15) or does not stabilise every sample")


@app.command()
def plot(
    files: Annotated[list[Path], typer.Argument(help="HDF5 logs of 'run', gain files or .poles.h5 of 'synth-gain'")],
    out: Annotated[Path, typer.Option(help="directory for the figures")] = Path("results/figures"),
    fmt: Annotated[str, typer.Option("--format", help="png, pdf or svg")] = "png",
    trial: Annotated[int, typer.Option(help="trial shown in the single-trial figures")] = 0,
) -> None:
    """Make the paper's figures from logs (never re-simulates).

    Examples:

      robustrack plot results/perfect.h5                 # Fig. 3

      robustrack plot results/both_sensors.h5 results/position_only.h5 results/joint_only.h5

      robustrack plot results/gain.yaml --format pdf     # Fig. 2, the pole cloud
    """
    from robustrack.log import LogError
    from robustrack.plot import plot_files

    if fmt not in ("png", "pdf", "svg"):
        _fail(f"--format: '{fmt}' is not one of png, pdf, svg")
    try:
        written = plot_files(files, out, fmt, trial)
    except LogError as exc:
        _fail(str(exc))
    for path in written:
        out_console.print(str(path))


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option(help="output directory (logs, figures, report.md)")] = Path("results"),
    trials: Annotated[int, typer.Option(help="Monte Carlo trials per sensor case")] = 20,
    duration: Annotated[float, typer.Option(help="simulated time per run [s]")] = 100.0,
    configs: Annotated[Path, typer.Option(help="directory holding the four case files")] = Path("configs"),
) -> None:
    """Reproduce the whole paper: gain, the four studies, every figure and a claims report.

    Example: robustrack reproduce --duration 100 --trials 20   # writes results/report.md
    """
    from robustrack.reproduce import CASES
    from robustrack.reproduce import reproduce as run_all

    missing = [c for c in CASES if not (configs / f"{c}.yaml").is_file()]
    if missing:
        _fail(f"{configs}: missing case file(s) {', '.join(m + '.yaml' for m in missing)} (run from the repository)")
    try:
        report, rows = run_all(out, configs, trials, duration, say=lambda m: err_console.print(m))
    except ScenarioError as exc:
        _fail(str(exc))
    table = Table(title="the paper's claims")
    for col in ("claim", "paper", "measured", "verdict"):
        table.add_column(col)
    for row in rows:
        table.add_row(*row)
    out_console.print(table)
    out_console.print(f"report: {report}")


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
