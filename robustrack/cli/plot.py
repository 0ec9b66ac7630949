"""``robustrack plot``: figures from logs, gain files and study stores."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from robustrack.cli.common import fail, guarded, show
from robustrack.core import interrupt


def plot(
    files: Annotated[
        list[Path],
        typer.Argument(
            help="HDF5 logs of 'run', gain files or .poles.h5 of 'synth-gain', sweep stores, worst-case, "
            "sensitivity or identify stores"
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
        fail(f"--format: '{fmt}' is not one of png, pdf, svg")
    written: list[Path] = []

    def work() -> list[Path]:
        from robustrack.io.log import LogError
        from robustrack.plot.figures import plot_files  # matplotlib's import in the work thread: signals seen at once

        try:
            return plot_files(
                files, out, fmt, trial, written=written, sweep_options={"metric": metric, "x": x, "hue": hue}, dpi=dpi
            )
        except LogError as exc:
            fail(str(exc))
            raise  # unreachable

    def message() -> str:
        return (
            f"interrupted: {len(written)} figure(s) written to {out}" if written else "interrupted: no figure written"
        )

    for path in guarded(work, message):
        show(str(path))
    if interrupt.requested():
        interrupt.hard_exit()
