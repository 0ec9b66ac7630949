"""robustrack identify: the bound along the closed loop's true trajectories, checked against closed forms, a plain
loop written here, and the paper's finding (joint encoders alone cannot learn L1, L2); the CLI in-process."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import Collect
from typer.testing import CliRunner

from robustrack.cli.app import app
from robustrack.config.scenario import Scenario, load_scenario
from robustrack.loop import closed_loop
from robustrack.sim import simulate
from robustrack.sim.system import compose
from robustrack.studies import identify as ident

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]
cli = CliRunner()


def _short(name: str, **sim: object) -> Scenario:
    return load_scenario(ROOT / "configs" / f"{name}.yaml").with_overrides(
        simulation={"duration_s": 2.0, "trials": 3, **sim}
    )


def test_joint_encoders_alone_learn_nothing_about_the_lengths_the_bound_is_the_prior_random_walk() -> None:
    """h = q does not depend on L1, L2 and neither do the paper's dynamics: the lengths' bound is their prior
    variance plus k steps of their random walk (to the central differences' rounding of their identity rows,
    about 1e-11 a step; dropping the walk's variance would be off by 4e-8); the measurements' information has
    rank 3 of 5."""
    sc = _short("joint_only")
    r = ident.identify(sc)
    lay = compose([sc]).layout
    P0, q = sc.prior_std() ** 2, sc.param_noise_var()
    k = np.round(r.times_s / sc.simulation.dt_s)
    for name in ("L1", "L2"):
        i, m = lay.index(name), sc.model_param_names().index(name)
        np.testing.assert_allclose(r.bound_std[:, i], np.sqrt(P0[i] + k * q[m]), rtol=1e-9)
    # Without process noise (the plant as simulated) the lengths keep their prior; every bound is lower (the
    # Riccati recursion is monotone in Q).
    none = ident.identify(sc, process_noise="none")
    for name in ("L1", "L2"):
        i = lay.index(name)
        np.testing.assert_allclose(none.bound_std[:, i], np.sqrt(P0[i]), rtol=1e-9)
    assert np.all(none.bound_std <= r.bound_std * (1 + 1e-12))
    assert np.all(none.bound_std[-1, lay.p][:3] < r.bound_std[-1, lay.p][:3])
    d = ident.report(r, sc, "joint_only", (1.0, 2.0))["fisher"]
    assert d["rank"] == 3 and sorted(d["unobservable"]) == ["L1", "L2"], d
    both = ident.report(ident.identify(_short("both_sensors")), sc, "both", (2.0,))["fisher"]
    assert both["rank"] == 5 and both["unobservable"] == [] and both["condition_number"] > 1


def _plain_bound(sc: Scenario, records: Collect, trial: int) -> np.ndarray:
    """The bound of one trial by a plain loop: forward differences (not the package's central ones) of the
    filter's model, the information form with explicit inverses, the measurements in the loop's order."""
    system = compose([sc])
    p, tr, lay = system.params, system.trial, system.layout
    q, w, u = records["q"][:, trial], records["w"][:, trial], records["u"][:, trial]
    truth = tr.truth[trial]

    def jac(g: object, z: np.ndarray) -> np.ndarray:
        h = 1e-7 * np.maximum(1.0, np.abs(z))
        g0 = g(z[None])[0]  # type: ignore[operator]
        cols = [(g((z + h[j] * np.eye(len(z))[j])[None])[0] - g0) / h[j] for j in range(len(z))]  # type: ignore[operator]
        return np.stack(cols, axis=-1)

    B, out = np.asarray(tr.P0, dtype=float).copy(), []
    for k in range(len(q)):
        z = lay.augment(np.concatenate([q[k], w[k]]), truth)
        for s in p.sensors:
            if np.isnan(records[s.record][k, trial, 0]):
                continue
            H = jac(closed_loop.measurement_model(s, p), z)
            B = np.linalg.inv(np.linalg.inv(B) + H.T @ np.diag(1.0 / np.asarray(tr.std[s.name]) ** 2) @ H)
        out.append(np.diag(B).copy())
        F = jac(closed_loop.process_model(p, u[k]), z)
        B = F @ B @ F.T + p.Q
    return np.asarray(out)


def test_the_bound_equals_a_plain_loop_of_it_on_the_recorded_trajectory() -> None:
    """Slower sensor rates than the step rate (position at 50 Hz, joints at 25 Hz), so that the order of the
    measurements and the predictions and the schedule are tested; per trial, to the forward differences' 1e-5."""
    sc = _short("both_sensors").with_overrides(
        sensors={"position": {"rate_hz": 50.0}, "joint": {"rate_hz": 25.0}}, simulation={"duration_s": 0.5}
    )
    system = compose([sc])
    keep = np.arange(system.n_records)
    sink, records = ident.BoundSink(system, keep), Collect()
    simulate.run_system(system, [sink, records])
    for trial in range(system.trials):
        np.testing.assert_allclose(sink.stored["bound"][:, trial], _plain_bound(sc, records, trial), rtol=1e-5)
    err = (records["x_hat"] - lay_augment(system, records)) ** 2
    np.testing.assert_array_equal(sink.stored["err2"], err)
    np.testing.assert_array_equal(sink.stored["reported"], records["P_diag"])


def lay_augment(system: object, records: Collect) -> np.ndarray:
    lay, truth = system.layout, system.trial.truth  # type: ignore[attr-defined]
    x = np.concatenate([records["q"], records["w"]], axis=-1)
    return lay.augment(x, np.broadcast_to(truth, (*x.shape[:2], truth.shape[-1])))


def test_the_posterior_bound_of_one_trial_is_its_trajectorys() -> None:
    """One trial: the recursion of the mean information is the trajectory's own (the information form with
    the mean Jacobian against the Joseph form per trial); several trials with their own truths: they differ."""
    one = ident.identify(_short("position_only", trials=1))
    np.testing.assert_allclose(one.bound_std_mean_information, one.bound_std, rtol=1e-8)
    many = ident.identify(_short("position_only", truth="sampled", trials=4))
    assert not np.allclose(many.bound_std_mean_information, many.bound_std, rtol=1e-6)  # they differ with the truths


def test_a_failed_trial_is_left_out_of_the_filters_numbers(monkeypatch: pytest.MonkeyPatch) -> None:
    sinks: list[ident.BoundSink] = []

    class Kept(ident.BoundSink):
        def __init__(self, *a: object) -> None:
            super().__init__(*a)  # type: ignore[arg-type]
            sinks.append(self)

    real = ident.simulate.run_system
    monkeypatch.setattr(ident, "BoundSink", Kept)
    # Trial 1's covariance corrupted at step 30: it fails there (robustrack.sim.simulate's fault injection).
    monkeypatch.setattr(ident.simulate, "run_system", lambda *a, **k: real(*a, force_covariance_failure={1: 30}, **k))
    r = ident.identify(_short("both_sensors"))
    assert r.ok.tolist() == [True, False, True]
    err2 = sinks[0].stored["err2"]
    np.testing.assert_array_equal(r.rms_error, np.sqrt(err2[:, [0, 2]].mean(axis=1)))
    assert ident.report(r, _short("both_sensors"), "x", (1.0,))["trials_failed"] == 1


def test_the_report_reduces_over_the_trials_that_did_not_fail() -> None:
    sc = _short("both_sensors", truth="sampled")
    r = ident.identify(sc, (1.0, 2.0))
    rep = ident.report(r, sc, "x", (1.0, 2.0))
    assert rep["times_s"] == [1.0, 2.0] and rep["trials"] == 3 and rep["trials_failed"] == 0
    a = rep["params"]["a"]
    assert a["unit"] == "kg m^2" and rep["params"]["L1"]["unit"] == "m"
    np.testing.assert_allclose(a["efficiency"], np.asarray(a["rms_error"]) / np.asarray(a["bound_std"]))
    np.testing.assert_allclose(a["honesty"], np.asarray(a["reported_std"]) / np.asarray(a["rms_error"]))
    # A bound below the prior once the position has been seen (both sensors learn every parameter).
    assert all(v < s for v, s in zip(a["bound_std"], (sc.prior_std()[4],) * 2, strict=True))
    assert ident.default_times(100.0) == (1.0, 10.0, 100.0) and ident.default_times(10.0) == (1.0, 10.0)


def test_identify_cli_prints_json_and_writes_a_store_with_the_same_numbers(tmp_path: Path) -> None:
    import xarray as xr

    files = [str(ROOT / "configs" / f"{n}.yaml") for n in ("both_sensors", "joint_only")]
    out = tmp_path / "id.zarr"
    args = ["identify", *files, "--duration", "1", "--trials", "2", "--times", "0.5,1", "--out", str(out), "--json"]
    res = cli.invoke(app, args)
    assert res.exit_code == 0, res.output
    reps = json.loads(res.output)
    assert [r["sensors"] for r in reps] == [["joint", "position"], ["joint"]]
    assert all(0 < r["bound_s"] < r["wall_time_s"] for r in reps)  # the bound's share of the run's time
    ds = xr.open_zarr(out)
    assert ds.attrs["robustrack_study"] == "identify" and list(ds["scenario"].values) == files
    for rep in reps:
        got = ds["bound_std"].sel(scenario=rep["scenario"], state="L1").sel(time=rep["times_s"], method="nearest")
        np.testing.assert_allclose(got.values, rep["params"]["L1"]["bound_std"], rtol=1e-12)
    assert str(ds["state_units"].sel(state="L1").values) == "m"
    # The same --out again replaces the store (robustrack wrote it); a directory of someone else's, never.
    assert cli.invoke(app, args).exit_code == 0
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    res = cli.invoke(app, ["identify", "--duration", "1", "--out", str(other)])
    assert res.exit_code == 2 and "is not a robustrack study store" in res.output


def test_identify_filter_option_bounds_each_estimator_in_the_loop() -> None:
    """--filter replaces filter.kind: the EKF's reported std is its own, not the UKF's, and the report says which."""
    args = ["identify", "--duration", "0.3", "--trials", "1", "--times", "0.3", "--json"]
    ukf, ekf = (json.loads(cli.invoke(app, [*args, "--filter", k]).output)[0] for k in ("ukf", "ekf"))
    assert (ukf["filter"], ekf["filter"]) == ("ukf", "ekf")
    assert ekf["params"]["a"]["reported_std"] != ukf["params"]["a"]["reported_std"]


def test_a_filter_the_scenario_cannot_take_is_one_line(tmp_path: Path) -> None:
    """--filter ekf on a scenario with the UKF's propagated sigma points: the scenario's own message, exit 2."""
    sc = tmp_path / "propagated.yaml"
    sc.write_text("filter: {update_sigma_points: propagated}\n")
    res = cli.invoke(app, ["identify", str(sc), "--filter", "ekf", "--duration", "0.1"])
    assert res.exit_code == 2 and f"{sc} with --filter ekf: filter.update_sigma_points" in res.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["configs/perfect.yaml"], "mode 'perfect' runs no filter: nothing to bound"),
        (["--duration", "2", "--times", "1,3"], "--times: 3 s is not within <default>'s duration, 0 to 2 s"),
        (["--times", "1,x"], "--times: give times in seconds separated by commas"),
        (["--backend", "gpu"], "--backend: 'gpu' is not one of numpy, jax"),
        (["--process-noise", "some"], "--process-noise: 'some' is not one of scenario, none"),
        (["--filter", "kf"], "--filter: 'kf' is not one of ukf, srukf, ekf"),
        (["--trials", "0"], "simulation.trials"),
        (["--truth", "random"], "simulation.truth: 'random' is not a valid choice (known: fixed, sampled)"),
    ],
)
def test_identify_cli_refuses_bad_input_with_one_line(
    args: list[str], message: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(ROOT)
    res = cli.invoke(app, ["identify", *args])
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output


def test_identify_on_jax_equals_numpy() -> None:
    pytest.importorskip("jax")
    sc = _short("position_only", duration_s=0.5)
    a, b = ident.identify(sc), ident.identify(sc, backend="jax")
    for name in ("bound_std", "rms_error", "reported_std"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-9, atol=1e-14, err_msg=name)
    # The Schur complement cancels about 3 digits of the backends' 1e-10 agreement.
    np.testing.assert_allclose(b.fisher, a.fisher, rtol=0, atol=1e-6 * np.abs(a.fisher).max())


def test_the_information_figure_draws_the_stores_numbers(tmp_path: Path) -> None:
    import xarray as xr

    from robustrack.plot.identify import fig_information

    out = tmp_path / "id.zarr"
    files = [str(ROOT / "configs" / f"{n}.yaml") for n in ("both_sensors", "joint_only")]
    res = cli.invoke(app, ["identify", *files, "--duration", "0.5", "--trials", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert f"store: {out}" in res.output and "rank 3 of 5" in res.output and "unobservable: L" in res.output
    ds = xr.open_zarr(out).load()
    fig = fig_information(ds)
    t = ds["time"].values
    L2 = fig.axes[4]  # a, b, d, L1, L2: one panel each
    assert "L_{2}" in L2.get_ylabel() and L2.get_xscale() == "log" and L2.get_yscale() == "log"
    lines = L2.get_lines()  # per scenario: bound, RMS error, reported std
    assert len(lines) == 6
    np.testing.assert_array_equal(lines[0].get_xdata(), t[t > 0])
    np.testing.assert_array_equal(
        lines[3].get_ydata(), ds["bound_std"].sel(scenario=files[1], state="L2").values[t > 0]
    )
    np.testing.assert_array_equal(
        lines[1].get_ydata(), ds["rms_error"].sel(scenario=files[0], state="L2").values[t > 0]
    )
    res = cli.invoke(app, ["plot", str(out), "--out", str(tmp_path / "fig")])
    assert res.exit_code == 0 and (tmp_path / "fig" / "id_information.png").stat().st_size > 10_000, res.output


def test_a_store_of_two_arms_keeps_each_arms_states_and_draws(tmp_path: Path) -> None:
    """A 2-link and a 3-link scenario in one store: the union of their states with their units, NaN where an arm
    has none, and one panel per parameter of either (L1, L2 are both arms')."""
    import xarray as xr

    from robustrack.plot.identify import fig_information

    files = [str(ROOT / "configs" / f"{n}.yaml") for n in ("both_sensors", "three_link")]
    out = tmp_path / "mix.zarr"
    res = cli.invoke(app, ["identify", *files, "--duration", "0.2", "--trials", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    ds = xr.open_zarr(out).load()
    units = dict(zip(ds["state"].values.tolist(), ds["state_units"].values.tolist(), strict=True))
    assert units["q3"] == "rad" and units["L3"] == "m" and units["a"] == "kg m^2" and len(units) == 17
    assert np.isnan(ds["bound_std"].sel(scenario=files[0], state="L3").values).all()
    assert np.isfinite(ds["bound_std"].sel(scenario=files[1], state="L3").values).all()
    # a, b, d, then the lengths L1, L2 both arms have, then the 3-link arm's own: 11 panels with data.
    panels = [a for a in fig_information(ds).axes if a.get_ylabel()]
    assert len(panels) == 11 and all(len(a.get_lines()) for a in panels)


def test_identify_never_replaces_another_studys_store_nor_fails_late_on_its_folder(tmp_path: Path) -> None:
    """A worst-case store at --out resumes its study: identify refuses it before simulating; a folder that cannot
    be made is one line too, before any work (not a traceback after the run)."""
    store = tmp_path / "worst_case.zarr"
    store.mkdir()
    (store / ".zattrs").write_text(json.dumps({"robustrack_study": "worst-case"}))
    res = cli.invoke(app, ["identify", "--duration", "0.1", "--out", str(store)])
    assert res.exit_code == 2 and "holds a robustrack worst-case study" in res.output, res.output
    assert json.loads((store / ".zattrs").read_text()) == {"robustrack_study": "worst-case"}
    blocker = tmp_path / "file"
    blocker.write_text("x")
    res = cli.invoke(app, ["identify", "--duration", "0.1", "--out", str(blocker / "sub" / "id.zarr")])
    assert res.exit_code == 2 and "is a file, not a directory" in res.output and "Traceback" not in res.output
