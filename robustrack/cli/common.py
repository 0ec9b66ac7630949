"""What every command shares: the consoles, the one-line error and its exit code, tables, progress bars, and
running a command's work so that signals stop it.
"""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import typer
from rich import box
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from robustrack.config.scenario import SEED_LIMIT, Scenario, ScenarioError, load_scenario
from robustrack.core import interrupt
from robustrack.io.outpath import OutputError, WriteError, printable
from robustrack.sim.eta import Eta, TimeLeftColumn
from robustrack.sim.executor import EngineError

T = TypeVar("T")


class SafeConsole(Console):
    """Rich's console, except that a reader going away (``| head``) ends the output quietly, not with exit 1."""

    def on_broken_pipe(self) -> None:
        self.quiet = True
        quiet_stdout()


err_console = SafeConsole(stderr=True, highlight=False)


out_console = SafeConsole(highlight=False)


#: Tables are laid out for at least this many columns: on a narrower terminal the lines wrap, numbers stay whole.
TABLE_WIDTH = 80


EXIT_USER_ERROR = 2


EXIT_FAILED = 1


#: At most this many problems are listed in one error; the rest are counted.
MAX_PROBLEM_LINES = 10


def fail(message: str, code: int = EXIT_USER_ERROR) -> None:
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
        quiet_stdout()
    except (OSError, AttributeError, ValueError) as exc:  # stdout closed, /dev/full
        fail(f"cannot write the results to standard output ({exc}); the outputs on disk are complete", EXIT_FAILED)


def quiet_stdout() -> None:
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
        quiet_stdout()
    except (OSError, AttributeError, ValueError) as exc:
        fail(f"cannot write the results to standard output ({exc}); the outputs on disk are complete", EXIT_FAILED)


def load(scenario: Path | None) -> Scenario:
    try:
        return load_scenario(scenario)
    except ScenarioError as exc:
        fail(str(exc))
        raise  # unreachable


def overridden(sc: Scenario, scenario: Path | None, **simulation: Any) -> Scenario:
    """``sc`` with the command line's ``simulation`` fields that were given (None: not given)."""
    overrides = {k: v for k, v in simulation.items() if v is not None}
    if not overrides:
        return sc
    try:
        return sc.with_overrides(simulation=overrides)
    except ScenarioError as exc:
        fail(str(exc).replace("<overrides>", f"{scenario or '<default>'} with command-line overrides"))
        raise  # unreachable


def guarded(work: Callable[[], T], message: Callable[[], str], grace_s: float = interrupt.GRACE_S) -> T:
    """Run a command's work so that signals stop it (robustrack.core.interrupt) and its errors get one line each.

    ``grace_s``: how long the work may take to unwind after a signal (a cluster needs longer to shut down)."""
    interrupt.set_message(message)
    try:
        return interrupt.run_interruptible(work, grace_s=grace_s)
    except interrupt.Interrupted as exc:
        interrupt.exit_interrupted(exc)
        raise  # unreachable
    except (OutputError, ScenarioError) as exc:
        fail(str(exc))
    except EngineError as exc:
        fail(str(exc), exc.code)
    except WriteError as exc:
        fail(str(exc), code=EXIT_FAILED)
    except MemoryError:
        fail("out of memory: run fewer trials at once (robustrack sweep splits a study into tasks)", EXIT_FAILED)
    except RuntimeError as exc:
        if "worker process" not in str(exc):
            raise
        fail(str(exc), code=EXIT_FAILED)
    raise AssertionError("unreachable")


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


def metrics_table(title: str) -> Table:
    """An empty table of numbers in the commands' style: a rule under the head, no edges, one space apart."""
    return Table(
        title=title,
        box=box.SIMPLE_HEAD,
        show_edge=False,
        pad_edge=False,
        padding=(0, 1),
        title_justify="left",
        collapse_padding=True,
    )


def summary_table(report: dict[str, Any]) -> Table:
    """The metrics of a run in at most 80 columns: value per metric (1 trial) or median/mean/std/worst (more)."""
    trials = report["run"]["trials"]
    table = metrics_table(f"{report['scenario']}: {trials} trial(s), mode {report['mode']}")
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


def check_seed(seed: int | None, option: str = "--seed") -> None:
    if seed is not None and not 0 <= seed < SEED_LIMIT:
        fail(f"{option}: {seed} is outside 0 .. 2^63 - 1")


def progress_bar(*fields: str) -> Progress:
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


def run_progress(name: str, sc: Scenario) -> tuple[Progress, Callable[[int], None]]:
    n_records = sc.simulation.n_steps + 1
    progress = progress_bar("simt", "rate")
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
