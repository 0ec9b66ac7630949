"""The ``robustrack`` command line (Typer): a thin layer over runner, gain, plot and config.

Conventions of every command: one ``error: ...`` line and exit code 2 for a
bad file, option or output path (checked before any simulation); exit 1 for
a run or synthesis that fails (every trial failed, no certified gain, a full
disk); 130 or 143 after SIGINT or SIGTERM (robustrack.core.interrupt), with one
line saying what is on disk.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich import box
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from robustrack import __version__
from robustrack.config.scenario import SEED_LIMIT, Scenario, ScenarioError, load_scenario
from robustrack.core import interrupt
from robustrack.io import jsonout, outnames
from robustrack.io.outpath import OutputError, WriteError, printable
from robustrack.sim.eta import Eta, ScheduleEta, TimeLeftColumn
from robustrack.sim.executor import WORKER_TIMEOUT_S, EngineError

T = TypeVar("T")

app = typer.Typer(
    help="Robust output-feedback tracking of a 2-DOF arm with an augmented UKF in the loop.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Help texts are shown literally: brackets ([s], [jax], [default: ...]) are not Rich markup.
    rich_markup_mode=None,
)
config_app = typer.Typer(help="Inspect scenarios.", no_args_is_help=True, rich_markup_mode=None)
app.add_typer(config_app, name="config")


class _Console(Console):
    """Rich's console, except that a reader going away (``| head``) ends the output quietly, not with exit 1."""

    def on_broken_pipe(self) -> None:
        self.quiet = True
        _quiet_stdout()


err_console = _Console(stderr=True, highlight=False)
out_console = _Console(highlight=False)
#: Tables are laid out for at least this many columns: on a narrower terminal the lines wrap, numbers stay whole.
TABLE_WIDTH = 80

EXIT_USER_ERROR = 2
EXIT_FAILED = 1


#: At most this many problems are listed in one error; the rest are counted.
MAX_PROBLEM_LINES = 10


def _fail(message: str, code: int = EXIT_USER_ERROR) -> None:
    lines = printable(message).splitlines() or [""]
    if len(lines) > MAX_PROBLEM_LINES:
        lines = [*lines[:MAX_PROBLEM_LINES], f"... and {len(lines) - MAX_PROBLEM_LINES} more problems"]
    err_console.print("error: " + "\n".join(lines), markup=False, soft_wrap=True)
    raise typer.Exit(code)


def emit(text: str) -> None:
    """Write the command's result to stdout; a reader that went away (| head) is not an error."""
    try:
        sys.stdout.write(printable(text))
        sys.stdout.flush()
    except BrokenPipeError:
        _quiet_stdout()
    except (OSError, AttributeError, ValueError) as exc:  # stdout closed, /dev/full
        _fail(f"cannot write the results to standard output ({exc}); the outputs on disk are complete", EXIT_FAILED)


def _quiet_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so that Python's final flush does not complain."""
    import os

    with contextlib.suppress(OSError, AttributeError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())


def show(renderable: Any, console: Console | None = None) -> None:
    """Print a Rich table or line to stdout (or ``console``), at least :data:`TABLE_WIDTH` wide.

    A table is never printed narrower than its own width: Rich crops a cell that does not fit (8.88e-16 read
    as 8.88e-1 in a pipe, where the console is 80 wide), so a wide table's lines wrap on the terminal instead."""
    from rich.measure import Measurement

    console = console or out_console
    try:
        # A table's cells are cropped to fit; a line of text wraps at the console's width, whole words kept.
        wide = not isinstance(renderable, str)
        natural = Measurement.get(console, console.options.update_width(100_000), renderable).maximum if wide else 0
        # Console.print clamps its width= to the console's own width: widen the console for this print only.
        saved, console._width = console._width, max(console.width, TABLE_WIDTH, natural)
        try:
            console.print(renderable, markup=False)
        finally:
            console._width = saved
    except BrokenPipeError:
        _quiet_stdout()
    except (OSError, AttributeError, ValueError) as exc:
        _fail(f"cannot write the results to standard output ({exc}); the outputs on disk are complete", EXIT_FAILED)


def _load(scenario: Path | None) -> Scenario:
    try:
        return load_scenario(scenario)
    except ScenarioError as exc:
        _fail(str(exc))
        raise  # unreachable


def _guarded(work: Callable[[], T], message: Callable[[], str], grace_s: float = interrupt.GRACE_S) -> T:
    """Run a command's work so that signals stop it (robustrack.core.interrupt) and its errors get one line each.

    ``grace_s``: how long the work may take to unwind after a signal (a cluster needs longer to shut down)."""
    interrupt.set_message(message)
    try:
        return interrupt.run_interruptible(work, grace_s=grace_s)
    except interrupt.Interrupted as exc:
        interrupt.exit_interrupted(exc)
        raise  # unreachable
    except (OutputError, ScenarioError) as exc:
        _fail(str(exc))
    except EngineError as exc:
        _fail(str(exc), exc.code)
    except WriteError as exc:
        _fail(str(exc), code=EXIT_FAILED)
    except MemoryError:
        _fail("out of memory: run fewer trials at once (robustrack sweep splits a study into tasks)", EXIT_FAILED)
    except RuntimeError as exc:
        if "worker process" not in str(exc):
            raise
        _fail(str(exc), code=EXIT_FAILED)
    raise AssertionError("unreachable")


def _version(value: bool) -> None:
    if value:
        emit(f"robustrack {__version__}\n")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="print the version and exit")
    ] = False,
) -> None:
    """Robust output-feedback tracking of a 2-DOF arm with an augmented UKF in the loop."""
    from robustrack.core import primitives

    try:  # a bad ROBUSTRACK_PRIMITIVES is a one-line error before any work
        primitives.configure()
    except ValueError as exc:
        _fail(str(exc))


def _short_exponent(text: str) -> str:
    if "e" not in text:
        return text
    mant, exp = text.split("e")
    return f"{mant}e{int(exp)}"


def fmt_number(v: Any) -> str:
    """A metric for a table: 3 significant digits in at most 8 characters ('9.93e-4', '-0.00425', '1.23e3').

    None (not computed) and non-finite values are 'n/a'.
    """
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    plain, sci = _short_exponent(f"{v:.3g}"), _short_exponent(f"{v:.2e}")
    return sci if len(sci) < len(plain) else plain


