"""``robustrack worst-case``: the worst point of the uncertainty box, its replay file and figure."""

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
    is_robustrack_yaml,
    over_seeds,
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
from robustrack.io.outpath import OutputError

#: Most points one worst-case search may evaluate.
MAX_BUDGET = 1_000_000


Budget = Annotated[
    int,
    typer.Option(
        help="points the search may evaluate (each with every seed): at least 4 per uncertain parameter (20 "
        "for the 5 of configs/robustness), at most 1000000"
    ),
]


def worst_case_command(
    scenario: Annotated[Path, typer.Argument(help="scenario YAML file with an uncertainty section")],
    metric: Annotated[
        str, typer.Option(help="per-trial metric of 'robustrack run --json' to maximise")
    ] = "tracking_error_max_after_10s_m",
    seeds: StudySeeds = 4,
    budget: Budget = 200,
    json_out: Annotated[bool, typer.Option("--json", help="print the report as JSON on stdout, nothing else")] = False,
    out: Annotated[
        Path | None, typer.Option(help="output directory [default: configs/X.yaml -> results/X_worst_case]")
    ] = None,
    duration: StudyDuration = None,
    seed: Annotated[int | None, typer.Option(help="override simulation.seed (noise seeds and the search's)")] = None,
    backend: StudyBackend = "numpy",
    scheduler: StudyScheduler = None,
    workers: StudyWorkers = None,
    certificate: Annotated[
        bool, typer.Option(help="check whether synth-gain's LMI certificate of K covers the worst case")
    ] = True,
    force: StudyForce = False,
) -> None:
    """Search the uncertainty box for the true parameters that maximise a metric (differential evolution).

    Each generation is one batched closed-loop run; the same budget of random points and the box's corners
    are evaluated beside it. Writes DIR/worst.yaml (replay: robustrack run DIR/worst.yaml), DIR/worst_case.zarr
    (every point evaluated), DIR/convergence.png and DIR/tracking.png (worst case against nominal).
    The store is written as tasks finish; after Ctrl-C the same command goes on from there.

    Run time of the defaults (--seeds 4 --budget 200, 5 parameters, 100 s: 1732 closed-loop trials),
    numpy in one process: about 15 min on 2 idle cores, 37 min with them shared (extrapolated from
    measured parts, docs/robustness.md); --duration 20 --seeds 2 --budget 100 takes about a minute.

    Examples:

      robustrack worst-case study.yaml --seeds 4 --budget 200

      robustrack worst-case study.yaml --metric torque_max_Nm --json
    """
    if not 1 <= budget <= MAX_BUDGET:  # the least budget depends on the scenario: checked below
        fail(f"--budget: {budget} is outside 1 .. {MAX_BUDGET} (at least 4 points per uncertain parameter)")
    sc = study_scenario(scenario, duration, seed)
    study_options(sc, [metric], backend, scheduler, workers)
    _check_budget(sc, budget)
    out_dir = out or outnames.study_path(scenario, "_worst_case")
    check_out_dir(out_dir, ["worst.yaml", "convergence.png", "tracking.png"], ["worst_case.zarr"])
    _check_logs(out_dir)
    args = WorstCaseArgs(scenario, metric, seeds, budget, backend, scheduler, workers, certificate, force)
    state: dict[str, Any] = {"store": out_dir / "worst_case.zarr"}
    bar, book = study_bar(scenario.stem, state)
    report = run_study(
        lambda: _worst_case(sc, args, out_dir, bar, book), scheduler, workers, state, (RuntimeError, ValueError)
    )
    _print_report(report, json_out)
    if interrupt.requested():
        interrupt.hard_exit()


@dataclass(frozen=True)
class WorstCaseArgs:
    """The worst-case command's options that shape its study (its parameters of the same names)."""

    scenario: Path
    metric: str
    seeds: int
    budget: int
    backend: str
    scheduler: str | None
    workers: int | None
    certificate: bool
    force: bool


def _check_budget(sc: Scenario, budget: int) -> None:
    from robustrack.studies.robust import population_size

    k = len(sc.uncertainty.parameters)  # type: ignore[union-attr]
    if budget < 2 * population_size(k, budget):  # two generations of at least 2 k points
        fail(
            f"--budget: {budget} points is less than two generations of the search for {k} parameters; give at "
            f"least {4 * k}"
        )


def _worst_case(sc: Scenario, args: WorstCaseArgs, out_dir: Path, bar: Any, book: Any) -> dict[str, Any]:
    """The command's work: the search into its store, then worst.yaml and the two figures; the report."""
    from robustrack.plot import figures as plot
    from robustrack.plot import robust as plot_robust

    report, worst_x = _search(sc, args, out_dir / "worst_case.zarr", bar, book)
    _write_worst_yaml(sc, worst_x, report, args.seeds, out_dir / "worst.yaml")
    plot.save_figure(plot_robust.fig_convergence(report), out_dir / "convergence.png", "png")
    _tracking_figure(sc, worst_x, out_dir)
    report["outputs"] = {
        "scenario": str(out_dir / "worst.yaml"),
        "store": str(out_dir / "worst_case.zarr"),
        "figures": [str(out_dir / "convergence.png"), str(out_dir / "tracking.png")],
    }
    return report


