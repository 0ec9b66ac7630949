"""Scenario validation: defaults are the paper's, and every bad file gets a message naming the field."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from robustrack.cli.app import app
from robustrack.config.scenario import Scenario, ScenarioError, load_scenario

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def test_defaults_are_the_paper() -> None:
    sc = Scenario()
    assert sc.plant.abd() == pytest.approx((0.6225, 0.125, 0.1625), abs=1e-15)
    assert list(sc.prior_mean()) == pytest.approx(
        [0.001, math.pi / 2 + 0.003, 0.02, 0.03, 0.6845, 0.1375, 0.1463, 0.45, 0.55]
    )
    assert list(sc.prior_std()) == pytest.approx([0.01] * 4 + [0.06, 0.01, 0.01, 0.05, 0.05])
    assert sc.sensors.joint.std_rad == 0.01 and sc.sensors.position.std_m == 0.05
    assert sc.simulation.dt_s == 0.01 and sc.simulation.duration_s == 100.0


def test_offset_percent_resolves_against_truth() -> None:
    sc = load_scenario(ROOT / "configs" / "both_sensors.yaml")
    assert list(sc.prior_mean()[4:]) == pytest.approx([0.68475, 0.1375, 0.14625, 0.45, 0.55])


def test_an_override_merges_into_its_section_and_means_the_same_in_a_sweep(tmp_path: Path) -> None:
    """with_overrides, a sweep's overrides and its dotted axis paths: one merge, key by key at any depth."""
    from robustrack.studies import sweep

    base = Scenario().with_overrides(sensors={"joint": {"std_rad": 0.02}}, prior={"a": {"std": 0.07}})
    nested = {"sensors": {"joint": {"enabled": False}}, "prior": {"a": {"offset_pct": 5.0}}, "plant": {"m2_kg": 1.2}}
    sc = base.with_overrides(**nested)
    # What was not named keeps its value: the encoders' noise, the prior's std, the other plant fields.
    assert not sc.sensors.joint.enabled and sc.sensors.joint.std_rad == 0.02
    assert sc.prior.a.offset_pct == 5.0 and sc.prior.a.estimate is None and sc.prior.a.std == 0.07
    assert sc.plant.m2_kg == 1.2 and sc.plant.m1_kg == Scenario().plant.m1_kg
    assert base.with_overrides(**{"sensors": {"joint.enabled": False}}).sensors.joint == sc.sensors.joint
    base_file = tmp_path / "base.yaml"
    base_file.write_text(base.to_yaml())
    for overrides in (nested, {"sensors.joint.enabled": False, "prior.a.offset_pct": 5.0, "plant.m2_kg": 1.2}):
        spec = {"base": "base.yaml", "overrides": overrides, "trials": 1, "seed": 0}
        spec["axes"] = [{"path": "simulation.duration_s", "values": [1.0]}]
        (tmp_path / "s.yaml").write_text(yaml.safe_dump(spec))
        point = sweep.load_sweep(tmp_path / "s.yaml").points[0]
        assert point.scenario == sc.with_overrides(simulation={"duration_s": 1.0, "seed": point.seed}), overrides


def test_an_override_replaces_a_table_whole_and_refuses_what_contradicts_itself() -> None:
    """A table by name (uncertainty.parameters, arm.prior.params) given as a mapping replaces the table; one
    entry or field of it by its dotted path changes that alone; a prior given both forms is refused."""
    box = Scenario().with_overrides(uncertainty={"parameters": {"a": {"pct": 10}, "L1_m": {"pct": 10}}})
    assert list(box.with_overrides(uncertainty={"parameters": {"b": {"pct": 5}}}).uncertainty.parameters) == ["b"]
    ranged = box.with_overrides(uncertainty={"parameters": {"a": {"range": [0.6, 0.65]}}}).uncertainty.parameters
    assert list(ranged) == ["a"] and ranged["a"].range == (0.6, 0.65) and ranged["a"].pct is None
    one = box.with_overrides(**{"uncertainty.parameters.a.pct": 5.0}).uncertainty.parameters
    assert one["a"].pct == 5.0 and one["L1_m"].pct == 10.0
    three = load_scenario(ROOT / "configs" / "three_link.yaml")
    a1 = three.with_overrides(**{"arm.prior.params.a1.estimate": 0.5}).arm.prior.params["a1"]
    assert a1.estimate == 0.5 and a1.offset_pct is None and a1.std == three.arm.prior.params["a1"].std
    with pytest.raises(ScenarioError, match="give exactly one of 'estimate'"):
        Scenario().with_overrides(prior={"a": {"offset_pct": 5.0, "estimate": 0.7}})
    with pytest.raises(ScenarioError, match=r"plant\.q0_rad\.5: no such field or list element"):
        Scenario().with_overrides(**{"plant.q0_rad.5": 1.0})
    q0 = [0.0, 1.0]
    assert Scenario().with_overrides(plant={"q0_rad": q0, "q0_rad.1": 1.2}).plant.q0_rad == (0.0, 1.2)
    assert q0 == [0.0, 1.0]  # the caller's list is not changed


@pytest.mark.parametrize(
    "name",
    sorted(
        str(p.relative_to(ROOT / "configs"))
        for p in [*(ROOT / "configs").glob("*.yaml"), *(ROOT / "configs" / "identify").glob("*.yaml")]
    ),
)
def test_config_files_load_and_round_trip(name: str) -> None:
    sc = load_scenario(ROOT / "configs" / name)
    assert Scenario.model_validate(yaml.safe_load(sc.to_yaml())) == sc


