"""Sensors as data: their own noise streams, the loop's order, and the joint-rate tachometer."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import Collect

from robustrack.config import build
from robustrack.config.scenario import Scenario
from robustrack.model import sensors
from robustrack.sim import simulate

pytestmark = pytest.mark.unit

TACHO = {"tachometer": {"enabled": True, "std_rad_s": 0.005, "rate_hz": 100.0}}


def _run(sc: Scenario) -> Collect:
    sink = Collect()
    simulate.run(sc, [sink])
    return sink


def test_scenario_builds_its_enabled_sensors_in_update_order() -> None:
    names = [s.name for s in build.sensors(Scenario())]
    assert names == ["position", "joint"]  # the paper's order: position, then joints
    sc = Scenario().with_overrides(sensors={**TACHO, "position": {"enabled": False}})
    built = build.sensors(sc)
    assert [(s.name, s.record, s.linear, s.select, s.std) for s in built] == [
        ("joint", "y_joint", True, (0, 2), (0.01, 0.01)),
        ("tachometer", "y_rate", True, (2, 4), (0.005, 0.005)),
    ]
    assert build.sensors(Scenario(mode="perfect")) == ()


def test_a_sensors_stream_depends_only_on_the_seed_and_its_name() -> None:
    draw = {n: np.random.default_rng(sensors.noise_seed(7, n)).standard_normal(4) for n in ("joint", "position")}
    assert not np.allclose(draw["joint"], draw["position"])
    again = np.random.default_rng(sensors.noise_seed(7, "joint")).standard_normal(4)
    np.testing.assert_array_equal(again, draw["joint"])
    other_trial = np.random.default_rng(sensors.noise_seed(8, "joint")).standard_normal(4)
    assert not np.allclose(other_trial, draw["joint"])


def test_noise_drawn_into_trials_first_buffers_is_the_stacked_draw_and_leaves_the_padding_zero() -> None:
    """The JAX driver's draw (out=: each trial's rows of a (B, S, dim) block buffer) gives the numbers of the
    stacked draw (steps, T, dim), for a slice of the trials and a chunk shorter than the buffer."""
    dims = {"position": 2, "joint": 3}  # two sizes: each buffer's last axis is its own sensor's
    fresh = lambda: simulate.sensor_rngs([3, 4, 5, 6, 7], list(dims))  # noqa: E731
    want = simulate._draw_noise(fresh(), dims, 6, slice(1, 4))
    bufs = {n: np.zeros((5, 8, d)) for n, d in dims.items()}  # 3 real trials of 5, 6 real steps of 8
    rngs = fresh()
    simulate._draw_noise(rngs, dims, 6, slice(1, 4), out={n: b[:3] for n, b in bufs.items()})
    for n in dims:
        np.testing.assert_array_equal(np.moveaxis(bufs[n][:3, :6], 0, 1), want[n])
        assert not bufs[n][3:].any() and not bufs[n][:, 6:].any()
        # The streams moved on by the same count: the next draw continues them alike.
        after = fresh()[n][1].standard_normal((7, dims[n]))[6]
        np.testing.assert_array_equal(rngs[n][1].standard_normal(dims[n]), after)
    f_order = {n: np.zeros((3, 8, d), order="F") for n, d in dims.items()}
    with pytest.raises(ValueError, match="C order: False"):  # filled in memory order: the wrong places
        simulate._draw_noise(fresh(), dims, 6, slice(1, 4), out=f_order)


def test_enabling_the_tachometer_leaves_the_other_sensors_noise_bit_identical() -> None:
    """The joint and position noise of a run read back from its records: (y - h(truth)) / std.

    With the tachometer on, the truth and so the measurements differ (the controller sees other estimates),
    but the noise drawn for the joint and position sensors is the same numbers; both equal the sensors' own
    streams (sensors.noise_seed), drawn every step.
    """
    sc = Scenario().with_overrides(simulation={"trials": 2, "duration_s": 2.0, "seed": 5})
    off, on = _run(sc), _run(sc.with_overrides(sensors=TACHO))
    assert np.abs(on["q"] - off["q"]).max() > 1e-6  # the runs differ
    N = sc.simulation.n_steps + 1
    for rec, std, name in (("y_joint", 0.01, "joint"), ("y_pos", 0.05, "position")):
        truth = {"y_joint": "q", "y_pos": "z"}[rec]
        noise_off = (off[rec] - off[truth]) / std
        noise_on = (on[rec] - on[truth]) / std
        np.testing.assert_allclose(noise_on, noise_off, rtol=0, atol=1e-12)
        streams = simulate.sensor_rngs([5, 6], [name])[name]
        want = np.stack([r.standard_normal((N, 2)) for r in streams], axis=1)
        np.testing.assert_allclose(noise_on, want, rtol=0, atol=1e-12)
    tach = (on["y_rate"] - on["w"]) / 0.005
    assert abs(float(np.corrcoef(tach.ravel(), noise_on.ravel())[0, 1])) < 0.1  # its own stream


def test_the_tachometer_reduces_the_rate_error() -> None:
    """Measuring w at 100 Hz (std 0.005 rad/s) shrinks the RMS joint-rate estimation error and its std."""
    sc = Scenario().with_overrides(simulation={"trials": 10, "duration_s": 10.0, "truth": "sampled", "seed": 3})
    off, on = _run(sc), _run(sc.with_overrides(sensors=TACHO))

    def rms_rate_error(r: Collect) -> float:
        return float(np.sqrt(np.mean((r["x_hat"][100:, :, 2:4] - r["w"][100:]) ** 2)))

    e_off, e_on = rms_rate_error(off), rms_rate_error(on)
    assert e_on < 0.5 * e_off, (e_on, e_off)
    assert np.all(on["P_diag"][-1, :, 2:4] < off["P_diag"][-1, :, 2:4])  # every trial, both rates
