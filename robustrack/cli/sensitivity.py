"""``robustrack sensitivity``: Sobol or Morris indices of per-trial metrics over the uncertainty box."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from robustrack.cli.common import emit, fail, fmt_number, metrics_table, show
from robustrack.cli.study import (
    StudyBackend,
    StudyDuration,
    StudyForce,
    StudyScheduler,
    StudySeeds,
    StudyWorkers,
    check_out_dir,
    run_study,
    study_attrs,
    study_bar,
    study_executor,
    study_options,
    study_scenario,
)
from robustrack.config.scenario import Scenario
from robustrack.core import interrupt
from robustrack.io import jsonout, outnames

Metrics = Annotated[
    list[str] | None,
    typer.Option(
        help="per-trial metric of 'robustrack run --json' (repeat for several) "
        "[default: tracking_error_max_after_10s_m]"
    ),
]


def sensitivity_command(
    scenario: Annotated[Path, typer.Argument(help="scenario YAML file with an uncertainty section")],
    metric: Metrics = None,
    method: Annotated[str, typer.Option(help="sobol (first-order and total indices) or morris (screening)")] = "sobol",
    n: Annotated[
        int | None,
        typer.Option(
            "--n",
            help="sobol: base sample, a power of two (n (k + 2) points); morris: trajectories "
            "(n (k + 1) points) [default: 64 sobol, 10 morris]",
        ),
    ] = None,
    seeds: StudySeeds = 4,
    json_out: Annotated[bool, typer.Option("--json", help="print the indices as JSON on stdout, nothing else")] = False,
    out: Annotated[
        Path | None, typer.Option(help="output directory [default: configs/X.yaml -> results/X_sensitivity]")
    ] = None,
    duration: StudyDuration = None,
    seed: Annotated[int | None, typer.Option(help="override simulation.seed (noise seeds and the design's)")] = None,
    backend: StudyBackend = "numpy",
    scheduler: StudyScheduler = None,
    workers: StudyWorkers = None,
    force: StudyForce = False,
) -> None:
    """Global sensitivity of closed-loop metrics to the uncertain parameters (Sobol or Morris, SALib).

    Writes DIR/sensitivity.zarr (the design, every trial's metrics, the indices) and DIR/sensitivity.png.
    The store is written as tasks finish; after Ctrl-C the same command goes on from there.

    Run time of the defaults (Sobol n = 64, 5 parameters: 448 points x 4 seeds x 100 s), numpy in one
    process: about 9 min on 2 idle cores, 26 min with them shared (extrapolated from measured parts,
    docs/robustness.md).

    Examples:

      robustrack sensitivity study.yaml --metric tracking_error_max_after_10s_m --n 64 --seeds 4

      robustrack sensitivity study.yaml --method morris --n 10 --json
    """
    metrics = list(dict.fromkeys(metric or ["tracking_error_max_after_10s_m"]))
    n = _check_design(method, n)
    sc = study_scenario(scenario, duration, seed)
    study_options(sc, metrics, backend, scheduler, workers)
    out_dir = out or outnames.study_path(scenario, "_sensitivity")
    check_out_dir(out_dir, ["sensitivity.png"], ["sensitivity.zarr"])
    args = SensitivityArgs(scenario, tuple(metrics), method, n, seeds, backend, scheduler, workers, force)
    state: dict[str, Any] = {"store": out_dir / "sensitivity.zarr"}
    bar, book = study_bar(scenario.stem, state)
    report = run_study(lambda: _sensitivity(sc, args, out_dir, bar, book), scheduler, workers, state)
    _print_report(report, json_out)
    if interrupt.requested():
        interrupt.hard_exit()


@dataclass(frozen=True)
class SensitivityArgs:
    """The sensitivity command's options that shape its study (its parameters of the same names)."""

    scenario: Path
    metrics: tuple[str, ...]
    method: str
    n: int
    seeds: int
    backend: str
    scheduler: str | None
    workers: int | None
    force: bool


def _check_design(method: str, n: int | None) -> int:
    """--n, checked for the design (its default when not given)."""
    if method not in ("sobol", "morris"):
        fail(f"--method: '{method}' is not one of sobol, morris")
    n = n if n is not None else (64 if method == "sobol" else 10)
    if method == "sobol" and (n < 2 or n & (n - 1) or n > 2**16):
        fail(f"--n: {n} must be a power of two in 2 .. 65536 for a Sobol design")
    if method == "morris" and not 2 <= n <= 10_000:
        fail(f"--n: {n} trajectories must be in 2 .. 10000")
    return n


def _sensitivity(sc: Scenario, args: SensitivityArgs, out_dir: Path, bar: Any, book: Any) -> dict[str, Any]:
    """The command's work: the design's runs into the study store (a rerun reads the finished ones back), the
    indices, the figure; the report."""

    from robustrack.plot import figures as plot
    from robustrack.plot import robust as plot_robust
    from robustrack.studies import robust, study_store

    path, metrics, method, n, seeds = out_dir / "sensitivity.zarr", args.metrics, args.method, args.n, args.seeds
    settings = {
        "metrics": list(metrics),
        "method": method,
        "n": n,
        "seeds": seeds,
        "levels": 4,
        "backend": args.backend,
    }
    attrs = study_attrs("sensitivity", sc, args.scenario, args.backend, settings)

    def empty() -> Any:
        return robust.sensitivity_empty(sc, metrics, method, n, seeds, 4, 0.95, attrs)

    # The engine before the store: one that cannot be used leaves nothing on disk.
    with (
        study_executor(args.scheduler, args.workers, args.backend) as run,
        study_store.open_study(path, empty, attrs["fingerprint"], metrics, args.force) as st,
    ):
        book.store = st
        with bar, interrupt.on_hard_exit(bar.stop):
            res = robust.sensitivity_study(sc, metrics, method, n, seeds, book=book, **run)
        robust.sensitivity_finish(st, res)
    report = robust.sensitivity_report(res)
    report["scenario"] = str(args.scenario)
    report["points_simulated"] = book.points_simulated  # this run's: the rest were read back
    plot.save_figure(plot_robust.fig_sensitivity(report), out_dir / "sensitivity.png", "png")
    report["outputs"] = {"store": str(path), "figure": str(out_dir / "sensitivity.png")}
    return report


def _print_report(report: dict[str, Any], json_out: bool) -> None:
    if json_out:
        emit(jsonout.dumps(report, indent=2) + "\n")
        return
    from robustrack.plot import labels

    show(_sensitivity_table(report))
    show(
        f"{report['points']} points x {labels.count(len(report['seeds']), 'seed')} = "
        f"{report['closed_loop_trials']} closed-loop trials ({report['points_simulated']} points simulated by "
        f"this run, the rest read back from its store) in {report['wall_time_s']:.1f} s; "
        f"results: {report['outputs']['store']}, "
        f"figure: {report['outputs']['figure']}"
    )


def _sensitivity_table(report: dict[str, Any]) -> Table:
    sobol = report["method"] == "sobol"
    conf = f"{100 * report['conf_level']:g} %"
    table = metrics_table(f"{report['scenario']}: {report['method']} indices ({conf} bootstrap half-widths)")
    cols = ("metric", "param", "S1", "+-", "ST", "+-") if sobol else ("metric", "param", "mu*", "+-", "mu", "sigma")
    keys = ("S1", "S1_conf", "ST", "ST_conf") if sobol else ("mu_star", "mu_star_conf", "mu", "sigma")
    for col in cols:
        table.add_column(col, justify="left" if col in ("metric", "param") else "right", no_wrap=True)
    for m, idx in report["indices"].items():
        for i, p in enumerate(report["parameters"]):
            table.add_row(m if i == 0 else "", p, *(fmt_number(idx[p][k]) for k in keys))
        if idx["failed_points_filled"]:
            table.add_row("", f"({idx['failed_points_filled']} failed points given the largest value)", "", "", "", "")
    return table
