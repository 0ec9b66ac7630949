"""``robustrack identify``: how much each sensor set can learn, the Cramer-Rao bound beside the filter's error."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from robustrack.cli.common import (
    check_seed,
    emit,
    err_console,
    fail,
    fmt_number,
    guarded,
    load,
    overridden,
    run_progress,
    show,
)
from robustrack.config.scenario import Scenario, ScenarioError
from robustrack.io import jsonout


def identify_command(
    scenarios: Annotated[
        list[Path] | None, typer.Argument(help="scenario YAML files (mode 'filter'); none: the paper's default")
    ] = None,
    duration: Annotated[float | None, typer.Option(help="override simulation.duration_s [s]")] = None,
    trials: Annotated[int | None, typer.Option(help="override simulation.trials")] = None,
    seed: Annotated[int | None, typer.Option(help="override simulation.seed")] = None,
    truth: Annotated[
        str | None,
        typer.Option(
            help="override simulation.truth: 'sampled' draws each trial's truth from the prior (the bound's"
            " own assumption), 'fixed' keeps the plant's"
        ),
    ] = None,
    times: Annotated[
        str | None, typer.Option(help="report times, comma-separated [s] [default: 1, 10, 100, ... and the end]")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="write the bound, RMS error and reported std over time as a Zarr store")
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the reports as JSON on stdout, nothing else")] = False,
    process_noise: Annotated[
        str,
        typer.Option(
            help="the bound's process noise: 'scenario' (the filter's model: rate noise, the parameters' random "
            "walk) or 'none' (the plant as simulated: deterministic, constant parameters)"
        ),
    ] = "scenario",
    filter_kind: Annotated[
        str | None,
        typer.Option("--filter", help="override filter.kind: ukf, srukf or ekf (each estimator against one bound)"),
    ] = None,
    backend: Annotated[str, typer.Option(help="numpy (the reference) or jax")] = "numpy",
) -> None:
    """The Cramer-Rao bound of each scenario's estimated parameters beside the filter's error.

    Linearised on the closed-loop trajectories of the trials 'robustrack run' draws (Tichavsky et al.'s
    recursion for additive Gaussian noise, the Jacobians at each trial's true state): per estimated parameter
    and at each report time, the bound's std, the filter's RMS error and its reported std (efficiency = RMS error /
    bound, honesty = reported std / RMS error); and the measurements' Fisher information about the
    parameters (its rank, condition number and unobservable directions). docs/identify.md.

    Examples:

      robustrack identify configs/both_sensors.yaml configs/joint_only.yaml configs/position_only.yaml

      robustrack identify configs/both_sensors.yaml --trials 50 --truth sampled --json --filter ekf
    """
    _check_options(seed, backend, process_noise, filter_kind)
    paths: list[Path | None] = list(scenarios) if scenarios else [None]
    sim = {"duration_s": duration, "trials": trials, "seed": seed, "truth": truth}
    loaded = [(p, _filter_scenario(p, sim, filter_kind)) for p in paths]
    at = _times(times, loaded)
    if out is not None:
        _check_out(out)
    reports, results = _identify_all(loaded, at, backend, process_noise)
    if out is not None:
        _write(out, results, loaded, {"backend": backend, "process_noise": process_noise})
    _print(reports, out, json_out)


def _identify_all(
    loaded: list[tuple[Path | None, Scenario]], at: dict[str, tuple[float, ...]], backend: str, process_noise: str
) -> tuple[list[dict[str, Any]], list[tuple[str, Any]]]:
    """Each scenario's report and result, in the given order."""
    reports, results = [], []
    for path, sc in loaded:
        name = str(path) if path is not None else "<default>"
        r = _run(sc, path, at[name], backend, process_noise)
        results.append((name, r))
        reports.append({**_report(r, sc, name, at[name]), "process_noise": process_noise})
    return reports, results


def _check_options(seed: int | None, backend: str, process_noise: str, filter_kind: str | None) -> None:
    check_seed(seed)
    if filter_kind not in (None, "ukf", "srukf", "ekf"):
        fail(f"--filter: '{filter_kind}' is not one of ukf, srukf, ekf")
    if backend not in ("numpy", "jax"):
        fail(f"--backend: '{backend}' is not one of numpy, jax")
    if process_noise not in ("scenario", "none"):
        fail(f"--process-noise: '{process_noise}' is not one of scenario, none")


def _print(reports: list[dict[str, Any]], out: Path | None, json_out: bool) -> None:
    if json_out:
        emit(jsonout.dumps(reports, indent=2) + "\n")
        return
    for rep in reports:
        show(_table(rep))
        emit(_fisher_line(rep["fisher"]) + "\n")
        emit(f"time: {rep['wall_time_s']:.3g} s, of which the bound {rep['bound_s']:.3g} s\n")
    if out is not None:
        emit(f"store: {out}\n")


def _filter_scenario(path: Path | None, given: dict[str, Any], kind: str | None) -> Scenario:
    """The scenario at ``path`` with the command line's ``simulation`` fields and filter; mode 'filter' only."""
    sc = overridden(load(path), path, **given)
    if sc.mode != "filter":
        fail(f"{path or '<default>'}: mode 'perfect' runs no filter: nothing to bound (give mode 'filter')")
    if kind is None:
        return sc
    try:
        return sc.with_overrides(filter={"kind": kind})
    except ScenarioError as exc:
        fail(str(exc).replace("<overrides>", f"{path or '<default>'} with --filter {kind}"))
        raise  # unreachable


def _times(text: str | None, loaded: list[tuple[Path | None, Scenario]]) -> dict[str, tuple[float, ...]]:
    """Each scenario's report times: ``--times`` (each within every scenario's duration), or the defaults."""
    from robustrack.studies.identify import default_times

    out = {}
    for path, sc in loaded:
        name, T = str(path) if path is not None else "<default>", sc.simulation.duration_s
        if text is None:
            out[name] = default_times(T)
            continue
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            fail(f"--times: give times in seconds separated by commas, e.g. 1,10,100 (got '{text}')")
        bad = [v for v in values if not (math.isfinite(v) and 0.0 <= v <= T)]
        if bad:
            fail(f"--times: {bad[0]:g} s is not within {name}'s duration, 0 to {T:g} s")
        out[name] = values
    return out


def _check_out(out: Path) -> None:
    """Before any simulation: a path the store may take (its folder creatable, no other study's store there)."""
    from robustrack.io.store import StoreError, check_replaceable

    try:
        check_replaceable(out, "identify")
        out.parent.mkdir(parents=True, exist_ok=True)
    except StoreError as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"{out}: cannot create its directory {out.parent} ({exc.strerror or exc})")


