"""The scenario's fields as a table: path, type, unit, default and bounds of every leaf (``robustrack config schema``).

The rows are read from the pydantic models of :mod:`robustrack.config.scenario`, so
they cannot drift from what validation accepts: a field's unit is the first
``[...]`` of its description (else its name's suffix), its bounds those of its
``Field`` (``ge``, ``gt``, ``le``, ``lt``), its default the model's. A mapping
keyed by name shows the key as ``<name>`` (``uncertainty.parameters.<name>.pct``),
a list of sections its index as ``<i>`` (``arm.links.<i>.mass_kg``).
"""

from __future__ import annotations

import math
import re
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from pydantic import BaseModel
from pydantic.fields import FieldInfo

from robustrack.config.scenario import Scenario, bare_type, did_you_mean

__all__ = ["FieldRow", "json_schema", "render", "rows", "select"]

#: A field without a default: the section needs it.
REQUIRED = "required"
#: Units read from a name's suffix where the description has no ``[unit]``, longest suffix first.
SUFFIX_UNITS = (
    ("_rad_s", "rad/s"),
    ("_kgm2", "kg m^2"),
    ("_hz", "Hz"),
    ("_rad", "rad"),
    ("_pct", "%"),
    ("_kg", "kg"),
    ("_m", "m"),
    ("_s", "s"),
)
COLUMNS = ("path", "type", "unit", "default", "bounds")


@dataclass(frozen=True)
class FieldRow:
    """One leaf field: its dotted path, the section it sits in and its description (all text)."""

    path: str
    section: str
    section_doc: str
    type: str
    unit: str
    default: str
    bounds: str
    description: str

    @property
    def name(self) -> str:
        """The path within its section."""
        return self.path[len(self.section) + 1 :] if self.section else self.path

    def cells(self, relative: bool = False) -> tuple[str, ...]:
        return (self.name if relative else self.path, self.type, self.unit, self.default, self.bounds)


#: The JSON Schema dialect pydantic writes (prefixItems for fixed-length lists).
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
LEGEND = (
    "bounds: [a, b] includes a and b, (a, b) excludes them; a list's bounds are each entry's. "
    "<name>: a key you choose, <i>: a list entry."
)
MORE = "Descriptions: robustrack config schema SECTION (or FIELD); the JSON Schema: --json"


def json_schema() -> dict[str, Any]:
    """The scenario file's JSON Schema: draft 2020-12, standard keywords only (a validator such as jsonschema
    enforces every bound)."""
    return {"$schema": JSON_SCHEMA_DIALECT, **Scenario.model_json_schema()}


def rows(root: type[BaseModel] = Scenario) -> list[FieldRow]:
    """Every leaf field of ``root`` (default: the scenario), in the order of the models."""
    out: list[FieldRow] = []
    _walk(root, "", root(), out, "", "")
    return out


def _walk(model: type[BaseModel], prefix: str, instance: Any, out: list[FieldRow], unit: str, doc: str) -> None:
    """Append the leaves of ``model`` (at ``prefix``), then those of its sections: one group per section."""
    sections = []
    for name, info in model.model_fields.items():
        path = f"{prefix}.{name}" if prefix else name
        default = getattr(instance, name) if instance is not None else _declared_default(info)
        inner, key = _section_of(info.annotation)
        field_unit = _unit(name, info.description or "") or unit
        if inner is not None:
            child = default if key == "" and isinstance(default, BaseModel) else None
            # A keyed section is described by its field (which names it may take), a plain one by its model.
            title = (info.description or "") if key else _first_line(inner.__doc__)
            sections.append((inner, path + key, child, field_unit, title))
            continue
        out.append(
            FieldRow(
                path=path,
                section=prefix,
                section_doc=doc,
                type=_type_text(info.annotation),
                unit=field_unit,
                default=_default_text(default),
                bounds=_bounds_text(info),
                description=info.description or "",
            )
        )
    for inner, path, child, field_unit, title in sections:
        _walk(inner, path, child, out, field_unit, title)


def _first_line(doc: str | None) -> str:
    """A model's docstring's first sentence, without reST's double backquotes."""
    line = (doc or "").strip().splitlines()[0] if doc and doc.strip() else ""
    return line.replace("``", "").rstrip(".")


def _declared_default(info: FieldInfo) -> Any:
    if info.is_required():
        return REQUIRED
    return info.get_default(call_default_factory=True)


