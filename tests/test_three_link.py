"""The arm as data in the loop: a 3-link arm with the pose task, and the 2-link chain against the closed forms."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import Collect, assert_same_metrics, metrics_of
from scipy.linalg import expm

from robustrack.config import build
from robustrack.config.scenario import Scenario, ScenarioError, load_scenario, validate_scenario
from robustrack.control import gain
from robustrack.estimation import ukf
from robustrack.model import chain
from robustrack.model import control_law as control
from robustrack.model.arm import Chain, TwoLink
from robustrack.model.layout import StateLayout
from robustrack.sim import simulate

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]
THREE = ROOT / "configs" / "three_link.yaml"
HAS_JAX = importlib.util.find_spec("jax") is not None


def _three(**sections: dict) -> Scenario:
    return load_scenario(THREE).with_overrides(**sections)


def _paper_as_arm(**extra: dict) -> dict:
    """The paper's scenario (Table 2, Table 5 read as absolute estimates) written as a 2-link ``arm`` section."""
    p, pr = Scenario().plant, Scenario().prior
    links = [
        {"mass_kg": m, "length_m": L, "com_m": r, "inertia_kgm2": i}
        for m, L, r, i in ((p.m1_kg, p.L1_m, p.r1_m, p.I1_kgm2), (p.m2_kg, p.L2_m, p.r2_m, p.I2_kgm2))
    ]
    names = ("a1", "b2", "a2", "L1", "L2")
    params = {n: {"estimate": q.estimate, "std": q.std} for n, q in zip(names, pr.param_priors(), strict=True)}
    arm = {
        "links": links,
        "q0_rad": list(p.q0_rad),
        "prior": {
            "q_rad": list(pr.q_rad),
            "q_std_rad": list(pr.q_std_rad),
            "w_rad_s": list(pr.w_rad_s),
            "w_std_rad_s": list(pr.w_std_rad_s),
            "params": params,
        },
    }
    return {"arm": arm, **extra}


# ----------------------------------------------------------------------------- model and scenario


def test_three_link_scenario_is_the_documented_arm() -> None:
    sc = load_scenario(THREE)
    lay = build.layout(sc)
    assert build.arm_model(sc) == Chain(3, "pose")
    assert lay.names == ("q1", "q2", "q3", "w1", "w2", "w3", "a1", "b2", "a2", "b3", "a3", "L1", "L2", "L3")
    np.testing.assert_allclose(sc.true_params()[:5], chain.PlanarChain.three_link().base_parameters(), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(sc.controller.K), control.paper_gain(3))
    # The log's state names give the same layout back.
    assert StateLayout.from_names(lay.names) == lay


def test_paper_scenario_keeps_the_closed_forms() -> None:
    assert build.arm_model(Scenario()) == TwoLink()
    assert build.layout(Scenario()) == StateLayout()


@pytest.mark.parametrize(
    ("sections", "message"),
    [
        ({"plant": {"m1_kg": 2.0}}, "the arm section replaces plant and prior"),
        ({"controller": {"K": control.PAPER_K}}, "a 3-link arm has 3 task outputs, so K is 3x9"),
        ({"reference": {"r0_m": 0.8}}, "the wrist's distance from the base"),
        ({"arm": {"estimated_params": ["a1", "d"]}}, "estimated_params: must be distinct names of a1, b2"),
    ],
)
def test_bad_arm_scenarios_name_the_problem(sections: dict, message: str) -> None:
    data = load_scenario(THREE).model_dump(mode="json")
    data.pop("uncertainty")
    for k, v in sections.items():
        data[k] = {**data[k], **v}
    with pytest.raises(ScenarioError, match=message):
        validate_scenario(data)


def test_arm_prior_must_name_every_parameter() -> None:
    data = _paper_as_arm()
    del data["arm"]["prior"]["params"]["b2"]
    with pytest.raises(ScenarioError, match="give the prior of b2"):
        validate_scenario(data)