def summary_table(report: dict[str, Any]) -> Table:
    """The metrics of a run in at most 80 columns: value per metric (1 trial) or median/mean/std/worst (more)."""
    trials = report["run"]["trials"]
    table = Table(
        title=f"{report['scenario']}: {trials} trial(s), mode {report['mode']}",
        box=box.SIMPLE_HEAD,
        show_edge=False,
        pad_edge=False,
        padding=(0, 1),
        title_justify="left",
        collapse_padding=True,
    )
    cols = ("metric", "value") if trials == 1 else ("metric", "median", "mean", "std", "worst", "trial")
    for col in cols:
        table.add_column(col, justify="left" if col == "metric" else "right", no_wrap=True, overflow="fold")
    for key, s in report["summary"].items():
        if trials == 1:
            table.add_row(key, fmt_number(s["median"]))
        else:
            worst = "-" if s["worst_trial"] < 0 else str(s["worst_trial"])
            row = (fmt_number(s[k]) for k in ("median", "mean", "std", "worst"))
            table.add_row(key, *row, worst)
    return table


def _check_seed(seed: int | None, option: str = "--seed") -> None:
    if seed is not None and not 0 <= seed < SEED_LIMIT:
        _fail(f"{option}: {seed} is outside 0 .. 2^63 - 1")


def _bar(*fields: str) -> Progress:
    """A progress bar on stderr: the task's name, the bar, ``fields`` (text columns), elapsed and left time."""
    return Progress(
        TextColumn("{task.description}", markup=False),
        BarColumn(),
        *(TextColumn(f"{{task.fields[{f}]}}", markup=False) for f in fields),
        TimeElapsedColumn(),
        TimeLeftColumn(),
        console=err_console,
        transient=True,
        disable=not err_console.is_terminal,  # no bar in logs and pipes (and no stray blank line)
    )


def _progress(name: str, sc: Scenario) -> tuple[Progress, Callable[[int], None]]:
    n_records = sc.simulation.n_steps + 1
    progress = _bar("simt", "rate")
    eta = Eta(n_records)  # from the first record on: JAX's start-up and compilation are not extrapolated
    task = progress.add_task(name, total=n_records, simt="", rate="", eta=eta)

    def on_progress(done: int) -> None:
        elapsed = progress.tasks[0].elapsed or 1e-9
        eta.update(done)
        progress.update(
            task,
            completed=done,
            simt=f"t = {(done - 1) * sc.simulation.dt_s:.1f} / {sc.simulation.duration_s:g} s",
            rate=f"{sc.simulation.trials * done / n_records / elapsed:,.2f} trials/s, "
            f"{done * sc.simulation.trials / elapsed:,.0f} trial-steps/s",
        )

    return progress, on_progress


@app.command()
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
    import importlib.util

    if backend not in ("auto", "numpy", "jax"):
        _fail(f"--backend: '{backend}' is not one of auto, numpy, jax")
    if workers is not None and backend == "jax":
        _fail("--workers is a numpy option; the JAX backend splits the trials over its devices itself")
    if backend == "jax" and importlib.util.find_spec("jax") is None:  # not imported: XLA flags come first
        _fail("--backend jax needs JAX: pip install 'robustrack[jax]'")
    _check_seed(seed)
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
    log_path = None if no_log else (out or outnames.log_path(scenario))
    progress, on_progress = _progress(name, sc)
    state = {"committed": False}

    def work() -> dict[str, Any]:
        # scipy's import in the work thread: signals seen at once
        from robustrack.sim.runner import execute, large_log_warning

        warning = large_log_warning(sc, log_path)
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

    report = _guarded(work, message)
    if json_out:
        emit(jsonout.dumps(report, indent=2) + "\n")
    else:
        _print_run(report, log_path)
    if interrupt.requested():  # a signal after the work had finished: still the signal's exit code
        interrupt.hard_exit()
    r = report["run"]
    if r["trials_failed"] == r["trials"]:
        where = (
            f"; the run stopped at t = {r['stopped_early_at_s']:.2f} s, the end of the chunk in which the last "
            "trial failed"
            if r["stopped_early_at_s"]
            else ""
        )
        see = "per_trial[*].status in the JSON" if json_out else "the status above"
        _fail(f"every trial failed (see {see}){where}", code=EXIT_FAILED)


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


def _gain_table(report: dict[str, Any]) -> Table:
    import numpy as np

    from robustrack.model import control_law as control

    p, paper = report["poles"], report.get("paper")
    has_paper = paper is not None  # the paper's numbers exist for its 2-link arm only
    cert = report["certificate"]
    table = Table(title=f"gain ({report['method']['kind']}): K = [K2 K1 K0]", box=box.SIMPLE_HEAD, pad_edge=False)
    table.add_column("quantity", overflow="fold")
    table.add_column("this K", justify="right", overflow="fold")
    table.add_column("paper" if paper else "paper's K2, K1, K0", justify="right", overflow="fold")
    K = np.asarray(report["K"])
    m = K.shape[0]
    Kp = control.paper_gain(m)
    for b, name in enumerate(("K2", "K1", "K0")):
        blk = K[:, m * b : m * (b + 1)]
        table.add_row(
            f"{name} (one row per line)" if m != 2 else f"{name} (k11 k12 k21 k22)",
            _block_text(blk, "{:.4f}"),
            _block_text(Kp[:, m * b : m * (b + 1)], "{:.4g}"),
        )
    table.add_row(
        "LMI (15) certificate",
        f"{'feasible' if cert['feasible'] else 'NOT feasible'}, margin {fmt_number(cert['margin'])}",
        "feasible" if has_paper else "",
    )
    if "max_certified_decay" in cert:
        table.add_row("max certified decay [1/s]", fmt_number(cert["max_certified_decay"]), "")
    paper = paper or {"slowest": None, "fastest": None, "min_damping": None, "nominal": []}
    table.add_row("slowest pole [1/s]", fmt_number(p["slowest"]), fmt_number(paper["slowest"]))
    table.add_row("fastest pole [1/s]", fmt_number(p["fastest"]), fmt_number(paper["fastest"]))
    table.add_row("min damping [-]", fmt_number(p["min_damping"]), fmt_number(paper["min_damping"]))
    table.add_row("samples stable", f"{100 * p['stable_fraction']:.2f} %", "100 %" if has_paper else "")
    nominal = sorted({round(re, 4) for re, _ in p["nominal"]})
    table.add_row(
        "nominal poles (real parts)",
        ", ".join(f"{v:.4g}" for v in nominal),
        ", ".join(f"{v:.4g}" for v in paper["nominal"]),
    )
    if "poles_random_q1" in report:
        q = report["poles_random_q1"]
        table.add_row(
            "at random q1: slowest / min damping", f"{fmt_number(q['slowest'])} / {fmt_number(q['min_damping'])}", ""
        )
    c = report["cover"]
    table.add_row(
        "cover",
        f"{c['method']}: coverage {c['coverage']:.4f}, sigma_min ratio {c['singular_margin']:.3f}",
        "not stated" if has_paper else "",
    )
    return table


