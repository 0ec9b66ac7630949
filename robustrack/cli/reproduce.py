"""``robustrack reproduce``: the whole paper, gain to report."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer
from rich import box
from rich.table import Table

from robustrack.cli.common import err_console, fail, guarded, show
from robustrack.core import interrupt
from robustrack.io import outnames
from robustrack.io.outpath import printable


def _check_options(backend: str, duration: float, configs: Path, samples: int) -> None:
    if backend not in ("auto", "numpy", "jax"):
        fail(f"--backend: '{backend}' is not one of auto, numpy, jax")
    if not (math.isfinite(duration) and 0 < duration <= 1e6):
        fail(f"--duration: {duration} must be a number of seconds in (0, 1e6]")
    if not configs.is_dir():
        fail(f"--configs: {printable(configs)} is not a directory (it holds the four case files)")
    if not 10 <= samples <= 1_000_000:
        fail(f"--samples: {samples} is outside 10 .. 1000000 (10 or more span a hull in 4 dimensions)")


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
    _check_options(backend, duration, configs, samples)
    done: list[Path] = []

    def work() -> tuple[Path, list[tuple[str, ...]]]:
        from robustrack.studies.reproduce import CASES
        from robustrack.studies.reproduce import reproduce as run_all

        missing = [c for c in CASES if not (configs / f"{c}.yaml").is_file()]
        if missing:
            names = ", ".join(m + ".yaml" for m in missing)
            fail(f"{printable(configs)}: missing case file(s) {names} (run from the repository)")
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

    report, rows = guarded(work, message)
    table = Table(title="the paper's claims", box=box.SIMPLE_HEAD, pad_edge=False)
    for col in ("claim", "paper", "measured", "verdict (criterion)"):
        table.add_column(col, overflow="fold")
    for row in rows:
        table.add_row(*row)
    show(table)
    show(f"report: {report}")
    if interrupt.requested():
        interrupt.hard_exit()