def test_solve_square_equals_lapack_and_right_divide3_equals_inverse() -> None:
    rng = np.random.default_rng(4)
    J, v = rng.normal(size=(50, 3, 3)), rng.normal(size=(50, 3))
    np.testing.assert_allclose(
        control.solve_square(J, v, np.zeros(50, bool)), np.linalg.solve(J, v[..., None])[..., 0], rtol=1e-10
    )
    A = rng.normal(size=(50, 3, 3))
    S, C = A @ A.transpose(0, 2, 1) + np.eye(3), rng.normal(size=(50, 14, 3))
    np.testing.assert_allclose(ukf._right_divide(C, S), C @ np.linalg.inv(S), rtol=1e-10, atol=1e-13)


def test_pose_control_law_cancels_the_three_link_dynamics() -> None:
    """With exact estimates, ``J dw/dt + (dJ/dt) w = ddz_ref - K x_e``: e''' = K x_e for (x, y, theta)."""
    rng = np.random.default_rng(1)
    arm = chain.PlanarChain.three_link()
    beta, L = arm.base_parameters(), np.asarray(arm.lengths)
    model = Chain(3, "pose")
    q = np.stack([rng.uniform(-3, 3, 20), rng.uniform(0.5, 2.6, 20), rng.uniform(-2, 2, 20)], axis=-1)
    w, x_e, ddz = rng.normal(size=(20, 3)), rng.normal(size=(20, 9)), rng.normal(size=(20, 3))
    K = control.paper_gain(3)
    u, singular = control.control_law(K, x_e, ddz, q, w, beta, L, 0.05, model)
    assert not singular.any()
    dw = chain.forward_dynamics(q, w, u, beta, L)
    e3 = ddz - chain.jdot_w(q, w, L, "pose") - np.einsum("nij,nj->ni", chain.jacobian(q, L, "pose"), dw)
    np.testing.assert_allclose(e3, x_e @ K.T, atol=1e-10)


# ----------------------------------------------------------------------------- the closed loop


def test_three_link_perfect_loop_follows_its_linear_error_dynamics() -> None:
    """Mode 'perfect': the pose error (x, y, theta) obeys dx_e/dt = (A + B0 K) x_e up to the sampled control."""
    sc = _three(simulation={"dt_s": 0.0025, "duration_s": 1.0, "substeps": 1})
    sc = sc.model_copy(update={"mode": "perfect"})
    sink = Collect()
    simulate.run(sc, [sink])
    t, e1 = sink["t"], sink["z_ref"] - sink["z"][:, 0]
    assert e1.shape[-1] == 3
    K = np.asarray(sc.controller.K)
    A, B0 = control.error_dynamics_matrices(3)
    x0 = np.concatenate([sink["dz_ref"][0], e1[0], np.zeros(3)])  # the arm starts at rest, no integral
    lin = np.stack([expm((A + B0 @ K) * ti) @ x0 for ti in t])
    assert np.abs(lin[:, 3:6] - e1).max() / np.abs(e1).max() < 5e-3


def test_two_link_chain_in_the_loop_equals_the_closed_forms() -> None:
    """The paper's scenario through the generic chain (an ``arm`` section) gives the paper's numbers to 1e-9."""
    sims = {"simulation": {"duration_s": 2.0, "trials": 2}}
    paper = Scenario().with_overrides(**sims)
    generic = validate_scenario({**_paper_as_arm(), **sims})
    assert build.arm_model(generic) == Chain(2, "position")
    a, b = Collect(), Collect()
    simulate.run(paper, [a])
    simulate.run(generic, [b])
    for name in ("z", "u", "x_hat", "P_diag", "nees"):
        np.testing.assert_allclose(b[name], a[name], rtol=1e-9, atol=1e-12, err_msg=name)


