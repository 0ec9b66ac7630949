"""The record registry (robustrack.loop.records) against what a step returns, what the log writes and what metrics
name."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from robustrack.config import build
from robustrack.config.scenario import Scenario, load_scenario
from robustrack.io.log import read_log
from robustrack.loop import closed_loop, records
from robustrack.loop.metrics import METRICS
from robustrack.model import sensors
from robustrack.model.layout import StateLayout
from robustrack.sim import system
from robustrack.sim.runner import execute

pytestmark = pytest.mark.component

THREE = Path(__file__).resolve().parents[1] / "configs" / "three_link.yaml"
SCENARIOS = {
    "filter": Scenario(),
    "filter_full_cov_tachometer": Scenario().with_overrides(
        simulation={"log_full_covariance": True}, sensors={"tachometer": {"enabled": True}}
    ),
    "filter_joint_only_3_params": Scenario().with_overrides(
        sensors={"position": {"enabled": False}}, filter={"estimated_params": ["a", "L1", "L2"]}
    ),
    "srukf_position_only": Scenario().with_overrides(filter={"kind": "srukf"}, sensors={"joint": {"enabled": False}}),
    "perfect": Scenario(mode="perfect"),
    # The 3-link arm: the pose task (n_task 3), 3 joints, every sensor (the orientation's record included).
    "three_link_every_sensor": load_scenario(THREE).with_overrides(
        sensors={"orientation": {"enabled": True}, "tachometer": {"enabled": True}},
        simulation={"log_full_covariance": True},
    ),
    "three_link_perfect": load_scenario(THREE).model_copy(update={"mode": "perfect"}),
}


def _one_step(sc: Scenario, T: int = 3) -> tuple[closed_loop.LoopParams, dict[str, np.ndarray]]:
    """The records of step 0 of ``T`` trials of ``sc`` (zero noise)."""
    sc = sc.with_overrides(simulation={"trials": T, "duration_s": 0.1})
    params = system.loop_params(sc)
    trial = system.trial_params(sc, system.sample_truth(sc))
    carry = closed_loop.init_carry(params, trial)
    inp = {
        "k": 0,
        **{closed_loop.noise_key(s.name): np.zeros((T, s.dim)) for s in params.sensors},
        **closed_loop.schedule(0, sc.simulation.n_steps),
        "corrupt": np.zeros(T, dtype=bool),
    }
    return params, closed_loop.step(params, trial, carry, inp)[1]


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_a_steps_records_are_the_registrys_with_their_shapes(name: str) -> None:
    """Every record a step returns is registered, every one the registry expects is returned, shapes from the layout."""
    T = 3
    params, rec = _one_step(SCENARIOS[name], T)
    want = records.expected(params.filter, params.full_cov, [s.record for s in params.sensors])
    assert sorted(rec) == sorted(want)
    layout = params.layout
    if name == "filter_joint_only_3_params":  # the shapes follow the layout
        assert layout.n_state == 7
    if name.startswith("three_link"):
        assert (layout.n_joints, layout.n_task) == (3, 3)
    for key, value in rec.items():
        r = records.REGISTRY[key]
        assert np.shape(value) == ((T,) if r.per_trial else ()) + r.trailing_shape(layout), key


def test_registry_shapes_name_layout_sizes_and_shared_records_are_the_drivers() -> None:
    layout = StateLayout()
    for r in records.REGISTRY.values():
        for d in r.shape:
            assert isinstance(d, int) or isinstance(getattr(layout, d), int), (r.name, d)
        assert r.unit and r.description and r.path.count("/") == 1
    assert len({r.path for r in records.REGISTRY.values()}) == len(records.REGISTRY)
    assert closed_loop.SHARED_RECORDS == ("z_ref", "dz_ref", "ddz_ref")


def test_sensor_records_and_units_are_registered() -> None:
    sc = SCENARIOS["three_link_every_sensor"]
    layout = build.layout(sc)
    for make in sensors.BUILDERS.values():
        s = make(0.01, 1, layout)
        r = records.REGISTRY[s.record]
        assert r.when == "sensor" and r.unit == s.unit and r.trailing_shape(layout) == (s.dim,)


def test_metric_units_are_those_of_the_records_they_reduce() -> None:
    of = {
        "tracking_error_max_m": "z",
        "tracking_error_max_after_10s_m": "z",
        "tracking_error_final_m": "z",
        "torque_max_Nm": "u",
        "elbow_min_rad": "q",
        "elbow_max_rad": "q",
        "position_estimate_error_max_m": "z_hat",
        "position_estimate_error_final_m": "z_hat",
        "nees_mean": "nees",
    }
    for metric, record in of.items():
        assert METRICS[metric][0] == records.unit(record), metric


def test_log_datasets_carry_the_registrys_units_and_descriptions(tmp_path: Path) -> None:
    sc = SCENARIOS["three_link_every_sensor"].with_overrides(simulation={"duration_s": 0.2, "trials": 2})
    execute(sc, tmp_path / "r.h5")
    log = read_log(tmp_path / "r.h5")
    assert sorted(log.series) == sorted(records.REGISTRY)  # every record of this run, read back by name
    R = log.time.shape[0]
    with h5py.File(tmp_path / "r.h5", "r") as f:
        for name, r in records.REGISTRY.items():
            ds = f[r.path]
            assert ds.attrs["units"] == r.unit and ds.attrs["description"] == r.description, name
            assert ds.shape == (R, *((2,) if r.per_trial else ()), *r.trailing_shape(log.layout)), name


def test_log_without_units_attributes_still_reads(tmp_path: Path) -> None:
    """Logs written before the registry have no ``units`` attribute (and other descriptions): they read the same."""
    execute(Scenario().with_overrides(simulation={"duration_s": 0.2}), tmp_path / "r.h5")
    before = read_log(tmp_path / "r.h5")
    with h5py.File(tmp_path / "r.h5", "r+") as f:
        for r in records.REGISTRY.values():
            if r.path in f:
                del f[r.path].attrs["units"]
                f[r.path].attrs["description"] = "an older description [unit]"
    after = read_log(tmp_path / "r.h5")
    assert sorted(after.series) == sorted(before.series)
    for name, v in before.series.items():
        assert np.array_equal(after.series[name], v, equal_nan=True), name


def test_label_shows_the_records_unit() -> None:
    assert records.label("q", "angle") == "angle [rad]"
    assert records.label("u", "torque") == "torque [N m]"
    assert records.label("nees", "NEES") == "NEES [-]"