def test_the_3_link_sensor_groups_are_three_link_yaml_with_one_sensor_off() -> None:
    """configs/identify's files are the 3-link arm of three_link.yaml with one sensor disabled, nothing else."""
    base = load_scenario(ROOT / "configs" / "three_link.yaml")
    for off in ("position", "joint"):
        name = {"position": "joint_only", "joint": "position_only"}[off]
        sc = load_scenario(ROOT / "configs" / "identify" / f"three_link_{name}.yaml")
        assert sc == base.with_overrides(sensors={off: {"enabled": False}})


BAD = {
    "unknown_key": ("plant:\n  m3_kg: 1.0\n", "plant.m3_kg", "unknown field"),
    "misspelt_section": ("sensor:\n  joint: {enabled: false}\n", "sensor", "unknown field"),
    "wrong_type": ("simulation:\n  trials: many\n", "simulation.trials", "integer"),
    "out_of_range": ("plant:\n  m1_kg: -1.5\n", "plant.m1_kg", "greater than 0"),
    "negative_std": ("sensors:\n  position: {std_m: 0}\n", "sensors.position.std_m", "greater than 0"),
    "rate_not_dividing": ("sensors:\n  joint: {rate_hz: 30}\n", "sensors.joint.rate_hz", "does not divide"),
    "dt_too_large": ("simulation: {dt_s: 0.5, duration_s: 10}\n", "simulation.dt_s", "RK4"),
    "path_leaves_annulus": ("reference: {r_amp_m: 0.6}\n", "reference", "leaves the arm's reachable annulus"),
    "both_estimate_and_offset": ("prior:\n  a: {estimate: 0.6, offset_pct: 10, std: 0.06}\n", "prior.a", "exactly one"),
    "unstable_gain": (
        "controller:\n  K: [[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0]]\n",
        "controller.K",
        "not stabilising",
    ),
    "missing_gain_file": ("controller: {gain_file: nowhere.yaml}\n", "controller", "does not exist"),
    "yaml_syntax": ("plant: {m1_kg: 1.5\n", "", "YAML syntax error at line"),
    "not_a_mapping": ("- 1\n- 2\n", "", "must be a mapping"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scenario_file_message_names_file_and_field(case: str, tmp_path: Path) -> None:
    text, field, reason = BAD[case]
    path = tmp_path / f"{case}.yaml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert str(path) in msg
    if field:
        assert f"{field}: " in msg, msg
    assert reason in msg, msg
    # The CLI: one clear message, exit code 2, no traceback.
    res = runner.invoke(app, ["run", str(path), "--no-log"])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and reason.split()[0] in res.output


def test_path_message_gives_time_and_radius(tmp_path: Path) -> None:
    path = tmp_path / "far.yaml"
    path.write_text("reference: {r0_m: 0.8}\n")
    with pytest.raises(ScenarioError, match=r"at t = [0-9.]+ s, where its radius is 1\.0"):
        load_scenario(path)


def test_missing_file_exit_code_2() -> None:
    res = runner.invoke(app, ["run", "no/such/file.yaml"])
    assert res.exit_code == 2
    assert "no/such/file.yaml: no such file" in res.output


def test_config_show_and_schema() -> None:
    res = runner.invoke(app, ["config", "show", str(ROOT / "configs" / "joint_only.yaml")])
    assert res.exit_code == 0
    assert yaml.safe_load(res.output)["sensors"]["position"]["enabled"] is False
    res = runner.invoke(app, ["config", "schema", "--json"])
    assert res.exit_code == 0 and '"Scenario"' in res.output and "[kg]" in res.output


@pytest.mark.unit
def test_sampled_arms_that_cannot_follow_the_path_are_the_ones_outside_its_annulus() -> None:
    """The paper's path runs from 0.2 to 0.8 m from the base in 100 s: an arm with |L1 - L2| >= 0.2 m or
    L1 + L2 <= 0.8 m cannot follow it. Of the 200 sampled truths of seed 0, the 21 with |L1 - L2| > 0.2 m (the
    trials that fail at 29-35 s, docs/filter.md); and two hand-made arms either side of each edge."""
    import numpy as np

    from robustrack.model.reference import radius
    from robustrack.sim.system import sample_truth

    sc = Scenario().with_overrides(simulation={"trials": 200, "truth": "sampled"})
    truth = sample_truth(sc)
    bad, r_min, r_max = sc.unreachable(truth)
    t = np.linspace(0.0, 100.0, 10_001)
    assert r_min[0] == radius(t, sc.reference.path()).min() and r_max[0] == radius(t, sc.reference.path()).max()
    L1, L2 = truth[:, 3], truth[:, 4]
    np.testing.assert_array_equal(bad, (np.abs(L1 - L2) >= r_min) | (r_max >= L1 + L2))
    assert bad.sum() == 21 and bad[6] and not bad[0]
    lo, hi = r_min[0], r_max[0]
    arms = np.array([sc.true_params()] * 4)
    arms[:, 3:] = [[0.5, 0.5 + lo + 1e-3], [0.5, 0.5 + lo - 1e-3], [(hi - 1e-3) / 2] * 2, [(hi + 1e-3) / 2] * 2]
    assert sc.unreachable(arms)[0].tolist() == [True, False, True, False]


def test_run_says_before_simulating_how_many_sampled_arms_cannot_follow_the_path(tmp_path: Path) -> None:
    """A path that reaches its inner radius within the run (0.2 m at about 0.8 s at 5 rad/s): one note on stderr
    with the count and the first such trial's lengths."""
    sc = tmp_path / "fast.yaml"
    sc.write_text("reference: {omega0_rad_s: 5.0}\nsimulation: {truth: sampled}\n")
    res = runner.invoke(app, ["run", str(sc), "--duration", "1", "--trials", "50", "--no-log", "--json"])
    assert "note: 4 of 50 trials draw arms that cannot follow the path (trial 6: |L1 - L2| = 0.206 m" in res.output
    assert res.output.count("note:") == 1
