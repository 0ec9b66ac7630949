"""Finding the right names and the right command: the schema table, "did you mean", and files given to the wrong
command, each a one-line message with exit 2 (in-process, through the CLI's entry with argv)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from robustrack import fields
from robustrack.cli import app
from robustrack.config import Scenario, ScenarioError, did_you_mean, load_scenario, validate_scenario

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml")) + sorted((ROOT / "configs" / "robustness").glob("*.yaml"))
runner = CliRunner()


def cli(*args: str) -> tuple[int, str, str]:
    """Exit code, stdout and stderr of ``robustrack ARGS`` run in this process."""
    res = runner.invoke(app, list(args))
    return res.exit_code, res.stdout, res.stderr


def one_line_error(args: list[str], expected: str) -> None:
    """Exit 2, no traceback, nothing on stdout, and stderr exactly 'error: ' + expected."""
    code, out, err = cli(*args)
    assert code == 2, out + err
    assert err == f"error: {expected}\n", err
    assert out == ""


# --- the schema table -------------------------------------------------------------------------------------


def _get(data: dict, path: str) -> object:
    for part in path.split("."):
        data = data[part]
    return data


def test_every_leaf_field_is_one_row_with_its_default() -> None:
    """The rows are the scenario's leaves: a concrete row path is a field, its default the model's default."""
    from robustrack.sweep import check_path

    rows = fields.rows()
    assert len({r.path for r in rows}) == len(rows)
    dump = Scenario().model_dump(mode="json")
    concrete = [r for r in rows if "<" not in r.path and not r.path.startswith(("uncertainty", "arm"))]
    assert len(concrete) > 60
    for r in concrete:
        assert check_path(r.path) is None, r.path
        value = _get(dump, r.path)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            assert float(r.default) == pytest.approx(value, rel=1e-5), r.path
        elif isinstance(value, str):
            assert r.default == value
    # a few rows written out, as a reader sees them
    by_path = {r.path: r for r in rows}
    assert by_path["sensors.position.std_m"].cells() == ("sensors.position.std_m", "number", "m", "0.05", "(0, 1e3]")
    assert by_path["simulation.dt_s"].cells() == ("simulation.dt_s", "number", "s", "0.01", "[1e-6, 10]")
    assert by_path["simulation.seed"].bounds == "[0, inf)"
    assert by_path["filter.kind"].type == "ukf|srukf"
    assert by_path["prior.a.std"].unit == "kg m^2" and by_path["prior.L1.std"].unit == "m"
    assert by_path["arm.links.<i>.mass_kg"].default == "required"
    assert by_path["uncertainty.parameters.<name>.pct"].bounds == "(0, 100)"


def _outside(bounds: str, integer: bool) -> list[float]:
    """Values just outside an interval such as '(0, 1e3]' (an open end's own value is outside)."""
    lo, hi = (float(s) for s in bounds[1:-1].split(","))
    out = []
    if lo != -float("inf"):
        out.append(lo if bounds[0] == "(" else lo - (1 if integer else 1e-3 * max(1.0, abs(lo))))
    if hi != float("inf"):
        out.append(hi if bounds[-1] == ")" else hi + (1 if integer else 1e-3 * max(1.0, abs(hi))))
    return out


def test_the_bounds_shown_are_the_bounds_validation_enforces() -> None:
    """Every scalar number of the table, set just outside its interval, is refused naming that field."""
    checked = 0
    for r in fields.rows():
        if r.type not in ("number", "integer") or not r.bounds or "<" in r.path or r.path.startswith("uncertainty"):
            continue
        for v in _outside(r.bounds, r.type == "integer"):
            data: dict = {}
            node = data
            *parents, last = r.path.split(".")
            for p in parents:
                node = node.setdefault(p, {})
            node[last] = int(v) if r.type == "integer" else v
            if r.path.startswith("prior.") and last != "std":  # a prior gives estimate or offset_pct, and std
                node["std"] = 0.1
            with pytest.raises(ScenarioError) as exc:
                validate_scenario(data)
            assert any(field == r.path for field, _ in exc.value.problems), (r.path, v, exc.value.problems)
            checked += 1
    assert checked > 80


@pytest.mark.parametrize("width", [80, 100, 120])
def test_the_table_fits_a_terminal_and_stays_whole_in_a_pipe(width: int) -> None:
    rows = fields.rows()
    text = fields.render(rows, width)
    assert max(len(line) for line in text.splitlines()) <= width
    piped = fields.render(rows, None)  # a pipe: one line per field, the full path first (grep finds it)
    lines = piped.splitlines()
    for r in rows:
        assert sum(line.split()[:1] == [r.path] for line in lines) == 1, r.path
    if width >= fields.table_width(rows):
        assert text == piped


def test_config_schema_prints_the_table_and_a_section_with_descriptions() -> None:
    code, out, err = cli("config", "schema")
    assert code == 0 and err == ""
    assert out.startswith("path ") and "sensors.position.enabled" in out and len(out.splitlines()) < 200
    code, out, _ = cli("config", "schema", "sensors.position")
    assert code == 0
    assert "sensors.position.std_m" in out and "noise std per axis [m] (Table 6)" in out
    assert "sensors.joint" not in out


def test_config_schema_json_is_a_standard_schema_that_accepts_the_papers_configs() -> None:
    jsonschema = pytest.importorskip("jsonschema")
    code, out, _ = cli("config", "schema", "--json")
    assert code == 0
    schema = json.loads(out)
    validator = jsonschema.Draft202012Validator
    validator.check_schema(schema)

    def keys(node: object) -> set[str]:
        if isinstance(node, dict):
            return set(node) | set().union(*(keys(v) for k, v in node.items() if k != "properties"))
        return set().union(*(keys(v) for v in node)) if isinstance(node, list) else set()

    assert not keys(schema) & {"gt", "ge", "lt", "le"}  # pydantic's own names: a validator ignores them
    v = validator(schema)
    for path in CONFIGS:
        assert not list(v.iter_errors(yaml.safe_load(path.read_text()) or {})), path
        assert not list(v.iter_errors(yaml.safe_load(load_scenario(path).to_yaml()))), path
    # the bounds are enforced: the same values pydantic refuses
    assert [e.validator for e in v.iter_errors({"simulation": {"dt_s": 0.0}})] == ["minimum"]
    assert [e.validator for e in v.iter_errors({"sensors": {"position": {"std_m": 0.0}}})] == ["exclusiveMinimum"]
    assert [e.validator for e in v.iter_errors({"sensors": {"position": {"enabeld": True}}})] == [
        "additionalProperties"
    ]


def test_config_schema_of_an_unknown_section_suggests_the_name() -> None:
    one_line_error(
        ["config", "schema", "sensors.positon"],
        "config schema: no field 'positon' in section 'sensors'; did you mean 'position'? "
        "(known: joint, position, tachometer, orientation)",
    )
    one_line_error(
        ["config", "schema", "sensors", "--json"], "--json prints the whole JSON Schema: give no section with it"
    )


# --- did you mean ---------------------------------------------------------------------------------------------


def test_did_you_mean_names_the_closest_and_every_known_name() -> None:
    assert did_you_mean("enabeld", ["enabled", "std_m"]) == "; did you mean 'enabled'? (known: enabled, std_m)"
    assert did_you_mean("l1_m", ["L1_m", "L2_m"]).startswith("; did you mean 'L1_m'?")
    assert did_you_mean("zzz", ["enabled"]) == " (known: enabled)"