def _search(sc: Scenario, args: WorstCaseArgs, path: Path, bar: Any, book: Any) -> tuple[dict[str, Any], Any]:
    """Differential evolution over the box, written to the study store at ``path`` as tasks finish (a rerun
    reads them back); the report and the worst point (k,)."""

    import numpy as np

    from robustrack.studies import robust, study_store

    settings = {"metric": args.metric, "seeds": args.seeds, "budget": args.budget, "backend": args.backend}
    attrs = study_attrs("worst-case", sc, args.scenario, args.backend, settings)
    plan = robust.worst_case_plan(sc, args.budget)

    def empty() -> Any:
        return robust.worst_case_empty(sc, plan, args.metric, args.seeds, attrs)

    # The engine before the store: one that cannot be used leaves nothing on disk.
    with (
        study_executor(args.scheduler, args.workers, args.backend) as run,
        study_store.open_study(path, empty, attrs["fingerprint"], (args.metric,), args.force) as st,
    ):
        book.store = st
        with bar, interrupt.on_hard_exit(bar.stop):
            wc = robust.worst_case_search(sc, args.metric, args.seeds, args.budget, book=book, **run)
        report = robust.worst_case_report(wc)
        report["scenario"] = str(args.scenario)
        report["search"]["points_simulated"] = book.points_simulated  # this run's: the rest were read back
        worst_x = np.asarray([report["worst"]["parameters"][n] for n in wc.names])
        if args.certificate:
            report["certificate"] = robust.certificate_at(sc, worst_x, seed=sc.simulation.seed)
        # The store holds what the command fixes; this run's timing and work are on stdout only.
        stored = {k: v for k, v in report.items() if k != "history"}
        run_only = ("wall_time_s", "points_simulated")
        stored["search"] = {k: v for k, v in report["search"].items() if k not in run_only}
        robust.worst_case_finish(st, wc, jsonout.dumps(stored))
    return report, worst_x


def _print_report(report: dict[str, Any], json_out: bool) -> None:
    if json_out:
        emit(jsonout.dumps(report, indent=2) + "\n")
        return
    show(_worst_case_table(report))
    cert = report.get("certificate")
    if cert is not None:
        show(_certificate_line(cert))
    show(f"replay: robustrack run {report['outputs']['scenario']}; results: {report['outputs']['store']}")


def _certificate_line(cert: dict[str, Any]) -> str:
    """worst-case's line on the LMI certificate at the worst case (the paper's cover, or an arm's polytopic LMI)."""
    how = f"LMI {'feasible' if cert['lmi_feasible'] else 'infeasible'}"
    if "inside_cover" in cert:
        bound, side = cert["cover_bound_at_worst"], "<=" if cert["inside_cover"] else ">"
        how = f"cover bound max ||F|| = {bound:.3g} there, {side} 1; {how}"
    else:
        how = f"polytopic {how} over the samples there"
    poles = cert["poles_at_worst"]
    return (
        f"LMI certificate of K: {'covers' if cert['covered'] else 'does not cover'} the worst case ({how}); "
        f"error-dynamics poles at the worst case: slowest {poles['max_real']:.3g} 1/s, "
        f"{100 * poles['stable_fraction']:.4g} % of {cert['samples']} estimate samples stable"
    )


def _check_logs(out_dir: Path) -> None:
    from robustrack.io.log import is_log
    from robustrack.io.outpath import check as check_file

    try:
        for name in ("worst.h5", "nominal.h5"):
            check_file(out_dir / name, is_log, "log")
    except OutputError as exc:
        fail(str(exc))


def _write_worst_yaml(sc: Scenario, x: Any, report: dict[str, Any], seeds: int, path: Path) -> None:
    from robustrack.config import uncertainty
    from robustrack.io.log import write_text_atomic

    worst = uncertainty.at_scenario(sc, x, trials=seeds, seed=sc.simulation.seed)
    w = report["worst"]
    value = "failed" if w["failed"] else f"{w['metric']!r}"
    head = (
        f"# robustrack worst-case of {report['scenario']}: {report['metric']} = {value}, the mean over the\n"
        f"# {seeds} trials (seeds {sc.simulation.seed} .. {sc.simulation.seed + seeds - 1}) with the truth fixed at "
        f"uncertainty.at (found by {w['found_by']}).\n# Replay: robustrack run {path}\n"
    )
    write_text_atomic(path, head + worst.to_yaml(), is_robustrack_yaml, "study output")


def _tracking_figure(sc: Scenario, x: Any, out_dir: Path) -> None:
    """One trial (the first seed) at the worst case and at the nominal point, logged, on shared axes."""
    from robustrack.config import uncertainty
    from robustrack.io.log import read_log
    from robustrack.plot import figures as plot
    from robustrack.sim.runner import execute

    logs = []
    for name, point in (("worst", x), ("nominal", sc.uncertain_nominal())):
        path = out_dir / f"{name}.h5"
        execute(uncertainty.at_scenario(sc, point, trials=1, seed=sc.simulation.seed), path, backend="numpy", workers=1)
        logs.append(read_log(path))
    fig = plot.fig_comparison(logs)
    fig.suptitle("worst case against the nominal plant (first seed)")
    plot.save_figure(fig, out_dir / "tracking.png", "png")


def _worst_case_table(report: dict[str, Any]) -> Table:
    table = metrics_table(f"{report['scenario']}: largest {report['metric']} ({over_seeds(len(report['seeds']))})")
    rows = [("search", report["search"]), ("random", report["random"])]
    if report["corners"] is not None:
        rows.append(("corners", report["corners"]))
    rows.append(("nominal", report["nominal"]))
    table.add_column("found by", no_wrap=True)
    table.add_column("points", justify="right", no_wrap=True)
    table.add_column("metric", justify="right", no_wrap=True)
    for p in report["parameters"]:
        table.add_column(p, justify="right", no_wrap=True)
    for name, r in rows:
        value = "failed" if r["failed"] else fmt_number(r["metric"])
        points = str(r.get("points", 1))
        table.add_row(
            name + (" *" if report["worst"]["found_by"] == name else ""),
            points,
            value,
            *(fmt_number(v) for v in r["parameters"].values()),
        )
    return table