def _is_model(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def _section_of(annotation: Any) -> tuple[type[BaseModel] | None, str]:
    """The model a field holds (a section) and the path part of its key: '' itself, '.<name>' in a mapping,
    '.<i>' in a list; (None, '') for a leaf."""
    a = bare_type(annotation)
    if _is_model(a):
        return a, ""
    args = [bare_type(x) for x in get_args(a) if x is not Ellipsis]
    if get_origin(a) is dict and _is_model(args[-1]):
        return args[-1], ".<name>"
    if get_origin(a) in (tuple, list) and args and _is_model(args[0]):
        return args[0], ".<i>"
    return None, ""


def _type_text(annotation: Any) -> str:
    a = bare_type(annotation)
    origin, args = get_origin(a), get_args(a)
    if origin is Literal:
        return "|".join(str(x) for x in args)
    if origin is tuple:
        items = [x for x in args if x is not Ellipsis]
        inner = _type_text(items[0]) if items else "value"
        if get_origin(bare_type(items[0])) is tuple if items else False:
            return "matrix of numbers"
        if Ellipsis in args:
            return f"list of {inner}" + ("s" if inner in ("number", "integer") else "")
        return f"{len(items)} {inner}s" if len({_type_text(x) for x in items}) == 1 else "list"
    if origin is dict:
        return f"name: {_type_text(args[-1])}"
    return {float: "number", int: "integer", bool: "true|false", str: "text", Path: "file path"}.get(a, str(a))


def _number(v: float) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, int):
        return str(v) if abs(v) < 10**7 else _number(float(v))
    if not math.isfinite(v):
        return str(v)
    if abs(v) >= 1000 and math.log10(abs(v)).is_integer():  # 1e3, as the bounds are written
        return f"{'-' * (v < 0)}1e{round(math.log10(abs(v)))}"
    text = f"{v:.6g}"
    if "e" in text:
        mant, exp = text.split("e")
        text = f"{mant}e{int(exp)}"
    return text


def _default_text(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, str):
        return value
    if isinstance(value, (bool, int, float)):
        return _number(value)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return "{}" if not value else ", ".join(f"{k}: {_default_text(v)}" for k, v in value.items())
    if isinstance(value, (tuple, list)):
        if value and isinstance(value[0], (tuple, list)):
            return f"{len(value)}x{len(value[0])} matrix"
        return "[" + ", ".join(_default_text(v) for v in value) + "]"
    return str(value)


def _constraints(annotation: Any) -> list[Any]:
    """The bound objects (annotated_types Ge, Gt, Le, Lt) of a type, through Optional, Annotated and tuples."""
    found: list[Any] = []
    if hasattr(annotation, "__metadata__"):
        for m in annotation.__metadata__:
            found += m.metadata if isinstance(m, FieldInfo) else [m]
    for arg in get_args(annotation):
        if arg is not Ellipsis and (get_args(arg) or hasattr(arg, "__metadata__")):
            found += _constraints(arg)
    return found


def _bounds_text(info: FieldInfo) -> str:
    """The bounds as an interval, '(0, 1000]' (each element's, for a list), or '' for none."""
    lo = hi = None
    for c in [*info.metadata, *_constraints(info.annotation)]:  # the field's own bounds first: they win
        for attr, side in (("ge", "["), ("gt", "("), ("le", "]"), ("lt", ")")):
            v = getattr(c, attr, None)
            if v is None:
                continue
            if side in "[(" and lo is None:
                lo = f"{side}{_number(v)}"
            elif side in "])" and hi is None:
                hi = f"{_number(v)}{side}"
    if lo is None and hi is None:
        return ""
    return f"{lo or '(-inf'}, {hi or 'inf)'}"


def _unit(name: str, description: str) -> str:
    units = [u for u in re.findall(r"\[([^\[\]]+)\]", description) if not u.startswith("default")]
    if units:  # a mapping of parameters of several units says each ('[kg m^2] and the lengths [m]')
        return " or ".join(dict.fromkeys(units))
    if "%" in description and name.endswith("_pct"):
        return "%"
    return next((u for suffix, u in SUFFIX_UNITS if name.lower().endswith(suffix)), "")