def _block_text(block: Any, fmt: str) -> str:
    """A gain block (m, m) for a table cell: a 2x2 on one line (k11 k12 k21 k22); larger ones one row per line,
    the numbers right-aligned in columns (a 3x3 on one line wraps its rows into each other)."""
    cells = [[fmt.format(v) for v in row] for row in block.tolist()]
    if len(cells) == 2:
        return " ".join(c for row in cells for c in row)
    width = max(len(c) for row in cells for c in row)
    return "\n".join(" ".join(c.rjust(width) for c in row) for row in cells)


def _check_gain_options(
    samples: int,
    seed: int,
    decay: float,
    max_pole: float | None,
    min_damping: float | None,
    objective: str,
    structure: str,
) -> None:
    if objective not in ("min-gain", "feasibility"):
        _fail(f"--objective: '{objective}' is not one of min-gain, feasibility")
    if structure not in ("isotropic", "full"):
        _fail(f"--structure: '{structure}' is not one of isotropic, full")
    if not 10 <= samples <= 1_000_000:
        _fail(f"--samples: {samples} is outside 10 .. 1000000 (10 or more span a hull in 4 dimensions)")
    _check_seed(seed)
    if not (math.isfinite(decay) and 0.0 <= decay <= 10.0):
        _fail(f"--decay: {decay} must be a number in 0 .. 10 [1/s] (a decay rate: A + B K + decay I stable)")
    if max_pole is not None and not (math.isfinite(max_pole) and 0.0 < max_pole <= 1e4):
        _fail(f"--max-pole: {max_pole} must be a number in (0, 10000] [1/s]")
    if max_pole is not None and max_pole <= decay:
        _fail(f"--max-pole: {max_pole} must exceed --decay {decay} (no pole can lie in that region)")
    if min_damping is not None and not (math.isfinite(min_damping) and 0.0 < min_damping < 1.0):
        _fail(f"--min-damping: {min_damping} must be a damping ratio strictly between 0 and 1")


def _check_out(check: str | None, out: Path | None, scenario: Path | None) -> Path:
    """The gain file to write: --out, else :func:`robustrack.io.outnames.gain_path` (--check never the synthesis's)."""
    from robustrack.io.log import is_gain_file

    if out is not None:
        return out
    default = outnames.gain_path(scenario, check)
    if check is None:
        return default
    if default.is_file() and is_gain_file(default) and "kind: synthesised" in default.read_text(errors="replace"):
        _fail(f"{default} holds a synthesised gain; --check does not replace it unless --out names it")
    return default


@app.command("synth-gain")
def synth_gain(
    scenario: Annotated[Path | None, typer.Argument(help="scenario YAML (its priors set the ranges)")] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            help="gain file to write (YAML); the pole cloud goes beside it [default: results/gain.yaml; with "
            "--check: results/paper_gain.yaml or results/<FILE>_check.yaml; for a SCENARIO the same names after "
            "'<SCENARIO>_', e.g. results/three_link_gain.yaml for configs/three_link.yaml]"
        ),
    ] = None,
    samples: Annotated[int, typer.Option(help="Monte Carlo samples of the uncertain input matrix, 10 .. 1e6")] = 10_000,
    seed: Annotated[int, typer.Option(help="seed of the samples")] = 0,
    decay: Annotated[
        float | None,
        typer.Option(
            help="decay rate alpha: A + B K + alpha I stable, 0 .. 10 [1/s] [default: 0.25; 0.1 for an arm section]"
        ),
    ] = None,
    objective: Annotated[str, typer.Option(help="min-gain or feasibility")] = "min-gain",
    structure: Annotated[str, typer.Option(help="isotropic (2x2 blocks multiples of I) or full")] = "isotropic",
    polytopic: Annotated[
        bool, typer.Option("--polytopic/--norm-bounded", help="common S over the hull vertices, or LMI (15)'s cover")
    ] = True,
    max_pole: Annotated[float | None, typer.Option(help="pole-magnitude bound |s| < r [1/s]")] = None,
    min_damping: Annotated[float | None, typer.Option(help="damping-sector bound zeta, 0 < zeta < 1 [-]")] = None,
    check: Annotated[str | None, typer.Option(help="only certify a K: 'paper' or a gain FILE")] = None,
    box_pct: Annotated[
        float | None,
        typer.Option(
            help="estimates uniform in the true parameters +- this many percent, 0 < PCT < 100 [default: the "
            "prior mean +- prior std]"
        ),
    ] = None,
    allow_uncertified: Annotated[
        bool,
        typer.Option(
            "--allow-uncertified",
            help="write the gain file even when LMI (15) does not certify K or a sample is unstable",
        ),
    ] = False,
    json_out: Annotated[bool, typer.Option("--json", help="print the report as JSON on stdout, nothing else")] = False,
) -> None:
    """Synthesise the robust gain K from LMI (15), or certify one, with the Monte Carlo pole cloud (Fig. 2).

    A gain file is written only for a K that LMI (15) certifies and that
    stabilises every sample (exit 1 otherwise, unless --allow-uncertified).

    Examples:

      robustrack synth-gain                         # default: min-gain, decay 0.25, polytopic

      robustrack synth-gain --check paper           # certify the paper's K -> results/paper_gain.yaml

      robustrack synth-gain --norm-bounded --decay 0.2 --out results/nb.yaml
    """
    if decay is not None:
        _check_gain_options(samples, seed, decay, max_pole, min_damping, objective, structure)
    if out is not None and out.suffix not in (".yaml", ".yml"):
        _fail(f"--out: {printable(out)}: a gain file is YAML; give a name ending in .yaml (the pole cloud goes beside)")
    written: list[Path] = []
    paths: dict[str, Path] = {}

    def work() -> dict[str, Any]:
        # Everything slow (cvxpy's import, the synthesis) in the work thread: a signal is seen at once.
        import numpy as np

        from robustrack.config.scenario import load_gain_file
        from robustrack.control import gain
        from robustrack.io.log import is_gain_file, is_log, write_gain_file, write_pole_cloud
        from robustrack.io.outpath import check as check_path
        from robustrack.model import control_law as control

        sc = _load(scenario)
        form = sc.spec().form
        decay_s = decay if decay is not None else (gain.CHAIN_DECAY if form == "chain" else 0.25)
        _check_gain_options(samples, seed, decay_s, max_pole, min_damping, objective, structure)
        if box_pct is not None and not (math.isfinite(box_pct) and 0.0 < box_pct < 100.0):
            _fail(f"--box-pct: {box_pct} must be a percentage strictly between 0 and 100")
        n_task = 3 if sc.n_joints == 3 else 2
        given = None
        if check == "paper":
            given = control.paper_gain(n_task)
        elif check is not None:
            try:
                given = np.asarray(load_gain_file(Path(check))["K"])
            except ValueError as exc:
                _fail(f"--check: {exc}")
        gain_path = paths["out"] = _check_out(check, out, scenario)
        poles_path = paths["poles"] = gain_path.with_name(gain_path.stem + ".poles.h5")
        # Both outputs checked before the synthesis; written (locked partial, rename) only when certified.
        check_path(gain_path, is_gain_file, "gain file")
        check_path(poles_path, is_log, "pole-cloud file")
        opts = gain.SynthesisOptions(
            objective=objective,  # type: ignore[arg-type]
            decay=decay_s,
            structure=structure,  # type: ignore[arg-type]
            polytopic=polytopic,
            max_pole_magnitude=max_pole,
            min_damping=min_damping,
        )
        try:
            if given is not None and given.shape != (n_task, 3 * n_task):
                _fail(f"--check: K is {given.shape[0]}x{given.shape[1]}; this arm needs {n_task}x{3 * n_task}")
            design = gain.design if form == "paper" else gain.design_for_scenario_arm
            report, poles = design(sc, samples, seed, opts, given_K=given, box_pct=box_pct)
        except gain.CoverError as exc:
            _fail(f"uncertainty cover: {exc}", code=EXIT_FAILED)
        except gain.LMIError as exc:
            _fail(f"{exc} No gain file was written.", code=EXIT_FAILED)
        if check is not None:
            report["method"]["source"] = check
        reason = gain.uncertified_reason(report)
        report["certified"] = reason is None
        report["uncertified_reason"] = reason
        if reason is not None and not allow_uncertified:
            _fail(f"{reason}; no gain file was written (--allow-uncertified writes it anyway)", code=EXIT_FAILED)
        report["pole_cloud_file"] = poles_path.name
        write_pole_cloud(poles_path, poles, report)
        written.append(poles_path)
        write_gain_file(gain_path, report)
        written.append(gain_path)
        return report

    def message() -> str:
        if not written:
            return "interrupted: no gain file written"
        done = ", ".join(map(str, written))
        return f"interrupted: written {done}" + ("" if paths.get("out") in written else "; no gain file")

    report = _guarded(work, message)
    out, poles_path = paths["out"], paths["poles"]
    if json_out:
        emit(jsonout.dumps(report, indent=2) + "\n")
    else:
        show(_gain_table(report))
        show(
            f"sampling + synthesis {report['time_s']['sampling_and_synthesis']:.2f} s, total "
            f"{report['time_s']['total']:.2f} s; gain file {out}; pole cloud {poles_path}"
        )
    if not report["certified"]:
        err_console.print(f"warning: {report['uncertified_reason']} (written because of --allow-uncertified)")
    if interrupt.requested():
        interrupt.hard_exit()


