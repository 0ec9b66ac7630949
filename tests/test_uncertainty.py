"""The uncertainty section: validation, draws from the box, and batched design runs equal single runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy import stats

from robustrack.config import uncertainty
from robustrack.config.scenario import Scenario, ScenarioError, load_scenario, validate_scenario
from robustrack.model import chain
from robustrack.model import two_link as arm
from robustrack.sim import runner, simulate, system
from robustrack.studies import robust

pytestmark = pytest.mark.unit
ROOT = Path(__file__).resolve().parents[1]

PCT10 = {n: {"pct": 10} for n in ("a", "b", "d", "L1_m", "L2_m")}


def scenario(parameters: dict, **sections: dict) -> Scenario:
    data = {"uncertainty": {"parameters": parameters}, **sections}
    return validate_scenario(data)


def test_no_section_keeps_the_scenario_and_its_yaml() -> None:
    sc = Scenario()
    assert sc.uncertainty is None and "uncertainty" not in sc.to_yaml()
    sampled = sc.with_overrides(simulation={"truth": "sampled", "trials": 3})
    mean, std = sc.prior_mean()[4:], sc.prior_std()[4:]
    _, rngs = simulate.trial_rngs(0, 3)
    expected = mean + std * np.clip(np.stack([r.standard_normal(5) for r in rngs]), -3, 3)
    assert np.array_equal(system.sample_truth(sampled), expected)


def test_pct_ranges_are_about_the_nominal_plant_and_fixed_truth_is_nominal() -> None:
    sc = scenario(PCT10)
    nominal = np.array([0.6225, 0.125, 0.1625, 0.5, 0.5])
    assert np.allclose(sc.uncertain_bounds(), np.stack([0.9 * nominal, 1.1 * nominal], axis=1))
    assert np.allclose(system.sample_truth(sc.with_overrides(simulation={"trials": 2})), nominal)
    # The filter's prior does not move with the box: it is resolved against the nominal plant.
    assert np.array_equal(sc.prior_mean(), Scenario().prior_mean())


def test_sampled_truth_is_uniform_or_truncated_normal_on_the_ranges() -> None:
    params = {"a": {"range": [0.5, 0.7]}, "d": {"pct": 10, "distribution": "truncnormal", "std": 0.01}}
    sc = scenario(params, simulation={"truth": "sampled", "trials": 4000})
    truth = system.sample_truth(sc)
    assert stats.kstest(truth[:, 0], stats.uniform(0.5, 0.2).cdf).pvalue > 1e-3
    lo, hi = 0.9 * 0.1625, 1.1 * 0.1625
    ref = stats.truncnorm((lo - 0.1625) / 0.01, (hi - 0.1625) / 0.01, loc=0.1625, scale=0.01)
    assert stats.kstest(truth[:, 2], ref.cdf).pvalue > 1e-3
    assert np.all(truth[:, 1] == 0.125) and np.all(truth[:, 3:] == 0.5)  # not listed: the plant's
    # Trial k's draw depends on its seed only (the same as a one-trial run with seed + k).
    one = sc.with_overrides(simulation={"trials": 1, "seed": 17})
    assert np.array_equal(system.sample_truth(one)[0], truth[17])


def test_physical_parameters_enter_through_eq_18() -> None:
    params = {"m2_kg": {"pct": 20}, "r2_m": {"range": [0.2, 0.3]}, "L1_m": {"pct": 5}}
    sc = scenario(params, simulation={"truth": "sampled", "trials": 50})
    X = uncertainty.points(sc)
    truth = system.sample_truth(sc)
    p = sc.plant
    for x, t in zip(X, truth, strict=True):
        m2, r2, L1 = x
        expected = arm.abd_from_physical(L1, p.r1_m, r2, p.m1_kg, m2, p.I1_kgm2, p.I2_kgm2)
        assert np.allclose(t, [*expected, L1, p.L2_m], rtol=1e-14, atol=0)


@pytest.mark.parametrize(
    ("parameters", "extra", "message"),
    [
        ({}, {}, "lists no parameter"),
        ({"m3_kg": {"pct": 10}}, {}, "not an uncertain parameter"),
        ({"a": {"pct": 10}, "m1_kg": {"pct": 10}}, {}, "vary either the grouped"),
        ({"a": {"pct": 100}}, {}, "less than 100"),
        ({"a": {"pct": 10, "range": [0.5, 0.6]}}, {}, "exactly one"),
        ({"a": {"range": [0.6, 0.5]}}, {}, "low must be below high"),
        ({"a": {"pct": 10, "std": 0.01}}, {}, "truncnormal's"),
        ({"L1_m": {"range": [0.2, 0.5]}}, {}, "reachable annulus"),
        ({"b": {"range": [0.1, 0.4]}}, {}, "not positive definite"),
        ({"tachometer_std_rad_s": {"pct": 10}}, {}, "the tachometer sensor is off"),
        ({"a": {"pct": 10}}, {"at": {"a": 0.9}}, "outside its range"),
        ({"a": {"pct": 10}, "b": {"pct": 10}}, {"at": {"a": 0.6}}, "a value for each"),
    ],
)
def test_bad_sections_name_the_field(parameters: dict, extra: dict, message: str) -> None:
    with pytest.raises(ScenarioError, match=message) as exc:
        validate_scenario({"uncertainty": {"parameters": parameters, **extra}})
    assert "uncertainty" in str(exc.value)


def test_a_box_point_written_as_yaml_loads_back_to_the_same_numbers() -> None:
    params = {**PCT10, "position_std_m": {"range": [0.01, 0.1]}}
    sc = scenario(params, simulation={"truth": "sampled", "trials": 3, "seed": 5})
    x = uncertainty.points(sc)[2]
    replay = validate_scenario(yaml.safe_load(uncertainty.at_scenario(sc, x).to_yaml()))
    assert np.array_equal(replay.true_params(), system.sample_truth(sc)[2])
    assert float(uncertainty.trial_noise_std(replay)["position"]) == uncertainty.trial_noise_std(sc)["position"][2]
    assert set(uncertainty.trial_noise_std(sc)) == {"position"}  # the joint noise is not in the box


def test_a_design_in_one_batch_equals_each_point_run_alone_as_a_plain_scenario() -> None:
    """Points of physical parameters and noise levels against scenarios that set those fields directly."""
    params = {"m1_kg": {"pct": 10}, "I2_kgm2": {"pct": 10}, "L2_m": {"pct": 10}, "position_std_m": {"pct": 50}}
    sc = scenario(params, simulation={"duration_s": 1.0, "seed": 3})
    X = uncertainty.from_unit(sc, np.array([[0.1, 0.9, 0.3, 0.0], [0.7, 0.2, 1.0, 0.6], [0.5, 0.5, 0.5, 1.0]]))
    metrics = ("tracking_error_max_m", "nees_mean", "param_error_final_L2")
    ev = robust.evaluate(sc, X, metrics, seeds=2)
    for i, (m1, I2, L2, std) in enumerate(X):
        plain = validate_scenario(
            {
                "plant": {"m1_kg": m1, "I2_kgm2": I2, "L2_m": L2},
                "sensors": {"position": {"std_m": std}},
                "simulation": {"duration_s": 1.0, "seed": 3, "trials": 2},
            }
        )
        rep = runner.execute(plain, None, backend="numpy", workers=1)
        for j, name in enumerate(metrics):
            alone = [t[name] if name in t else abs(t["param_error_final"]["L2"]) for t in rep["per_trial"]]
            # Bit-identical, and common random numbers: seed 3 + j for every point.
            assert np.array_equal(ev.values[i, :, j], alone), (i, name)
    assert np.array_equal(ev.seeds, [3, 4])


def test_groups_bound_the_tasks_and_keep_every_point_once() -> None:
    groups = robust._groups(1000, 4, workers=2)
    assert [i for g in groups for i in g] == list(range(1000))
    assert max(len(g) for g in groups) * 4 <= robust.TASK_TRIALS and len(groups) >= 4
    assert len(robust._groups(10, 4, workers=8)) == 1  # not cut below MIN_TASK_TRIALS


# --- any arm: the 3-link arm's names (configs/three_link.yaml) -------------------------------------------------


def three_link(parameters: dict, **sections: dict) -> Scenario:
    data = load_scenario(ROOT / "configs" / "three_link.yaml").model_dump(mode="json")
    for name in ("plant", "prior"):
        data.pop(name)
    for name in ("param_noise_var", "estimated_params"):
        data["filter"].pop(name)
    data["uncertainty"] = {"parameters": parameters}
    for key, value in sections.items():
        data[key] = {**data.get(key, {}), **value}
    return validate_scenario(data)


def test_an_arms_physical_box_enters_through_its_own_chain() -> None:
    """Each point's truth equals the base parameters of a PlanarChain built with that point's links."""
    params = {"m2_kg": {"pct": 20}, "r3_m": {"pct": 10}, "I1_kgm2": {"pct": 30}, "L2_m": {"pct": 5}}
    sc = three_link(params, simulation={"truth": "sampled", "trials": 20})
    X, truth = uncertainty.points(sc), system.sample_truth(sc)
    for (m2, r3, i1, l2), t in zip(X, truth, strict=True):  # the links of configs/three_link.yaml
        ch = chain.PlanarChain((1.0, m2, 0.5), (0.5, l2, 0.25), (0.25, 0.2, r3), (i1, 0.0106667, 0.0026042))
        assert np.allclose(t, [*ch.base_parameters(), *ch.lengths], rtol=1e-14, atol=0)
    assert sc.model_param_names() == ("a1", "b2", "a2", "b3", "a3", "L1", "L2", "L3")
    # The filter's prior is resolved against the nominal arm, not the box point.
    assert np.array_equal(sc.prior_mean(), load_scenario(ROOT / "configs" / "three_link.yaml").prior_mean())


def test_an_arms_base_parameters_vary_directly_and_the_rest_stay_nominal() -> None:
    sc = three_link({"b3": {"pct": 3}, "L3_m": {"pct": 5}}, uncertainty={"at": {"b3": 0.0255, "L3_m": 0.26}})
    plain = load_scenario(ROOT / "configs" / "three_link.yaml")
    base = plain.true_params()
    assert np.array_equal(sc.true_params(), [*base[:3], 0.0255, base[4], 0.5, 0.4, 0.26])
    # The prior's offsets (+-10 %) are of the nominal arm, not of uncertainty.at's truth (docs/robustness.md).
    assert np.array_equal(sc.prior_mean(), plain.prior_mean())


@pytest.mark.parametrize(
    ("parameters", "message"),
    [
        ({"a": {"pct": 10}}, r"parameters.a: not an uncertain parameter; did you mean 'a\d'\? \(known: a1, b2, "),
        ({"m4_kg": {"pct": 10}}, "not an uncertain parameter"),
        ({"a1": {"pct": 5}, "m1_kg": {"pct": 5}}, "vary either the grouped a1, b2, a2, b3, a3"),
        # Slender rods are near the edge of what is physical: +-10 % on each base parameter on its own is not.
        ({n: {"pct": 10} for n in ("a1", "b2", "a2", "b3", "a3")}, "not positive definite"),
        ({"L3_m": {"range": [0.2, 0.6]}}, "narrow the ranges of L1_m, L2_m, L3_m"),
    ],
)
def test_an_arms_bad_sections_name_the_field(parameters: dict, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        three_link(parameters)


def test_orientation_noise_is_a_name_of_the_3_link_arm_only() -> None:
    assert "orientation_std_rad" in three_link({"L1_m": {"pct": 1}}).uncertain_units()
    with pytest.raises(ScenarioError, match="orientation_std_rad: not an uncertain parameter"):
        scenario({"orientation_std_rad": {"pct": 10}})


def test_the_3_link_mass_matrix_check_agrees_with_a_finer_grid() -> None:
    """Against the smallest eigenvalue of M on a grid 4 times finer, at corners of +-10 % and +-5 %."""
    base, L = chain.PlanarChain.three_link().base_parameters(), np.array([0.5, 0.4, 0.25])
    grid = np.linspace(-np.pi, np.pi, 96, endpoint=False)
    q = np.stack(np.meshgrid(grid, grid, indexing="ij"), axis=-1).reshape(-1, 2)
    q = np.concatenate([np.zeros((len(q), 1)), q], axis=1)
    for signs, pct in [((-1, 1, -1, 1, -1), 10), ((-1, 1, -1, 1, -1), 5), ((1, 1, 1, 1, 1), 10)]:
        beta = base * (1 + np.asarray(signs) * pct / 100)
        fine = np.linalg.eigvalsh(chain.mass_matrix(q, beta, L))[:, 0].min() > 0
        assert uncertainty.positive_definite(beta[None], L[None]) == fine, (signs, pct)
    assert not uncertainty.positive_definite((base * [0.9, 1.1, 0.9, 1.1, 0.9])[None], L[None])


def test_an_arm_design_in_one_batch_equals_each_point_run_alone_as_a_plain_arm() -> None:
    """Points of a mass, a length and the orientation noise against arm scenarios that set those fields."""
    params = {"m3_kg": {"pct": 20}, "L2_m": {"pct": 5}, "orientation_std_rad": {"pct": 50}}
    sensors = {"orientation": {"enabled": True}}
    sc = three_link(params, sensors=sensors, simulation={"duration_s": 0.3, "seed": 2})
    X = uncertainty.from_unit(sc, np.array([[0.1, 0.9, 0.3], [0.8, 0.0, 1.0]]))
    metrics = ("tracking_error_max_m", "param_error_final_b3")
    ev = robust.evaluate(sc, X, metrics, seeds=2)
    for i, (m3, L2, std) in enumerate(X):
        data = load_scenario(ROOT / "configs" / "three_link.yaml").model_dump(mode="json")
        data = {k: data[k] for k in ("arm", "controller", "filter", "reference")}
        for name in ("param_noise_var", "estimated_params"):
            data["filter"].pop(name)
        data["arm"]["links"][2]["mass_kg"], data["arm"]["links"][1]["length_m"] = m3, L2
        data["sensors"] = {"orientation": {"enabled": True, "std_rad": std}}
        data["simulation"] = {"duration_s": 0.3, "seed": 2, "trials": 2}
        # The prior's offsets are resolved against the nominal arm in the study: the plain arm gives them absolute.
        data["arm"]["prior"]["params"] = {
            n: {"estimate": float(m), "std": float(s)}
            for n, m, s in zip(sc.model_param_names(), sc.prior_mean()[6:], sc.prior_std()[6:], strict=True)
        }
        rep = runner.execute(validate_scenario(data), None, backend="numpy", workers=1)
        for j, name in enumerate(metrics):
            alone = [t[name] if name in t else abs(t["param_error_final"]["b3"]) for t in rep["per_trial"]]
            assert np.array_equal(ev.values[i, :, j], alone), (i, name)


def test_a_3_link_box_whose_wrist_nears_the_base_between_its_corners_is_refused() -> None:
    """The wrist's distance from the base is convex in L3: with the path's position fixed and theta swinging
    +-0.2 rad about the path's polar angle, L3 in [0.3, 0.72] m puts the wrist on the base at L3 = 0.5 m while
    at both ends of the range it is farther than |L1 - L2| = 0.1 m, so the box's corners alone would pass it."""
    still = {"r_amp_m": 0.0, "omega0_rad_s": 0.0, "omega_dot_rad_s": 0.0}
    sc = three_link({"L3_m": {"range": [0.2, 0.3]}}, reference=still)  # a box that reaches
    t = np.linspace(0.0, sc.simulation.duration_s, 1001)
    for L3 in (0.3, 0.72):
        assert np.all(sc._reach_radius(t, np.array([0.5, 0.4, L3])) > 0.1), L3
    with pytest.raises(ScenarioError, match=r"within the box the path \(7.85e-17 to"):
        three_link({"L3_m": {"range": [0.3, 0.72]}}, reference=still)


