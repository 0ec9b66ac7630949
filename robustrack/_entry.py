"""The ``robustrack`` console script: route SIGINT and SIGTERM before the heavy imports, then run the CLI.

Importing the CLI (Typer, pydantic, numpy) takes about half a second; a
Ctrl-C in that window would otherwise end in a ``KeyboardInterrupt``
traceback.
"""

from __future__ import annotations


def main() -> None:
    """Entry point of ``robustrack`` and ``python -m robustrack``."""
    from robustrack.core import interrupt

    interrupt.install()
    try:
        from robustrack.cli.app import main as cli_main

        cli_main()
    except interrupt.Interrupted as exc:
        interrupt.exit_interrupted(exc)