@app.command()
def plot(
    files: Annotated[
        list[Path],
        typer.Argument(
            help="HDF5 logs of 'run', gain files or .poles.h5 of 'synth-gain', sweep stores, worst-case or "
            "sensitivity stores"
        ),
    ],
    out: Annotated[Path, typer.Option(help="directory for the figures")] = Path("results/figures"),
    fmt: Annotated[str, typer.Option("--format", help="png, pdf or svg (pdf, svg: vector, for a paper)")] = "png",
    dpi: Annotated[int, typer.Option(min=50, max=2400, help="dots per inch of a png (pdf, svg: vector)")] = 300,
    trial: Annotated[int, typer.Option(help="trial shown in the single-trial figures")] = 0,
    metric: Annotated[
        str | None, typer.Option(help="sweep stores: the metric to draw [default: tracking errors]")
    ] = None,
    x: Annotated[str | None, typer.Option(help="sweep stores: the axis on x [default: the finest numeric one]")] = None,
    hue: Annotated[str | None, typer.Option(help="sweep stores: one line per value of this axis")] = None,
) -> None:
    """Make the paper's figures from logs, and a sweep's from its store (never re-simulates).

    Examples:

      robustrack plot results/perfect.h5                 # Fig. 3

      robustrack plot results/both_sensors.h5 results/position_only.h5 results/joint_only.h5

      robustrack plot results/gain.yaml --format pdf     # Fig. 2, the pole cloud

      robustrack plot results/noise.zarr                 # a sweep: metric against its axes

      robustrack plot DIR/worst_case.zarr --format pdf --out DIR   # a study's figure, redrawn
    """
    if fmt not in ("png", "pdf", "svg"):
        _fail(f"--format: '{fmt}' is not one of png, pdf, svg")
    written: list[Path] = []

    def work() -> list[Path]:
        from robustrack.io.log import LogError
        from robustrack.plot.figures import plot_files  # matplotlib's import in the work thread: signals seen at once

        try:
            return plot_files(
                files, out, fmt, trial, written=written, sweep_options={"metric": metric, "x": x, "hue": hue}, dpi=dpi
            )
        except LogError as exc:
            _fail(str(exc))
            raise  # unreachable

    def message() -> str:
        return (
            f"interrupted: {len(written)} figure(s) written to {out}" if written else "interrupted: no figure written"
        )

    for path in _guarded(work, message):
        show(str(path))
    if interrupt.requested():
        interrupt.hard_exit()


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option(help="output directory (logs, figures, report.md)")] = outnames.REPRODUCTION,
    trials: Annotated[int, typer.Option(min=1, max=100_000, help="Monte Carlo trials per sensor case")] = 20,
    duration: Annotated[float, typer.Option(help="simulated time per run [s]")] = 100.0,
    configs: Annotated[Path, typer.Option(help="directory holding the four case files")] = Path("configs"),
    backend: Annotated[str, typer.Option(help="auto, numpy or jax, as for 'run'")] = "auto",
    samples: Annotated[
        int, typer.Option(help="Monte Carlo samples of the uncertain input matrix for both gains, 10 .. 1e6")
    ] = 10_000,
    force: Annotated[
        bool, typer.Option("--force", help="replace the files of an earlier reproduction in --out")
    ] = False,
) -> None:
    """Reproduce the whole paper: gain, the four studies, every figure and a claims report.

    It never replaces a file already in --out without --force (a second reproduction is refused at once).

    Example: robustrack reproduce --duration 100 --trials 20   # writes results/reproduction/report.md
    """
    if backend not in ("auto", "numpy", "jax"):
        _fail(f"--backend: '{backend}' is not one of auto, numpy, jax")
    if not (math.isfinite(duration) and 0 < duration <= 1e6):
        _fail(f"--duration: {duration} must be a number of seconds in (0, 1e6]")
    if not configs.is_dir():
        _fail(f"--configs: {printable(configs)} is not a directory (it holds the four case files)")
    if not 10 <= samples <= 1_000_000:
        _fail(f"--samples: {samples} is outside 10 .. 1000000 (10 or more span a hull in 4 dimensions)")
    done: list[Path] = []

    def work() -> tuple[Path, list[tuple[str, ...]]]:
        from robustrack.studies.reproduce import CASES
        from robustrack.studies.reproduce import reproduce as run_all

        missing = [c for c in CASES if not (configs / f"{c}.yaml").is_file()]
        if missing:
            names = ", ".join(m + ".yaml" for m in missing)
            _fail(f"{printable(configs)}: missing case file(s) {names} (run from the repository)")
        return run_all(
            out,
            configs,
            trials,
            duration,
            say=lambda m: err_console.print(m, markup=False),
            done=done,
            backend=backend,
            force=force,
            samples=samples,
        )

    def message() -> str:
        if not done:
            return "interrupted: no output complete"
        return "interrupted: complete outputs: " + ", ".join(str(p) for p in done) + "; report.md not written"

    report, rows = _guarded(work, message)
    table = Table(title="the paper's claims", box=box.SIMPLE_HEAD, pad_edge=False)
    for col in ("claim", "paper", "measured", "verdict (criterion)"):
        table.add_column(col, overflow="fold")
    for row in rows:
        table.add_row(*row)
    show(table)
    show(f"report: {report}")
    if interrupt.requested():
        interrupt.hard_exit()


