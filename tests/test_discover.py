"""Finding the right names and the right command: the schema table, "did you mean", and files given to the wrong
command, each a one-line message with exit 2 (in-process, through the CLI's entry with argv)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from robustrack.cli.app import app
from robustrack.config import fields
from robustrack.config.scenario import Scenario, ScenarioError, did_you_mean, load_scenario, validate_scenario

pytestmark = pytest.mark.component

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
    from robustrack.studies.sweep import check_path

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
    assert by_path["filter.kind"].type == "ukf|srukf|ekf"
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


def test_a_misspelt_field_at_any_depth_gets_the_closest_name(tmp_path: Path) -> None:
    f = tmp_path / "typo.yaml"
    f.write_text("sensors:\n  position:\n    enabeld: false\n")
    one_line_error(
        ["run", str(f), "--no-log"],
        f"{f}: sensors.position.enabeld: unknown field; did you mean 'enabled'? (known: enabled, std_m, rate_hz)",
    )
    f.write_text("simulaton:\n  trials: 2\n")
    one_line_error(
        ["config", "show", str(f)],
        f"{f}: simulaton: unknown field; did you mean 'simulation'? (known: mode, plant, prior, sensors, reference, "
        "controller, filter, simulation, uncertainty, arm)",
    )
    f.write_text("arm:\n  links:\n    - {mass: 1, length_m: 0.5, com_m: 0.2, inertia_kgm2: 0.1}\n")
    code, _, err = cli("run", str(f), "--no-log")
    assert code == 2
    assert f"{f}: arm.links.0.mass: unknown field; did you mean 'mass_kg'? (known: mass_kg, length_m, com_m, " in err
    f.write_text("mode: perfekt\n")
    one_line_error(
        ["run", str(f)], f"{f}: mode: 'perfekt' is not a valid choice; did you mean 'perfect'? (known: filter, perfect)"
    )


def test_a_study_files_misspelt_parameter_and_metric_get_the_closest_name(tmp_path: Path) -> None:
    f = tmp_path / "study.yaml"
    f.write_text("uncertainty:\n  parameters:\n    L1: {pct: 10}\n")
    code, _, err = cli("worst-case", str(f))
    assert code == 2
    assert err.startswith(
        f"error: {f}: uncertainty.parameters.L1: not an uncertain parameter; did you mean 'L1_m'? (known: a, b, d, "
    )
    f.write_text("uncertainty:\n  parameters:\n    L1_m: {pctt: 10}\n")
    code, _, err = cli("sensitivity", str(f))
    assert f"{f}: uncertainty.parameters.L1_m.pctt: unknown field; did you mean 'pct'?" in err and code == 2
    f.write_text("uncertainty:\n  parameters:\n    L1_m: {pct: 10}\n")
    code, _, err = cli("worst-case", str(f), "--metric", "tracking_eror_final_m", "--out", str(tmp_path / "o"))
    assert code == 2 and len(err.splitlines()) == 1
    assert err.startswith(
        "error: --metric: 'tracking_eror_final_m' is not a per-trial metric of this scenario; "
        "did you mean 'tracking_error_final_m'? (known: "
    )
    assert not (tmp_path / "o").exists()


SWEEP_TYPO_AXIS = "trials: 2\naxes:\n  - path: sensors.positon.std_m\n    values: [0.01]\n"


def test_a_sweep_files_misspelt_key_and_path_get_the_closest_name(tmp_path: Path) -> None:
    f = tmp_path / "sweep.yaml"
    f.write_text(SWEEP_TYPO_AXIS)
    one_line_error(
        ["sweep", str(f), "--point", "0"],
        f"{f}: axes.0.path: 'sensors.positon.std_m': no field 'positon' in sensors; did you mean 'position'? "
        "(known: joint, orientation, position, tachometer)",
    )
    f.write_text("trails: 2\naxes:\n  - path: sensors.position.std_m\n    values: [0.01]\n")
    one_line_error(
        ["sweep", str(f), "--point", "0"],
        f"{f}: trails: unknown field; did you mean 'trials'? (known: base, overrides, trials, seed, seeds, design, "
        "points, axes, task_trial_steps, task_trials)",
    )
    f.write_text("overrides: {sensor: {}}\naxes:\n  - path: sensors.position.std_m\n    values: [0.01]\n")
    code, _, err = cli("sweep", str(f), "--point", "0")
    assert code == 2 and err.startswith(f"error: {f}: overrides.sensor: no section 'sensor'; did you mean 'sensors'?")


# --- a file given to the wrong command ----------------------------------------------------------------------


def test_a_sweep_file_given_to_a_scenario_command_names_robustrack_sweep() -> None:
    f = ROOT / "configs" / "sweeps" / "noise.yaml"
    line = f"{f}: this is a sweep file, not a scenario: robustrack sweep {f} runs it (--point I prints one point's "
    line += "scenario)"
    for command in (["run"], ["config", "show"], ["synth-gain"], ["worst-case"], ["sensitivity"]):
        one_line_error([*command, str(f)], line)


def test_a_sweep_file_with_a_scenario_section_is_still_a_sweep_file(tmp_path: Path) -> None:
    """Axes make a sweep file, whatever else it holds (here a section that belongs in its overrides)."""
    f = tmp_path / "sweep.yaml"
    f.write_text("simulation: {duration_s: 1}\naxes:\n  - path: sensors.position.std_m\n    values: [0.01]\n")
    one_line_error(
        ["run", str(f)],
        f"{f}: this is a sweep file, not a scenario: robustrack sweep {f} runs it (--point I prints one point's "
        "scenario)",
    )


def test_a_scenario_given_to_sweep_names_the_commands_that_take_it() -> None:
    f = ROOT / "configs" / "perfect.yaml"
    one_line_error(
        ["sweep", str(f)],
        f"{f}: this is a scenario file, not a sweep (a sweep file has axes, docs/sweeps.md): robustrack run {f} "
        "runs it",
    )
    f = ROOT / "configs" / "robustness" / "both_sensors.yaml"
    one_line_error(
        ["sweep", str(f)],
        f"{f}: this is a scenario file, not a sweep (a sweep file has axes, docs/sweeps.md): robustrack run, "
        "worst-case or sensitivity take it",
    )


def test_results_given_where_yaml_is_expected_name_robustrack_plot(tmp_path: Path) -> None:
    import h5py
    import zarr

    gain = tmp_path / "gain.yaml"
    gain.write_text("robustrack_gain: 1\nK: [[1, 0, 1, 0, 1, 0], [0, 1, 0, 1, 0, 1]]\n")
    for command, what in (("run", "scenario"), ("sweep", "sweep")):
        one_line_error(
            [command, str(gain)],
            f"{gain}: this is a gain file of robustrack synth-gain, not a {what}: a scenario takes it as "
            f"controller.gain_file, robustrack plot {gain} draws its pole cloud",
        )
    log = tmp_path / "run.h5"
    h5py.File(log, "w").close()
    store = tmp_path / "study.zarr"
    zarr.open_group(str(store), mode="w")
    for command in ("run", "sweep", "worst-case"):
        one_line_error(
            [command, str(log)],
            f"{log}: an HDF5 file (a log of robustrack run or a pole cloud of synth-gain), not a YAML file: "
            f"robustrack plot {log} draws it",
        )
        one_line_error(
            [command, str(store)],
            f"{store}: a Zarr store of results (a sweep's or a study's), not a YAML file: robustrack plot {store} "
            "draws a sweep's",
        )


def test_plot_of_a_scenario_or_sweep_file_says_what_plot_takes(tmp_path: Path) -> None:
    takes = "plot takes the HDF5 logs of robustrack run, the gain files (or .poles.h5) of synth-gain and sweep stores"
    f = ROOT / "configs" / "perfect.yaml"
    one_line_error(
        ["plot", str(f), "--out", str(tmp_path / "figs")],
        f"{f}: a scenario file is not a plot input; {takes} (robustrack run {f} writes a log to plot)",
    )
    f = ROOT / "configs" / "sweeps" / "noise.yaml"
    one_line_error(
        ["plot", str(f), "--out", str(tmp_path / "figs")],
        f"{f}: a sweep file is not a plot input; {takes} (robustrack sweep {f} writes a store to plot)",
    )
    assert not (tmp_path / "figs").exists()


# --- small confusions ---------------------------------------------------------------------------------------


def test_budget_help_and_error_say_the_same_least_budget(tmp_path: Path) -> None:
    code, out, _ = cli("worst-case", "--help")
    assert code == 0 and "4<=x" not in out
    assert "at least 4 per uncertain parameter (20 for the 5 of configs/robustness)" in " ".join(out.split())
    f = ROOT / "configs" / "robustness" / "both_sensors.yaml"
    one_line_error(
        ["worst-case", str(f), "--budget", "12", "--out", str(tmp_path / "o")],
        "--budget: 12 points is less than two generations of the search for 5 parameters; give at least 20",
    )
    one_line_error(
        ["worst-case", str(f), "--budget", "0", "--out", str(tmp_path / "o")],
        "--budget: 0 is outside 1 .. 1000000 (at least 4 points per uncertain parameter)",
    )


def test_the_nees_mean_says_what_its_place_against_the_band_means() -> None:
    from robustrack.loop.metrics import nees_verdict

    band = (8.74, 9.26)
    assert nees_verdict(7.86, band).startswith("below the band: the filter is underconfident (conservative)")
    assert nees_verdict(9.5, band).startswith("above the band: the filter is overconfident")
    assert nees_verdict(8.74, band) == nees_verdict(9.26, band) == "inside the band: the filter is consistent"
    code, out, _ = cli("run", "--duration", "0.5", "--trials", "2", "--no-log", "--backend", "numpy")
    assert code == 0
    text = " ".join(out.split())
    start = text.index("NEES mean ")
    mean = float(text[start:].split()[2])
    lo, hi = (float(x) for x in text[start:].split("band ")[1].split(";")[0].split("-"))
    assert f"band {text[start:].split('band ')[1].split(';')[0]}; {nees_verdict(mean, (lo, hi))})" in text


def test_a_3_link_gain_table_gives_each_row_of_a_block_its_own_line(tmp_path: Path) -> None:
    import numpy as np

    from robustrack.model import control_law as control

    out_file = tmp_path / "g3.yaml"
    code, out, err = cli(
        "synth-gain", str(ROOT / "configs" / "three_link.yaml"), "--check", "paper", "--samples", "200",
        "--out", str(out_file), "--allow-uncertified",
    )  # fmt: skip
    assert code == 0, err
    K = np.asarray(yaml.safe_load(out_file.read_text())["K"])
    Kp = control.paper_gain(3)
    lines = out.splitlines()
    for b, name in enumerate(("K2", "K1", "K0")):
        i = next(k for k, line in enumerate(lines) if line.split()[:1] == [name])
        for row in range(3):
            numbers = [float(x) for x in lines[i + row].split()[-6:]]
            assert numbers[:3] == pytest.approx(K[row, 3 * b : 3 * b + 3], abs=1e-4)
            assert numbers[3:] == pytest.approx(Kp[row, 3 * b : 3 * b + 3], rel=1e-3)


def test_a_sweep_point_is_printed_under_a_header_naming_the_file_point_and_axis_values() -> None:
    from robustrack.studies import sweep

    f = ROOT / "configs" / "sweeps" / "noise.yaml"
    code, out, _ = cli("sweep", str(f), "--point", "7")
    assert code == 0
    seed = sweep.load_sweep(f).points[7].seed
    assert out.splitlines()[:2] == [
        f"# robustrack sweep {f}, point 7 (of 15, from 0): noise_scale = 1, sensor_group = position_only",
        f"# (seed {seed}, 32 trials); robustrack run on this file gives the point's numbers in the sweep's store",
    ]
    assert Scenario.model_validate(yaml.safe_load(out)) == sweep.point_scenario(f, 7)
