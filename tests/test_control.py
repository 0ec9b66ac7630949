"""The controller gives the designed error dynamics e''' = K x_e when the model is exact."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import Collect
from scipy.linalg import expm

from robustrack.config.scenario import Scenario
from robustrack.model import control_law as control
from robustrack.model import two_link as arm
from robustrack.sim import simulate, system

pytestmark = pytest.mark.unit


def _error_vs_linear(dt: float, duration: float = 4.0) -> float:
    sc = Scenario(mode="perfect").with_overrides(simulation={"dt_s": dt, "duration_s": duration, "substeps": 1})
    sink = Collect()
    simulate.run(sc, [sink])
    t = sink["t"]
    e1 = sink["z_ref"] - sink["z"][:, 0]  # e' = z_ref - z
    K = np.asarray(sc.controller.K)
    A, B0 = control.error_dynamics_matrices()
    x0 = np.concatenate([sink["dz_ref"][0], e1[0], np.zeros(2)])  # w(0) = 0, e(0) = 0
    lin = np.stack([expm((A + B0 @ K) * ti) @ x0 for ti in t])
    return float(np.abs(lin[:, 2:4] - e1).max() / np.abs(e1).max())


def test_closed_loop_error_follows_linear_system_and_converges_with_dt() -> None:
    err_coarse = _error_vs_linear(0.005)
    err_fine = _error_vs_linear(0.0025)
    assert err_fine < 5e-3, err_fine  # relative to the error's own size
    # The only mismatch is the sampled (zero-order-hold, forward-Euler) control: first order in dt.
    assert 1.7 < err_coarse / err_fine < 2.3, (err_coarse, err_fine)


def test_nominal_poles_of_the_paper() -> None:
    A, B0 = control.error_dynamics_matrices()
    poles = np.sort(np.linalg.eigvals(A + B0 @ np.asarray(control.PAPER_K)).real)
    np.testing.assert_allclose(poles, [-2.958, -2.958, -0.436, -0.436, -0.322, -0.322], atol=2e-3)


def test_control_law_cancels_dynamics_exactly() -> None:
    rng = np.random.default_rng(0)
    abd, L = np.array([0.6225, 0.125, 0.1625]), np.array([0.5, 0.5])
    q = np.stack([rng.uniform(-3, 3, 10), rng.uniform(0.5, 2.8, 10)], axis=-1)
    w = rng.normal(size=(10, 2))
    x_e, ddz = rng.normal(size=(10, 6)), rng.normal(size=(10, 2))
    K = np.asarray(control.PAPER_K)
    u, singular = control.control_law(K, x_e, ddz, q, w, abd, L, 0.05)
    assert not singular.any()
    # e''' = ddz_ref - Jdot w - J M^-1 (u - f) must equal K x_e.
    dw = arm.forward_dynamics(q, w, u, abd)
    e3 = ddz - arm.jdot_w(q, w, L) - np.einsum("nij,nj->ni", arm.jacobian(q, L), dw)
    np.testing.assert_allclose(e3, x_e @ K.T, atol=1e-10)


def test_singular_jacobian_flagged_with_zero_torque() -> None:
    q = np.array([[0.3, 1e-4], [0.3, np.pi - 1e-3], [0.3, 1.5]])
    u, singular = control.control_law(
        np.asarray(control.PAPER_K),
        np.ones((3, 6)),
        np.zeros((3, 2)),
        q,
        np.zeros((3, 2)),
        np.array([0.6225, 0.125, 0.1625]),
        np.array([0.5, 0.5]),
        0.05,
    )
    np.testing.assert_array_equal(singular, [True, True, False])
    np.testing.assert_array_equal(u[:2], 0.0)
    assert np.all(np.isfinite(u))


@pytest.mark.component
def test_the_loop_builds_its_controller_by_kind_from_the_registry_that_controller_kind_offers() -> None:
    import typing

    import yaml

    from robustrack.config.scenario import Controller
    from robustrack.control import controller as ctrl
    from robustrack.loop import closed_loop
    from robustrack.model.arm import TwoLink

    choices = typing.get_args(Controller.model_fields["kind"].annotation)
    assert set(choices) == set(ctrl.KINDS)  # every kind the file may name is registered, and only those
    params = system.loop_params(Scenario())
    built = closed_loop.controller(params)
    assert built == ctrl.FeedbackLinearising(params.K, params.sin_min, params.dt, TwoLink())
    with pytest.raises(ValueError, match="unknown controller kind 'pid': one of feedback_linearising"):
        ctrl.from_kind("pid", params.K, params.sin_min, params.dt, TwoLink())
    # At its default the field is not written, so every file and fingerprint written before it stays as it was.
    data = yaml.safe_load(Scenario().to_yaml())
    assert "kind" not in data["controller"] and Scenario.model_validate(data) == Scenario()