def test_three_link_filter_run_metrics_match_the_log(tmp_path: Path) -> None:
    """The CLI run on the 3-link arm: the pose's orientation error metric equals the log's series."""
    from typer.testing import CliRunner

    from robustrack.cli.app import app
    from robustrack.io.log import read_log

    out = tmp_path / "t3.h5"
    res = CliRunner().invoke(app, ["run", str(THREE), "--duration", "12", "--trials", "2", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    per_trial = json.loads(res.stdout)["per_trial"]
    log = read_log(out)
    s = log.series
    assert s["z"].shape[-1] == 3 and s["y_pos"].shape[-1] == 2 and s["x_hat"].shape[-1] == 14
    after = log.time >= 10.0 - 1e-9
    theta = np.abs(s["z_ref"][after, None, 2] - s["z"][after, :, 2]).max(axis=0)
    track = np.linalg.norm(s["z_ref"][:, None, :2] - s["z"][..., :2], axis=-1).max(axis=0)
    for i, m in enumerate(per_trial):
        assert m["orientation_error_max_after_10s_rad"] == pytest.approx(theta[i], rel=1e-12)
        assert m["tracking_error_max_m"] == pytest.approx(track[i], rel=1e-12)
        assert set(m["param_error_final"]) == {"a1", "b2", "a2", "b3", "a3", "L1", "L2", "L3"}


@pytest.mark.skipif(not HAS_JAX, reason="JAX not installed")
def test_three_link_jax_equals_numpy() -> None:
    """Every sensor of the 3-link arm on (the orientation's 1-D update included), on both backends."""
    on = {"enabled": True}
    # 3 trials: one padding trial in JAX's block of 4; 1 s: every sensor fires at its rate; JAX's cost is tracing.
    sc = _three(simulation={"duration_s": 1.0, "trials": 3}, sensors={"orientation": on, "tachometer": on})
    a, b = Collect(), Collect()
    ours, _, _ = metrics_of(sc, "numpy", (a,))
    # The pose's metrics folded on the devices while the records also go to a sink.
    theirs, _, res = metrics_of(sc, "jax", (b,))
    for name in ("z", "u", "x_hat", "P_diag"):
        np.testing.assert_allclose(b[name], a[name], rtol=1e-8, atol=1e-11, err_msg=name)
    assert "orientation_error_max_after_10s_rad" in theirs[0] and "x_hat" in res.extras["records_to_host"]
    assert_same_metrics(ours, theirs)


# ----------------------------------------------------------------------------- the gain


def test_path_joint_ranges_hold_the_initial_pose() -> None:
    sc = load_scenario(THREE)
    (lo2, hi2), (lo3, hi3) = gain.path_joint_ranges(sc, margin=0.0)
    q0 = sc.initial_state()
    assert lo2 - 1e-2 <= q0[1] <= hi2 + 1e-2
    assert -np.pi <= lo3 <= np.angle(np.exp(1j * q0[2])) <= hi3 <= np.pi


@pytest.mark.e2e  # two whole LMI syntheses through the command
def test_synth_gain_for_the_three_link_arm(tmp_path: Path) -> None:
    """A 3x9 K certified over truth +- 10 %; over the prior box (up to 20 % off) the LMI is refused, exit 1."""
    from typer.testing import CliRunner

    from robustrack.cli.app import app
    from robustrack.config.scenario import load_gain_file

    out = tmp_path / "g3.yaml"
    args = ["synth-gain", str(THREE), "--samples", "1000", "--out", str(out)]
    res = CliRunner().invoke(app, [*args, "--box-pct", "10", "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    K = np.asarray(load_gain_file(out)["K"])
    assert K.shape == (3, 9) and report["certified"] and report["estimates"] == "truth +- 10 %"
    A, B0 = control.error_dynamics_matrices(3)
    assert np.linalg.eigvals(A + B0 @ K).real.max() < -0.1 + 1e-6
    refused = CliRunner().invoke(app, [*args[:-1], str(tmp_path / "g_prior.yaml")])
    assert refused.exit_code == 1 and "No gain file was written" in refused.output
    assert not (tmp_path / "g_prior.yaml").exists()


def test_orientation_sensor_measures_theta_with_its_own_noise_stream() -> None:
    """The new sensor: y_theta - (q1 + q2 + q3) is its noise (std as configured); enabling it leaves the joint
    encoders' noise draws bit for bit as they were (their own stream), though the loop then differs."""
    sim = {"duration_s": 2.0, "trials": 4}
    off = _three(simulation=sim)
    on = _three(simulation=sim, sensors={"orientation": {"enabled": True, "std_rad": 0.02}})
    a, b = Collect(), Collect()
    simulate.run(off, [a])
    simulate.run(on, [b])
    assert "y_theta" not in a.chunks[0]
    noise = b["y_theta"][..., 0] - b["q"].sum(axis=-1)
    assert noise.std() == pytest.approx(0.02, rel=0.1)
    assert np.abs(b["q"] - a["q"]).max() > 1e-6  # the loop did change
    np.testing.assert_allclose(b["y_joint"] - b["q"], a["y_joint"] - a["q"], rtol=0, atol=1e-15)


def test_orientation_sensor_needs_the_pose_task() -> None:
    with pytest.raises(ScenarioError, match="only a 3-link arm has"):
        Scenario().with_overrides(sensors={"orientation": {"enabled": True}})


def test_kappa_is_checked_against_the_layouts_state_count() -> None:
    """n + kappa > 0 for the scenario's n: kappa = -12 is valid for the 3-link arm's 14 states, not for 9."""
    assert _three(filter={"kappa": -12.0}).filter.kappa == -12.0
    with pytest.raises(ScenarioError, match="n = 9 estimated states"):
        Scenario().with_overrides(filter={"kappa": -12.0})


def test_overriding_the_gain_file_takes_its_k(tmp_path: Path) -> None:
    """with_overrides(controller={"gain_file": F}) on a resolved scenario (which holds a K) takes F's K."""
    from robustrack.io.log import write_gain_file

    K = 2.0 * control.paper_gain(3)
    write_gain_file(tmp_path / "g.yaml", {"K": K.tolist()})
    sc = load_scenario(THREE).with_overrides(controller={"gain_file": str(tmp_path / "g.yaml")})
    np.testing.assert_array_equal(np.asarray(sc.controller.K), K)


@pytest.mark.e2e  # a whole sweep of the 3-link arm
def test_a_sweep_over_the_three_link_arm_stores_its_parameters(tmp_path: Path) -> None:
    """The store's parameter axis and per-parameter metrics are the arm's (8), equal to a run of the point."""
    from concurrent.futures import ThreadPoolExecutor

    from robustrack.sim.runner import execute
    from robustrack.studies import sweep

    text = (
        f"base: {THREE}\noverrides: {{simulation.duration_s: 11}}\ntrials: 2\nseed: 4\n"
        "axes:\n  - {path: sensors.position.std_m, values: [0.02, 0.08]}\n"
    )
    (tmp_path / "s.yaml").write_text(text)
    resolved = sweep.load_sweep(tmp_path / "s.yaml")
    with ThreadPoolExecutor(2) as ex:
        sweep.run_sweep(resolved, tmp_path / "s.zarr", ex)
    ds = sweep.open_store(tmp_path / "s.zarr")
    assert list(ds["param"].values) == ["a1", "b2", "a2", "b3", "a3", "L1", "L2", "L3"]
    assert ds["param_error_final_L3"].attrs["units"] == "m" and ds["param_error_final_b3"].attrs["units"] == "kg m^2"
    report = execute(sweep.point_scenario(resolved.source, 1), None)
    for trial, m in enumerate(report["per_trial"]):
        assert ds["param_error_final_L3"].values[1, trial] == m["param_error_final"]["L3"]
        assert ds["orientation_error_max_after_10s_rad"].values[1, trial] == m["orientation_error_max_after_10s_rad"]
    np.testing.assert_array_equal(ds["true_params"].values[1, 0], load_scenario(THREE).true_params())


def test_an_arm_scenario_round_trips_through_yaml_without_the_unused_sections() -> None:
    import yaml

    sc = load_scenario(THREE)
    data = yaml.safe_load(sc.to_yaml())
    assert "plant" not in data and "prior" not in data and "param_noise_var" not in data["filter"]
    assert validate_scenario(data) == sc


def test_square_root_ukf_equals_the_ukf_on_the_three_link_arm() -> None:
    on = {"enabled": True}
    sections = {"simulation": {"duration_s": 1.0, "trials": 2}, "sensors": {"orientation": on, "tachometer": on}}
    a, b = Collect(), Collect()
    simulate.run(_three(**sections), [a])
    simulate.run(_three(**sections, filter={"kind": "srukf"}), [b])
    np.testing.assert_allclose(b["x_hat"], a["x_hat"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(b["P_diag"], a["P_diag"], rtol=1e-7, atol=1e-15)


# ----------------------------------------------------------------------------- studies and logs of an arm


def test_paper_studies_do_not_offer_the_pose_metric() -> None:
    """The orientation metric exists for a 3-link arm only (worst-case --metric it on the paper: KeyError)."""
    from robustrack.studies import robust

    paper = robust.metric_names(Scenario())
    assert "orientation_error_max_after_10s_rad" not in paper
    assert "param_error_final_a" in paper
    three = robust.metric_names(load_scenario(THREE))
    assert "orientation_error_max_after_10s_rad" in three
    assert "param_error_final_a3" in three
    assert robust.check_metric(Scenario(), "orientation_error_max_after_10s_rad") is not None


def test_log_of_a_two_link_arm_section_keeps_its_parameter_names(tmp_path: Path) -> None:
    """A 2-link arm estimating only L1, L2 has state names like the paper's; the log's model_params attribute
    keeps a1, b2, a2 (read back as the paper's a, b, d before, mislabelling true_params and the figures)."""
    from robustrack.io.log import read_log
    from robustrack.sim.runner import execute

    data = _paper_as_arm()
    data["arm"]["estimated_params"] = ["L1", "L2"]
    sc = validate_scenario(data).with_overrides(simulation={"duration_s": 0.2})
    execute(sc, tmp_path / "a.h5")
    log = read_log(tmp_path / "a.h5")
    assert log.layout == build.layout(sc)
    assert log.layout.model_params == ("a1", "b2", "a2", "L1", "L2")
    assert set(log.metrics["per_trial"][0]["param_error_final"]) == set(log.layout.model_params)


@pytest.mark.parametrize("where", ["q0_rad", "w0_rad_s", "prior.q_rad", "prior.q_std_rad", "prior.w_std_rad_s"])
def test_empty_arm_vectors_are_refused(where: str) -> None:
    """An empty per-joint vector is a wrong length too (it reached the layout and raised an IndexError)."""
    data = load_scenario(THREE).model_dump(mode="json")
    data.pop("uncertainty")
    section = data["arm"]["prior"] if where.startswith("prior.") else data["arm"]
    section[where.removeprefix("prior.")] = []
    with pytest.raises(ScenarioError, match=f"{where}: give 3 values, one per joint \\(got 0\\)"):
        validate_scenario(data)


def test_empty_estimated_params_estimate_none() -> None:
    """``arm.estimated_params: []`` holds every parameter at its prior, as ``filter.estimated_params: []`` does."""
    sc = _three(arm={"estimated_params": []})
    assert sc.estimated_params() == ()
    assert build.layout(sc).n_state == 6
    assert Scenario().with_overrides(filter={"estimated_params": []}).estimated_params() == ()


def test_right_divide_of_a_scalar_innovation_is_a_division() -> None:
    rng = np.random.default_rng(7)
    C, S = rng.normal(size=(5, 14, 1)), 1.0 + rng.uniform(size=(5, 1, 1))
    np.testing.assert_allclose(ukf._right_divide(C, S), C @ np.linalg.inv(S), rtol=1e-14)
