"""The JAX backend and a filterpy per-trial loop agree with the numpy reference on identical measurements."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import Collect, assert_same_metrics, metrics_of

from robustrack.config.scenario import Scenario
from robustrack.sim import simulate

pytestmark = pytest.mark.unit

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _records(sc: Scenario, **kw: object) -> Collect:
    sink = Collect()
    simulate.run(sc, [sink], **kw)
    return sink


def test_numpy_trial_blocks_do_not_change_results() -> None:
    sc = Scenario().with_overrides(simulation={"duration_s": 0.5, "trials": 5})
    a, b = _records(sc, block_trials=2), _records(sc, block_trials=1024)
    for name in ("x_hat", "P_diag", "u", "nees"):
        np.testing.assert_array_equal(a[name], b[name])


@pytest.mark.parametrize("config", ["both", "position_only", "tachometer"])
def test_jax_backend_equals_numpy(config: str) -> None:
    pytest.importorskip("jax")
    # 1 s: the tachometer (50 Hz) fires 50 times; the cost is JAX's tracing, the same for any duration.
    sc = Scenario().with_overrides(simulation={"duration_s": 1.0, "trials": 3})
    if config == "position_only":
        sc = sc.with_overrides(sensors={"joint": {"enabled": False}})
    if config == "tachometer":
        sc = sc.with_overrides(sensors={"tachometer": {"enabled": True, "rate_hz": 50.0}})
    ref = _records(sc)
    jx = _records(sc, backend="jax", force_covariance_failure={})
    measured = ("y_pos", "y_rate") if config == "tachometer" else ("y_pos",)
    for name in ("x_hat", "P_diag", "u", "q", "z_hat", *measured):
        np.testing.assert_allclose(jx[name], ref[name], rtol=0, atol=1e-10, err_msg=name)
    np.testing.assert_allclose(jx["nees"], ref["nees"], rtol=1e-10)


def test_jax_backend_reports_a_forced_failure_like_numpy() -> None:
    pytest.importorskip("jax")
    sc = Scenario().with_overrides(simulation={"duration_s": 1.0, "trials": 3})
    a = simulate.run(sc, force_covariance_failure={1: 20})
    b = simulate.run(sc, backend="jax", force_covariance_failure={1: 20})
    np.testing.assert_array_equal(a.failure, b.failure)
    np.testing.assert_array_equal(a.failure_step, b.failure_step)
    assert list(b.failure) == [0, simulate.Failure.COVARIANCE_NOT_PD, 0]


#: Scenario variants the filterpy loop is compared on: each exercises a different wiring of the loop
#: (sensor sets, sensor schedules, sigma-point weights, sampled truth, plant substeps, update sigma points).
FILTERPY_CASES = {
    "both": {},
    "position_only": {"sensors": {"joint": {"enabled": False}}},
    "joint_only": {"sensors": {"position": {"enabled": False}}},
    "rates_50_25": {"sensors": {"position": {"rate_hz": 50.0}, "joint": {"rate_hz": 25.0}}},
    "alpha_0.8": {"filter": {"alpha": 0.8}},
    "truth_sampled": {"simulation": {"truth": "sampled"}},
    "substeps_3": {"simulation": {"substeps": 3}},
    "propagated_sigma_points": {"filter": {"update_sigma_points": "propagated"}},
    "tachometer": {"sensors": {"tachometer": {"enabled": True, "std_rad_s": 0.005, "rate_hz": 50.0}}},
}


@pytest.mark.parametrize("case", sorted(FILTERPY_CASES))
def test_filterpy_loop_equals_robustrack_on_identical_measurements(case: str) -> None:
    pytest.importorskip("filterpy")
    sys.path.insert(0, str(SCRIPTS))
    from filterpy_reference import run_filterpy

    # 0.5 s (50 steps): every sensor fires several times at 25 Hz, and every bug of docs/testing.md that these
    # cases catch shows in the first steps; filterpy's Python loop costs time in proportion to the steps.
    overrides = {"simulation": {"duration_s": 0.5, "trials": 2, "seed": 4}}
    for section, values in FILTERPY_CASES[case].items():
        overrides[section] = {**overrides.get(section, {}), **values}
    sc = Scenario().with_overrides(**overrides)
    ours = _records(sc)
    for trial in range(2):
        ref = run_filterpy(sc, trial)
        np.testing.assert_allclose(ours["x_hat"][:, trial], ref["x_hat"], rtol=0, atol=1e-10)
        np.testing.assert_allclose(ours["P_diag"][:, trial], ref["P_diag"], rtol=1e-8, atol=1e-15)
        np.testing.assert_allclose(ours["u"][:, trial], ref["u"], rtol=0, atol=1e-10)


@pytest.mark.component
def test_jax_metrics_folded_on_the_device_equal_numpys(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without a log no record leaves the devices, and the metrics folded there equal numpy's from the records:
    across blocks and padding trials (5 trials in blocks of 2 per device), with a failed trial in each block, past 10 s
    (the after-10-s maxima) and in the final window; the in-band count needs every device's NEES sums. Then the
    same shapes with a log's sink: its records, not the program without them (one process's table of programs)."""
    pytest.importorskip("jax")
    from robustrack.sim import backend_jax

    monkeypatch.setattr(backend_jax, "BLOCK_PER_DEVICE", 2)
    rates = {name: {"rate_hz": 20.0} for name in ("joint", "position")}
    sc = Scenario().with_overrides(simulation={"duration_s": 10.5, "dt_s": 0.05, "trials": 5}, sensors=rates)
    # Trial 4 is in the second block (with three padding trials): its corruption is that block's to slice.
    fail = {1: 40, 4: 60}
    ref = Collect()  # numpy's records, for the run with a log's sink below
    ours, run_ours, _ = metrics_of(sc, "numpy", (ref,), force_covariance_failure=fail)
    theirs, run_theirs, res = metrics_of(sc, "jax", force_covariance_failure=fail)
    assert res.extras["records_to_host"] == [] and res.trials == 5
    assert ours[1]["status"] == theirs[1]["status"] != "ok" and ours[1]["nees_mean"] is None
    assert ours[4]["status"] == theirs[4]["status"] != "ok"
    assert ours[0]["tracking_error_max_after_10s_m"] is not None
    assert_same_metrics(ours, theirs)
    assert run_theirs["nees_in_band_fraction"] == run_ours["nees_in_band_fraction"]
    assert run_theirs["nees_mean"] == pytest.approx(run_ours["nees_mean"], rel=1e-10)
    # The same shapes with a sink that wants the records: not the program compiled above (it returns none).
    got = Collect()
    _, _, res = metrics_of(sc, "jax", (got,), force_covariance_failure=fail)
    assert "x_hat" in res.extras["records_to_host"]
    np.testing.assert_allclose(got["x_hat"][:, 0], ref["x_hat"][:, 0], rtol=0, atol=1e-10)