def select(all_rows: list[FieldRow], path: str) -> list[FieldRow]:
    """The rows of a section or a field (``sensors``, ``sensors.position``, ``simulation.dt_s``); ValueError
    with :func:`robustrack.config.scenario.did_you_mean`'s hint where ``path`` names neither."""
    path = path.strip(".")
    picked = [r for r in all_rows if r.path == path or r.path.startswith(path + ".")]
    if picked:
        return picked
    known: set[str] = set()
    parts = path.split(".")
    parent = ".".join(parts[:-1])
    for r in all_rows:
        rest = r.path.split(".")
        if ".".join(rest[: len(parts) - 1]) == parent and len(rest) >= len(parts):
            known.add(rest[len(parts) - 1])
    where = f"section '{parent}'" if parent else "the scenario"
    order = [r.path.split(".")[len(parts) - 1] for r in all_rows if r.path.split(".")[: len(parts) - 1] == parts[:-1]]
    names = list(dict.fromkeys(n for n in order if n in known))
    raise ValueError(f"no field '{parts[-1]}' in {where}" + did_you_mean(parts[-1], names))


#: Columns that may wrap onto continuation lines when a terminal is narrow (a path never does), and their least width.
WRAPPABLE = (1, 2, 3, 4)
MIN_CELL = 8


def _widths(table: list[tuple[str, ...]]) -> list[int]:
    return [max(len(row[i]) for row in table) for i in range(len(COLUMNS))]


def table_width(all_rows: list[FieldRow], relative: bool = False) -> int:
    """Columns the table takes unwrapped (two spaces between columns; ``relative``: names indented under sections)."""
    cells = [COLUMNS, *(r.cells(relative) for r in all_rows)]
    return sum(_widths(cells)) + 2 * (len(COLUMNS) - 1) + (2 if relative else 0)


def _fit(widths: list[int], room: int) -> list[int]:
    """Narrow the widest wrappable column, one character at a time, until the table fits ``room``."""
    w = list(widths)
    while sum(w) + 2 * (len(w) - 1) > room:
        i = max(WRAPPABLE, key=lambda k: w[k])
        if w[i] <= MIN_CELL:
            break  # narrower than this is unreadable: let the terminal wrap
        w[i] -= 1
    return w


def _wrap_cell(text: str, width: int) -> list[str]:
    """``text`` in lines of at most ``width``, broken after '|', ',' or a space (a choice list stays readable)."""
    if len(text) <= width:
        return [text]
    lines, cur = [], ""
    for token in re.findall(r"[^|, ]+[|,]? ?|[|, ]", text):
        if cur and len(cur + token.rstrip()) > width:
            lines.append(cur.rstrip())
            cur = ""
        while len(token.rstrip()) > width:  # one token longer than the column
            lines.append(token[:width])
            token = token[width:]
        cur += token
    return [*lines, cur.rstrip()] if cur.strip() else lines


def render(all_rows: list[FieldRow], width: int | None = None, describe: bool = False) -> str:
    """The rows as aligned plain text, one group per section under a line naming it.

    ``width``: the terminal's columns, or None (a pipe, a file): full paths, one line per field, whatever the
    width. On a terminal narrower than that, each row gives the field's name under its section's full path,
    and cells wrap onto continuation lines to fit. ``describe``: each row followed by its description.
    """
    relative = width is not None and table_width(all_rows) > width
    indent = "  " if relative else ""
    cells = [COLUMNS, *(r.cells(relative) for r in all_rows)]
    w = _widths(cells) if width is None else _fit(_widths(cells), width - len(indent))

    def lines(c: tuple[str, ...]) -> list[str]:
        parts = [_wrap_cell(x, n) for x, n in zip(c, w, strict=True)]
        height = max(len(p) for p in parts)
        return [
            indent + "  ".join((p[k] if k < len(p) else "").ljust(n) for p, n in zip(parts, w, strict=True)).rstrip()
            for k in range(height)
        ]

    out = [*lines(COLUMNS), indent + "  ".join("-" * n for n in w)]
    section = None
    text_width = max(40, min(width or 100, 100))
    for r in all_rows:
        if r.section != section:
            section = r.section
            title = f"{r.section}: {r.section_doc}" if r.section else "the top level of a scenario file"
            out += ["", *textwrap.wrap(title, text_width, subsequent_indent="    ")]
        out += lines(r.cells(relative))
        if describe and r.description:
            out += textwrap.wrap(r.description, text_width - 6, initial_indent=" " * 6, subsequent_indent=" " * 6)
    return "\n".join(out) + "\n"