def _run(sc: Scenario, path: Path | None, times_s: tuple[float, ...], backend: str, process_noise: str) -> Any:
    progress, on_progress = run_progress(path.stem if path is not None else "paper", sc)

    def work() -> Any:
        from robustrack.sim.runner import unreachable_note
        from robustrack.studies.identify import identify

        note = unreachable_note(sc)
        if note is not None:
            err_console.print(note, markup=False, soft_wrap=True)
        with progress:
            return identify(sc, times_s, backend=backend, progress=on_progress, process_noise=process_noise)

    return guarded(work, lambda: "interrupted: nothing written")


def _report(r: Any, sc: Scenario, name: str, times_s: tuple[float, ...]) -> dict[str, Any]:
    from robustrack.studies.identify import report

    return report(r, sc, name, times_s)


def _write(
    out: Path, results: list[tuple[str, Any]], loaded: list[tuple[Path | None, Scenario]], options: dict[str, str]
) -> None:
    """The store at ``out``; ``options``: the run's ``backend`` and ``process_noise``."""
    from robustrack.io.store import replace_zarr, study_attrs
    from robustrack.studies.identify import dataset

    text = "\n---\n".join(sc.to_yaml() for _, sc in loaded)  # one YAML document per scenario
    attrs = study_attrs("identify", text, ", ".join(n for n, _ in results), "robustrack identify", options["backend"])
    attrs["title"] = "robustrack identify " + " ".join(Path(n).name for n, _ in results)
    attrs["process_noise"] = options["process_noise"]

    def work() -> None:
        ds = dataset(results, attrs)
        replace_zarr(out, ds, {k: {"chunks": v.shape} for k, v in ds.data_vars.items()})

    guarded(work, lambda: f"interrupted: {out} not written")


def _table(rep: dict[str, Any]) -> Table:
    t = Table(
        title=f"{rep['scenario']}: {', '.join(rep['sensors'])}, {rep['filter']} ({rep['trials']} trials, truth"
        f" {rep['truth']})"
    )
    t.caption = "bound: the linearised Cramer-Rao bound's std; RMS/bound: efficiency (1: efficient); rep/RMS: honesty"
    t.add_column("parameter", no_wrap=True)
    for col in ("t [s]", "bound", "RMS error", "reported", "RMS/bound", "rep/RMS"):
        t.add_column(col, justify="right")
    for name, p in rep["params"].items():
        for k, time_s in enumerate(rep["times_s"]):
            cells = [p[c][k] for c in ("bound_std", "rms_error", "reported_std", "efficiency", "honesty")]
            label = f"{name} [{p['unit']}]" if k == 0 else ""
            t.add_row(label, f"{time_s:g}", *(fmt_number(v) for v in cells))
    return t


def _fisher_line(f: dict[str, Any] | None) -> str:
    if f is None:
        return "Fisher information: no trial finished"
    cond = "inf" if f["condition_number"] is None else f"{f['condition_number']:.3g}"
    line = f"Fisher information of the parameters from the measurements alone: rank {f['rank']} of {f['size']}, "
    line += f"condition number {cond}"
    if f["unobservable"]:
        line += "; unobservable: " + "; ".join(f["unobservable"])
    return line + f"; weakest seen: {f['weakest']}"