class _Strided(Collect):
    """A sink that reads every 7th record (as a log at ``log_every: 7``)."""

    stride = 7


@pytest.mark.component
def test_a_jax_log_at_a_stride_gets_only_its_records_and_numpys_values(tmp_path: Path) -> None:
    """With every sink at stride 7, JAX sends the multiples of 7 only, across chunk boundaries (chunks of 200
    records, not multiples of 7), named by their index; their values are numpy's at those records, and an
    HDF5 log at that stride (the same compiled program) holds numpy's log."""
    pytest.importorskip("jax")
    import h5py

    from robustrack.sim import runner

    sc = Scenario().with_overrides(simulation={"duration_s": 3.0, "trials": 3, "log_every": 7})
    ref, strided = Collect(), _Strided()
    simulate.run(sc, [ref], chunk_steps=20)
    _, _, res = metrics_of(sc, "jax", (strided,), chunk_steps=20)
    k = strided["k"]
    np.testing.assert_array_equal(k, np.arange(0, 301, 7))
    np.testing.assert_allclose(strided["t"], k * 0.01, rtol=1e-12)
    assert len(strided.chunks) == 2 and "x_hat" in res.extras["records_to_host"]
    for name in ("x_hat", "u", "z_ref", "nees"):
        np.testing.assert_allclose(strided[name], ref[name][k], rtol=1e-9, atol=1e-12, err_msg=name)
    for backend in ("numpy", "jax"):
        runner.execute(sc, tmp_path / f"{backend}.h5", backend=backend, chunk_steps=20)
    with h5py.File(tmp_path / "numpy.h5") as a, h5py.File(tmp_path / "jax.h5") as b:
        for path in ("estimate/x", "control/u", "truth/q", "time"):
            np.testing.assert_allclose(b[path][()], a[path][()], rtol=1e-9, atol=1e-12, err_msg=path)


@pytest.mark.component
def test_a_jax_run_whose_every_trial_fails_stops_like_numpys() -> None:
    """Two chunks in flight on JAX: the run stops after the chunk in which the last trial failed (here the second
    of JAX's chunks of 2500 records, not the first), with numpy's failures, steps and metrics; the chunk launched
    after it is dropped (its records reach no sink)."""
    pytest.importorskip("jax")
    sc = Scenario().with_overrides(simulation={"duration_s": 100.0, "trials": 3})
    fail = {0: 2800, 1: 3000, 2: 2600}
    ours, run_ours, a = metrics_of(sc, "numpy", force_covariance_failure=fail)
    seen = Collect()
    theirs, run_theirs, b = metrics_of(sc, "jax", (seen,), force_covariance_failure=fail)
    np.testing.assert_array_equal(b.failure, a.failure)
    np.testing.assert_array_equal(b.failure_step, [2800, 3000, 2600])
    # JAX's chunks for 3 trials are 2500 records: the run ends with the second, the third is dropped unseen.
    assert np.all(b.failure != 0) and b.records_run == 5000 < b.n_records
    np.testing.assert_array_equal(np.round(seen["t"] / 0.01), np.arange(5000))
    assert_same_metrics(ours, theirs)
    assert run_theirs["nees_mean"] == pytest.approx(run_ours["nees_mean"], rel=1e-10)


def test_the_jax_chunk_program_traces_the_step_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tracing the chunk's program runs the closed loop's step in Python once: the buffers' shapes come from the
    same trace the loop's body reuses (a second trace cost half of a warm start's tracing, 0.3 s for the 3-link
    arm). Traced only, not compiled."""
    pytest.importorskip("jax")
    from robustrack.loop import closed_loop
    from robustrack.sim import backend_jax, system

    jax = backend_jax.setup()
    sysm = system.compose([Scenario().with_overrides(simulation={"trials": 3, "duration_s": 1.0})])
    noise = simulate.noise_draw(sysm)
    run = backend_jax._JaxRun(jax, sysm.params, sysm.n_steps, sysm.trial, noise, 50, {}, sysm.accumulator(), False)
    args = run.chunk_args(0, run._inputs(0, run.S)[0])
    calls = []
    step = closed_loop.step
    monkeypatch.setattr(closed_loop, "step", lambda *a: calls.append(1) or step(*a))
    traced = jax.jit(run.run_chunk).trace(*args, jax.numpy.asarray(run.S))
    assert len(calls) == 1
    # The traced program runs the loop (a while over the chunk) around that one step.
    assert "while" in str(traced.jaxpr)
