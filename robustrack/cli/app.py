"""The ``robustrack`` command line (Typer): a thin layer over runner, gain, plot and config.

Conventions of every command: one ``error: ...`` line and exit code 2 for a
bad file, option or output path (checked before any simulation); exit 1 for
a run or synthesis that fails (every trial failed, no certified gain, a full
disk); 130 or 143 after SIGINT or SIGTERM (robustrack.core.interrupt), with one
line saying what is on disk.

One module per command (robustrack.cli.run, .synth_gain, ...); this one builds the app from them.
"""

from __future__ import annotations

import contextlib
import sys
from typing import Annotated, Any

import typer

from robustrack import __version__
from robustrack.cli import (
    calibrate,
    config,
    excite,
    identify,
    plot,
    reproduce,
    run,
    sensitivity,
    sweep,
    synth_gain,
    worst_case,
)
from robustrack.cli.common import emit, err_console, fail
from robustrack.core import interrupt
from robustrack.io.outpath import printable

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
        fail(str(exc))


#: Click's exception base, whether Typer vendors click or uses it (the class of every usage error).
ClickException = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


# The commands, in the order of the help text.
app.command()(run.run)
app.command("synth-gain")(synth_gain.synth_gain)
app.command()(plot.plot)
app.command()(reproduce.reproduce)
app.command("sweep")(sweep.sweep_command)
app.command("sensitivity")(sensitivity.sensitivity_command)
app.command("worst-case")(worst_case.worst_case_command)
app.command("identify")(identify.identify_command)
app.command("excite")(excite.excite_command)
app.command("calibrate")(calibrate.calibrate_command)
config_app.command("show")(config.config_show)
config_app.command("schema")(config.config_schema)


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