def test_a_2_link_arm_sections_certificate_is_synth_gains_for_an_arm() -> None:
    """An arm section's worst case is certified as synth-gain designs its K (the chain's polytopic LMI over the
    path's joint range), not through the paper's plant section, whose default lengths it does not use."""
    arm_section = {
        "links": [
            {"mass_kg": 1.5, "length_m": 0.7, "com_m": 0.2, "inertia_kgm2": 0.15},
            {"mass_kg": 1.0, "length_m": 0.5, "com_m": 0.25, "inertia_kgm2": 0.1},
        ],
        "q0_rad": [0.0, 2.2],
        "prior": {
            "q_rad": [0.0, 2.2],
            "q_std_rad": [0.01, 0.01],
            "w_std_rad_s": [0.01, 0.01],
            "params": {n: {"offset_pct": 5, "std": 0.01} for n in ("a1", "b2", "a2", "L1", "L2")},
        },
    }
    sc = validate_scenario(
        {"arm": arm_section, "reference": {"r_amp_m": 0.05}, "uncertainty": {"parameters": {"m2_kg": {"pct": 10}}}}
    )
    cert = robust.certificate_at(sc, sc.uncertain_bounds()[:, 1], n=200)
    assert cert["method"].startswith("polytopic") and cert["covered"] == cert["lmi_feasible"]