@app.command("sweep")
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
    import shlex

    from robustrack.io.store import StoreError
    from robustrack.studies import sweep as sw

    if backend not in ("numpy", "jax"):
        _fail(f"--backend: '{backend}' is not one of numpy, jax")
    if cluster not in (None, "slurm", "pbs"):
        _fail(f"--cluster: '{cluster}' is not one of slurm, pbs")
    if scheduler and cluster:
        _fail("--scheduler and --cluster exclude each other: give one")
    if cluster is not None:
        _prepare_cluster(cluster)
    try:
        resolved = sw.load_sweep(file)
    except ScenarioError as exc:
        _fail(str(exc))
    if point is not None:
        if not 0 <= point < len(resolved.points):
            _fail(f"--point: {point} is outside 0 .. {len(resolved.points) - 1}")
        emit(sw.point_yaml(resolved, point))
        return
    store = out or outnames.study_path(file, ".zarr")
    env: dict[str, str] = {}
    if backend == "jax" and scheduler is None and cluster is None:
        # JAX splits a task's trials over its XLA devices itself: by default one local worker with one device
        # per core (one JAX start-up and compilation, the batch's layout), or the cores shared by --workers.
        import os

        cores = os.cpu_count() or 1
        workers = workers or 1
        # robustrack.sim.backend_jax.setup turns this into the XLA flag, where the installed jaxlib knows it.
        env = {"ROBUSTRACK_JAX_HOST_DEVICES": str(max(1, cores // workers))}
    bar = _bar("points", "rate")
    task = bar.add_task(file.stem, total=resolved.trial_steps, points="", rate="", eta=None)
    state: dict[str, Any] = {"prog": None, "where": "", "workers": 1}

    def on_progress(prog: Any) -> None:
        state["prog"] = prog
        eta = bar.tasks[0].fields["eta"]
        if eta is None:  # the first call: the tasks are being handed out to the workers
            eta = ScheduleEta([(0, n) for n in prog.task_steps], state["workers"])
            eta.begin()
        eta.sync(prog.finished)
        elapsed = bar.tasks[0].elapsed or 1e-9
        bar.update(
            task,
            completed=prog.trial_steps_done,
            points=f"{prog.points_done}/{prog.points_total} points",
            rate=f"{prog.trials_done / elapsed:,.1f} trials/s",
            eta=eta,
        )

    def work() -> Any:
        from robustrack.sim.executor import dask_executor

        # The store first: a wrong --out fails before any cluster starts, and a finished sweep needs none.
        st = sw.open_for_run(resolved, store, force, shlex.join(["robustrack", *sys.argv[1:]]), backend)
        if len(st.done_points()) == len(resolved.points):
            state["where"] = "nothing left to compute"
            return sw.run_sweep(resolved, st, None, backend=backend, progress=on_progress)
        with contextlib.ExitStack() as stack:
            stack.callback(st.lock.discard)
            try:
                dask = stack.enter_context(
                    dask_executor(scheduler, cluster, workers, dashboard, env, worker_timeout, say=_say)
                )
            except (EngineError, interrupt.Interrupted):
                sw.discard_if_empty(st)  # nothing computed: no empty store left behind
                raise
            state["where"], state["workers"] = dask.where, dask.workers
            with bar, interrupt.on_hard_exit(bar.stop):
                return sw.run_sweep(
                    resolved,
                    st,
                    dask.executor,
                    backend=backend,
                    log_dir=logs,
                    progress=on_progress,
                    workers=dask.workers,
                    stop_event=dask.stop_event,
                )

    def message() -> str:
        prog = state["prog"]
        if prog is None:
            return "interrupted: no point done"
        return (
            f"interrupted: {prog.points_done} of {prog.points_total} points done and kept in {store}; "
            "run the same command again to compute the rest"
        )

    try:
        prog = _guarded_long(work, message)
    except StoreError as exc:
        _fail(str(exc))
    failed = len(prog.failed_points)
    if state["where"] == "nothing left to compute":
        show(f"all {prog.points_total} points were already done in {store}")
    else:
        show(
            f"{prog.points_done} of {prog.points_total} points done ({failed} failed) on {state['where']}; "
            f"results: {store} (xarray.open_zarr or robustrack.studies.sweep.open_store)"
        )
        if backend == "jax" and prog.tasks:
            compiled = sum(1 for _, _, c, _ in prog.tasks if c > 1.0)
            workers_seen = len({w for w, _, _, _ in prog.tasks})
            on = f"{workers_seen} worker{'s' * (workers_seen > 1)}"
            show(f"JAX: {compiled} of {len(prog.tasks)} tasks compiled or loaded a program, on {on}")
    if failed:
        err_console.print(f"failed points: {prog.failed_points[:20]}{' ...' * (failed > 20)}", markup=False)
    if interrupt.requested():
        interrupt.hard_exit()


def _guarded_long(work: Callable[[], T], message: Callable[[], str]) -> T:
    """:func:`_guarded` with the grace a cluster needs to shut down (about 2 s for a local Dask cluster)."""
    return _guarded(work, message, grace_s=SWEEP_GRACE_S)


SWEEP_GRACE_S = 5.0


def _say(line: str) -> None:
    err_console.print(line, markup=False)


def _prepare_cluster(kind: str) -> None:
    """``--cluster``: its submit command on PATH, and dask-jobqueue imported here, in the main thread
    (robustrack.sim.executor.import_jobqueue: it sets a signal handler when imported), before the work thread."""
    from robustrack.sim import executor

    try:
        executor.check_cluster(kind)
        executor.import_jobqueue()
    except EngineError as exc:
        _fail(str(exc), exc.code)


# --- studies of the uncertainty box -----------------------------------------------------------------------


def _study_scenario(scenario: Path, duration: float | None, seed: int | None) -> Scenario:
    """The scenario of a study, with its overrides; one line and exit 2 without an uncertainty section."""
    _check_seed(seed)
    sc = _load(scenario)
    overrides = {k: v for k, v in {"duration_s": duration, "seed": seed}.items() if v is not None}
    if overrides:
        try:
            sc = sc.with_overrides(simulation=overrides)
        except ScenarioError as exc:
            _fail(str(exc).replace("<overrides>", f"{scenario} with command-line overrides"))
    if sc.uncertainty is None:
        _fail(
            f"{scenario}: has no uncertainty section; add 'uncertainty: parameters:' listing the true parameters "
            "that vary and their ranges (docs/robustness.md)"
        )
    return sc


def _study_options(sc: Scenario, metrics: list[str], backend: str, scheduler: str | None, workers: int | None) -> None:
    import importlib.util

    from robustrack.studies.robust import check_metric

    if backend not in ("numpy", "jax"):
        _fail(f"--backend: '{backend}' is not one of numpy, jax")
    if backend == "jax" and importlib.util.find_spec("jax") is None:
        _fail("--backend jax needs JAX: pip install 'robustrack[jax]'")
    if scheduler is not None and workers is not None:
        _fail("--scheduler and --workers exclude each other: a running cluster has its own workers")
    if scheduler is not None and not scheduler.strip():
        _fail("--scheduler: give the address of a running Dask scheduler, e.g. tcp://127.0.0.1:8786")
    for m in metrics:
        why = check_metric(sc, m)
        if why is not None:
            _fail(f"--metric: {why}")


@contextlib.contextmanager
def _study_executor(scheduler: str | None, workers: int | None, backend: str) -> Any:
    """A study's run options: this process, or a Dask run (``--scheduler``'s cluster or a local one of
    ``--workers`` processes) with its executor, threads and stop event."""
    if scheduler is None and workers is None:
        yield {"backend": backend}
        return
    from robustrack.sim.executor import dask_executor

    with dask_executor(scheduler, None, workers) as dask:
        yield {"backend": backend, "executor": dask.executor, "workers": dask.workers, "stop_event": dask.stop_event}


#: Most points one worst-case search may evaluate.
MAX_BUDGET = 1_000_000
#: Options sensitivity and worst-case share.
StudyForce = Annotated[
    bool, typer.Option("--force", help="replace a store that holds another study's results (other options)")
]
StudySeeds = Annotated[int, typer.Option(min=1, max=4096, help="noise seeds per point, the same for every point")]
StudyWorkers = Annotated[
    int | None, typer.Option(min=1, max=4096, help="run on a local Dask cluster of this many processes")
]


def _check_out_dir(out: Path, files: list[str], stores: list[str]) -> None:
    from robustrack.io.outpath import check as check_file
    from robustrack.io.store import StoreError, check_study
    from robustrack.plot.figures import _is_figure

    if out.exists() and not out.is_dir():
        _fail(f"--out: {out} is a file; give a directory for the study's outputs")
    try:
        for name in stores:
            check_study(out / name)
        for name in files:
            check_file(out / name, _is_figure if name.endswith(".png") else _is_robustrack_yaml, "study output")
    except (StoreError, OutputError) as exc:
        _fail(str(exc))


def _over_seeds(k: int) -> str:
    return "one noise seed" if k == 1 else f"mean over {k} noise seeds"


def _is_robustrack_yaml(path: Path) -> bool:
    try:
        return path.read_text(errors="replace").startswith("# robustrack")
    except OSError:
        return False


def _run_study(work: Callable[[], T], distributed: bool, state: dict[str, Any]) -> T:
    """Run a study's ``work``; interrupted, say what its store keeps (``state``: 'book', 'store')."""

    def message() -> str:
        book = state.get("book")
        if book is None or not book.points_done:
            return "interrupted: no point done"
        return (
            f"interrupted: {book.points_done} of {book.points_total} points done and kept in {state['store']}; "
            "run the same command again to go on from there"
        )

    return _guarded_long(work, message) if distributed else _guarded(work, message)


def _study_bar(name: str, state: dict[str, Any]) -> tuple[Progress, Any]:
    """A study's progress bar (points, the search's generation, the worst value so far, time left) and its book."""
    from robustrack.studies.robust import FAILED_VALUE, Book

    bar = _bar("points", "worst")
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


@app.command("sensitivity")
def sensitivity_command(
    scenario: Annotated[Path, typer.Argument(help="scenario YAML file with an uncertainty section")],
    metric: Annotated[
        list[str] | None,
        typer.Option(
            help="per-trial metric of 'robustrack run --json' (repeat for several) "
            "[default: tracking_error_max_after_10s_m]"
        ),
    ] = None,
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
    duration: Annotated[float | None, typer.Option(help="override simulation.duration_s [s]")] = None,
    seed: Annotated[int | None, typer.Option(help="override simulation.seed (noise seeds and the design's)")] = None,
    backend: Annotated[str, typer.Option(help="numpy or jax")] = "numpy",
    scheduler: Annotated[str | None, typer.Option(help="address of a running Dask scheduler")] = None,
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
    import shlex

    metrics = list(dict.fromkeys(metric or ["tracking_error_max_after_10s_m"]))
    if method not in ("sobol", "morris"):
        _fail(f"--method: '{method}' is not one of sobol, morris")
    n = n if n is not None else (64 if method == "sobol" else 10)
    if method == "sobol" and (n < 2 or n & (n - 1) or n > 2**16):
        _fail(f"--n: {n} must be a power of two in 2 .. 65536 for a Sobol design")
    if method == "morris" and not 2 <= n <= 10_000:
        _fail(f"--n: {n} trajectories must be in 2 .. 10000")
    sc = _study_scenario(scenario, duration, seed)
    _study_options(sc, metrics, backend, scheduler, workers)
    out_dir = out or outnames.study_path(scenario, "_sensitivity")
    _check_out_dir(out_dir, ["sensitivity.png"], ["sensitivity.zarr"])
    command = shlex.join(["robustrack", *sys.argv[1:]])

    path = out_dir / "sensitivity.zarr"
    state: dict[str, Any] = {"store": path}
    bar, book = _study_bar(scenario.stem, state)

    def work() -> dict[str, Any]:
        from robustrack.io import store
        from robustrack.plot import figures as plot
        from robustrack.plot import robust as plot_robust
        from robustrack.studies import robust, study_store

        settings = {"metrics": metrics, "method": method, "n": n, "seeds": seeds, "levels": 4, "backend": backend}
        attrs = store.study_attrs("sensitivity", sc.to_yaml(), str(scenario), command, backend)
        attrs["fingerprint"] = study_store.fingerprint("sensitivity", sc.to_yaml(), settings)
        attrs["settings_json"] = json.dumps(settings, sort_keys=True)

        def empty() -> Any:
            return robust.sensitivity_empty(sc, tuple(metrics), method, n, seeds, 4, 0.95, attrs)

        # The engine before the store: one that cannot be used leaves nothing on disk.
        with (
            _study_executor(scheduler, workers, backend) as run,
            study_store.open_study(path, empty, attrs["fingerprint"], tuple(metrics), force) as st,
        ):
            book.store = st
            with bar, interrupt.on_hard_exit(bar.stop):
                res = robust.sensitivity_study(sc, tuple(metrics), method, n, seeds, book=book, **run)
            robust.sensitivity_finish(st, res)
        report = robust.sensitivity_report(res)
        report["scenario"] = str(scenario)
        report["points_simulated"] = book.points_simulated  # this run's: the rest were read back
        plot.save_figure(plot_robust.fig_sensitivity(report), out_dir / "sensitivity.png", "png")
        report["outputs"] = {"store": str(path), "figure": str(out_dir / "sensitivity.png")}
        return report

    try:
        report = _run_study(work, scheduler is not None or workers is not None, state)
    except typer.Exit:  # a RuntimeError too: the one line is printed already
        raise
    except RuntimeError as exc:
        _fail(str(exc), code=EXIT_FAILED)
    if json_out:
        emit(jsonout.dumps(report, indent=2) + "\n")
    else:
        from robustrack.plot import labels

        show(_sensitivity_table(report))
        show(
            f"{report['points']} points x {labels.count(len(report['seeds']), 'seed')} = "
            f"{report['closed_loop_trials']} closed-loop trials ({report['points_simulated']} points simulated by "
            f"this run, the rest read back from its store) in {report['wall_time_s']:.1f} s; "
            f"results: {report['outputs']['store']}, "
            f"figure: {report['outputs']['figure']}"
        )
    if interrupt.requested():
        interrupt.hard_exit()


@app.command("worst-case")
def worst_case_command(
    scenario: Annotated[Path, typer.Argument(help="scenario YAML file with an uncertainty section")],
    metric: Annotated[
        str, typer.Option(help="per-trial metric of 'robustrack run --json' to maximise")
    ] = "tracking_error_max_after_10s_m",
    seeds: StudySeeds = 4,
    budget: Annotated[
        int,
        typer.Option(
            help="points the search may evaluate (each with every seed): at least 4 per uncertain parameter (20 "
            "for the 5 of configs/robustness), at most 1000000"
        ),
    ] = 200,
    json_out: Annotated[bool, typer.Option("--json", help="print the report as JSON on stdout, nothing else")] = False,
    out: Annotated[
        Path | None, typer.Option(help="output directory [default: configs/X.yaml -> results/X_worst_case]")
    ] = None,
    duration: Annotated[float | None, typer.Option(help="override simulation.duration_s [s]")] = None,
    seed: Annotated[int | None, typer.Option(help="override simulation.seed (noise seeds and the search's)")] = None,
    backend: Annotated[str, typer.Option(help="numpy or jax")] = "numpy",
    scheduler: Annotated[str | None, typer.Option(help="address of a running Dask scheduler")] = None,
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
    import shlex

    import numpy as np

    from robustrack.studies.robust import population_size

    if not 1 <= budget <= MAX_BUDGET:  # the least budget depends on the scenario: checked below
        _fail(f"--budget: {budget} is outside 1 .. {MAX_BUDGET} (at least 4 points per uncertain parameter)")
    sc = _study_scenario(scenario, duration, seed)
    _study_options(sc, [metric], backend, scheduler, workers)
    k = len(sc.uncertainty.parameters)  # type: ignore[union-attr]
    if budget < 2 * population_size(k, budget):  # two generations of at least 2 k points
        _fail(
            f"--budget: {budget} points is less than two generations of the search for {k} parameters; give at "
            f"least {4 * k}"
        )
    out_dir = out or outnames.study_path(scenario, "_worst_case")
    files = ["worst.yaml", "convergence.png", "tracking.png"]
    _check_out_dir(out_dir, files, ["worst_case.zarr"])
    _check_logs(out_dir)
    command = shlex.join(["robustrack", *sys.argv[1:]])

    path = out_dir / "worst_case.zarr"
    state: dict[str, Any] = {"store": path}
    bar, book = _study_bar(scenario.stem, state)

    def work() -> dict[str, Any]:
        from robustrack.io import store
        from robustrack.plot import figures as plot
        from robustrack.plot import robust as plot_robust
        from robustrack.studies import robust, study_store

        settings = {"metric": metric, "seeds": seeds, "budget": budget, "backend": backend}
        attrs = store.study_attrs("worst-case", sc.to_yaml(), str(scenario), command, backend)
        attrs["fingerprint"] = study_store.fingerprint("worst-case", sc.to_yaml(), settings)
        attrs["settings_json"] = json.dumps(settings, sort_keys=True)
        plan = robust.worst_case_plan(sc, budget)

        def empty() -> Any:
            return robust.worst_case_empty(sc, plan, metric, seeds, attrs)

        # The engine before the store: one that cannot be used leaves nothing on disk.
        with (
            _study_executor(scheduler, workers, backend) as run,
            study_store.open_study(path, empty, attrs["fingerprint"], (metric,), force) as st,
        ):
            book.store = st
            with bar, interrupt.on_hard_exit(bar.stop):
                wc = robust.worst_case_search(sc, metric, seeds, budget, book=book, **run)
            report = robust.worst_case_report(wc)
            report["scenario"] = str(scenario)
            report["search"]["points_simulated"] = book.points_simulated  # this run's: the rest were read back
            worst_x = np.asarray([report["worst"]["parameters"][n] for n in wc.names])
            if certificate:
                report["certificate"] = robust.certificate_at(sc, worst_x, seed=sc.simulation.seed)
            # The store holds what the command fixes; this run's timing and work are on stdout only.
            stored = {k: v for k, v in report.items() if k != "history"}
            run_only = ("wall_time_s", "points_simulated")
            stored["search"] = {k: v for k, v in report["search"].items() if k not in run_only}
            robust.worst_case_finish(st, wc, jsonout.dumps(stored))
        _write_worst_yaml(sc, worst_x, report, seeds, out_dir / "worst.yaml")
        plot.save_figure(plot_robust.fig_convergence(report), out_dir / "convergence.png", "png")
        _tracking_figure(sc, worst_x, out_dir)
        report["outputs"] = {
            "scenario": str(out_dir / "worst.yaml"),
            "store": str(path),
            "figures": [str(out_dir / "convergence.png"), str(out_dir / "tracking.png")],
        }
        return report

    try:
        report = _run_study(work, scheduler is not None or workers is not None, state)
    except typer.Exit:  # a RuntimeError too: the one line is printed already
        raise
    except (RuntimeError, ValueError) as exc:
        _fail(str(exc), code=EXIT_FAILED)
    if json_out:
        emit(jsonout.dumps(report, indent=2) + "\n")
    else:
        show(_worst_case_table(report))
        cert = report.get("certificate")
        if cert is not None:
            show(_certificate_line(cert))
        show(f"replay: robustrack run {report['outputs']['scenario']}; results: {report['outputs']['store']}")
    if interrupt.requested():
        interrupt.hard_exit()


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
        _fail(str(exc))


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
    write_text_atomic(path, head + worst.to_yaml(), _is_robustrack_yaml, "study output")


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
    table = Table(
        title=f"{report['scenario']}: largest {report['metric']} ({_over_seeds(len(report['seeds']))})",
        box=box.SIMPLE_HEAD,
        show_edge=False,
        pad_edge=False,
        padding=(0, 1),
        title_justify="left",
        collapse_padding=True,
    )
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


def _sensitivity_table(report: dict[str, Any]) -> Table:
    sobol = report["method"] == "sobol"
    conf = f"{100 * report['conf_level']:g} %"
    table = Table(
        title=f"{report['scenario']}: {report['method']} indices ({conf} bootstrap half-widths)",
        box=box.SIMPLE_HEAD,
        show_edge=False,
        pad_edge=False,
        padding=(0, 1),
        title_justify="left",
        collapse_padding=True,
    )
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


@config_app.command("show")
def config_show(
    scenario: Annotated[Path | None, typer.Argument(help="scenario YAML file; none: the paper's default")] = None,
) -> None:
    """Print the fully resolved scenario as YAML.

    Example: robustrack config show configs/joint_only.yaml
    """
    emit(_load(scenario).to_yaml())


@config_app.command("schema")
def config_schema(
    path: Annotated[
        str | None, typer.Argument(help="a section or field, e.g. sensors.position: its rows with descriptions")
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the JSON Schema (draft 2020-12) instead")] = False,
) -> None:
    """Print every scenario field: path, type, unit, default and bounds, grouped by section.

    Examples:

      robustrack config schema                      # the table of every field

      robustrack config schema sensors.position     # one section, each field described

      robustrack config schema --json > scenario.schema.json
    """
    import textwrap

    from robustrack.config import fields

    if json_out:
        if path is not None:
            _fail("--json prints the whole JSON Schema: give no section with it")
        emit(json.dumps(fields.json_schema(), indent=2) + "\n")
        return
    rows = fields.rows()
    if path is not None:
        try:
            rows = fields.select(rows, path)
        except ValueError as exc:
            _fail(f"config schema: {exc}")
    width = out_console.width if out_console.is_terminal else None
    footer = fields.LEGEND + ("" if path is not None else " " + fields.MORE)
    footer = "\n".join(textwrap.wrap(footer, min(width or 100, 100)))
    emit(fields.render(rows, width, describe=path is not None) + "\n" + footer + "\n")


#: Click's exception base, whether Typer vendors click or uses it (the class of every usage error).
ClickException = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


def main() -> None:
    """Console-script entry point (signals are routed before the heavy imports: robustrack._entry)."""
    import signal

    interrupt.install()
    code = 0
    try:
        result = app(standalone_mode=False)
        code = result if isinstance(result, int) else 0
    except interrupt.Interrupted as exc:
        interrupt.exit_interrupted(exc)
    except typer.Exit as exc:
        code = exc.exit_code
    except typer.Abort:
        code = 130
    except ClickException as exc:  # a wrong option value, a missing argument: one line, exit 2
        code = _usage_error(exc)
    if interrupt.requested() is not None:  # a signal after the work had finished: its exit code, its line
        interrupt.hard_exit()
    # The work is done and its files are complete: a signal during the interpreter's teardown changes nothing.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    sys.exit(code)


def _usage_error(exc: Any) -> int:
    ctx = getattr(exc, "ctx", None)
    if type(exc).__name__ == "NoArgsIsHelpError" and ctx is not None:
        emit(ctx.get_help() + "\n")
        return int(exc.exit_code)
    hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
    with contextlib.suppress(Exception):
        err_console.print(f"error: {printable(exc.format_message())}{hint}", markup=False, soft_wrap=True)
    return int(getattr(exc, "exit_code", 2))
