"""``robustrack config show`` and ``robustrack config schema``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from robustrack.cli.common import emit, fail, load, out_console


def config_show(
    scenario: Annotated[Path | None, typer.Argument(help="scenario YAML file; none: the paper's default")] = None,
) -> None:
    """Print the fully resolved scenario as YAML.

    Example: robustrack config show configs/joint_only.yaml
    """
    emit(load(scenario).to_yaml())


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
            fail("--json prints the whole JSON Schema: give no section with it")
        emit(json.dumps(fields.json_schema(), indent=2) + "\n")
        return
    rows = fields.rows()
    if path is not None:
        try:
            rows = fields.select(rows, path)
        except ValueError as exc:
            fail(f"config schema: {exc}")
    width = out_console.width if out_console.is_terminal else None
    footer = fields.LEGEND + ("" if path is not None else " " + fields.MORE)
    footer = "\n".join(textwrap.wrap(footer, min(width or 100, 100)))
    emit(fields.render(rows, width, describe=path is not None) + "\n" + footer + "\n")
