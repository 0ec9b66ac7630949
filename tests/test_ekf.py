"""The EKF: its central-difference Jacobians against closed forms and the complex step, its equations against the
Kalman filter, and the closed loop's EKF against a textbook EKF written here, step by step on the same measurements."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import Collect

from robustrack.config.scenario import Scenario
from robustrack.estimation import ekf
from robustrack.model import control_law as control
from robustrack.model import reference
from robustrack.model import two_link as arm
from robustrack.sim import simulate
from robustrack.sim.simulate import sensor_rngs
from robustrack.sim.system import sample_truth

pytestmark = pytest.mark.unit


def _complex_step(g, x: np.ndarray, h: float = 1e-30) -> np.ndarray:
    """dg/dx (m, n) to machine precision: Im g(x + i h e_j) / h (g analytic: two_link.py's closed forms are)."""
    cols = []
    for j in range(x.size):
        xj = x.astype(complex)
        xj[j] += 1j * h
        cols.append(np.imag(g(xj)) / h)
    return np.stack(cols, axis=-1)


def _process(u: np.ndarray, dt: float):
    """The paper's augmented process on one 9-state: RK4 of [q, w] with its own a, b, d; the parameters held."""
    return lambda s: np.concatenate([arm.rk4_step(s[..., :4], u, s[..., 4:7], dt, 1), s[..., 4:]], axis=-1)


def test_central_differences_give_the_position_sensors_closed_form_jacobian() -> None:
    """H of the end effector (x, y) over [q1, q2, w1, w2, a, b, d, L1, L2]: J(q; L), 0, 0, then the lengths'
    columns [cos q1, sin q1] and [cos(q1 + q2), sin(q1 + q2)]."""
    x = np.array([0.3, 1.2, 0.05, -0.02, 0.6845, 0.1375, 0.1463, 0.45, 0.55])
    d = ekf.steps(x)
    y, H = ekf.jacobian(arm.forward_kinematics(ekf.stencil(x, d)[..., :2], ekf.stencil(x, d)[..., 7:9]), d)
    q1, q12 = x[0], x[0] + x[1]
    expected = np.zeros((2, 9))
    expected[:, :2] = arm.jacobian(x[:2], x[7:9])
    expected[:, 7] = np.cos(q1), np.sin(q1)
    expected[:, 8] = np.cos(q12), np.sin(q12)
    np.testing.assert_allclose(H, expected, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(y, arm.forward_kinematics(x[:2], x[7:9]))


def test_the_process_jacobian_equals_the_complex_step_derivative() -> None:
    """F of one RK4 step of the augmented state (the dynamics' parameters included) to 1e-9 (the largest error,
    1.5e-10, is dw2/dd: d = 0.146 is the smallest state the step is scaled against, so its truncation the largest)."""
    x = np.array([0.1, 1.6, 0.02, 0.03, 0.6845, 0.1375, 0.1463, 0.45, 0.55])
    f = _process(np.array([0.4, -0.2]), 0.01)
    d = ekf.steps(x)
    x_pred, F = ekf.jacobian(f(ekf.stencil(x, d)), d)
    np.testing.assert_allclose(F, _complex_step(f, x), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(x_pred, f(x))


def test_the_ekf_is_the_kalman_filter_on_a_linear_gaussian_model() -> None:
    rng = np.random.default_rng(3)
    n, m = 4, 2
    A, H = rng.normal(size=(n, n)) * 0.3 + np.eye(n), rng.normal(size=(m, n))
    Q, R = np.diag(rng.uniform(0.01, 0.1, n)), np.diag(rng.uniform(0.1, 0.3, m))
    x, P, y = rng.normal(size=n), np.eye(n) * 0.5, rng.normal(size=m)
    xp_, Pp = ekf.predict(x, P, lambda s: s @ A.T, Q)
    np.testing.assert_allclose(xp_, A @ x, atol=1e-13)
    np.testing.assert_allclose(Pp, A @ P @ A.T + Q, atol=1e-10)
    xu, Pu, ok = ekf.update(xp_, Pp, lambda s: s @ H.T, y, R)
    S = H @ Pp @ H.T + R
    K = Pp @ H.T @ np.linalg.inv(S)
    np.testing.assert_allclose(xu, xp_ + K @ (y - H @ xp_), atol=1e-10)
    np.testing.assert_allclose(Pu, (np.eye(n) - K @ H) @ Pp, atol=1e-10)
    assert bool(ok)


def textbook_ekf(sc: Scenario, trial: int) -> dict[str, np.ndarray]:
    """One trial of the paper's loop with an EKF written from the textbook: complex-step Jacobians, the general
    Joseph update, the sensors in robustrack's order on robustrack's noise streams (scripts/filterpy_reference.py's
    harness)."""
    sim, f = sc.simulation, sc.filter
    dt, N = sim.dt_s, sim.n_steps
    noise = {
        n: r[0].standard_normal((N + 1, 2)) for n, r in sensor_rngs([sim.seed + trial], ("joint", "position")).items()
    }
    truth = sample_truth(sc.with_overrides(simulation={"trials": 1, "seed": sim.seed + trial}))[0]
    x = np.asarray([*sc.plant.q0_rad, *sc.plant.w0_rad_s], dtype=float)
    K, path = np.asarray(sc.controller.K), sc.reference.path()
    js, ps = sc.sensors.joint, sc.sensors.position
    Q = np.diag([0.0, 0.0, f.rate_noise_std_rad_s**2, f.rate_noise_std_rad_s**2, *f.param_noise_var.values()])
    xh, P, e_int = sc.prior_mean().copy(), np.diag(sc.prior_std() ** 2), np.zeros(2)

    def update(xh, P, h, y, R):
        H = _complex_step(h, xh)
        G = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        IKH = np.eye(9) - G @ H
        return xh + G @ (y - h(xh)), IKH @ P @ IKH.T + G @ R @ G.T

    out: dict[str, list[np.ndarray]] = {"x_hat": [], "P_diag": [], "u": []}
    for k in range(N + 1):
        if ps.enabled:
            y = arm.forward_kinematics(x[:2], truth[3:]) + ps.std_m * noise["position"][k]
            xh, P = update(xh, P, lambda s: arm.forward_kinematics(s[:2], s[7:9]), y, np.eye(2) * ps.std_m**2)
        if js.enabled:
            xh, P = update(xh, P, lambda s: s[:2], x[:2] + js.std_rad * noise["joint"][k], np.eye(2) * js.std_rad**2)
        z_ref, dz_ref, ddz_ref = reference.reference(np.asarray(k * dt), path)
        z_hat = arm.forward_kinematics(xh[:2], xh[7:9])
        x_e = control.error_state(z_ref, dz_ref, z_hat, xh[:2], xh[2:4], xh[7:9], e_int)
        u, _ = control.control_law(K, x_e, ddz_ref, xh[:2], xh[2:4], xh[4:7], xh[7:9], sc.controller.sin_elbow_min)
        out["x_hat"].append(xh)
        out["P_diag"].append(np.diag(P).copy())
        out["u"].append(u)
        e_int = control.integrate_error(e_int, z_ref, z_hat, dt)
        x = arm.rk4_step(x, u, truth[:3], dt, sim.substeps)
        F = _complex_step(_process(u, dt), xh)
        xh, P = _process(u, dt)(xh), F @ P @ F.T + Q
    return {k: np.stack(v) for k, v in out.items()}


@pytest.mark.parametrize(
    "sensors", [{}, {"joint": {"enabled": False}}, {"position": {"enabled": False}}], ids=["both", "pos", "joint"]
)
def test_the_loops_ekf_equals_a_textbook_ekf_step_by_step(sensors: dict) -> None:
    """2 s (200 steps), 2 trials, every sensor group: x_hat and u to 1e-9, the covariance's diagonal to 1e-7
    relative (a random walk of 1e-12 per step on the parameters: their variances are the smallest numbers)."""
    sc = Scenario().with_overrides(
        filter={"kind": "ekf"}, sensors=sensors, simulation={"duration_s": 2.0, "trials": 2, "seed": 6}
    )
    sink = Collect()
    simulate.run(sc, [sink])
    for trial in range(2):
        ref = textbook_ekf(sc, trial)
        np.testing.assert_allclose(sink["x_hat"][:, trial], ref["x_hat"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(sink["u"][:, trial], ref["u"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(sink["P_diag"][:, trial], ref["P_diag"], rtol=1e-7, atol=1e-16)


def test_the_ekf_refuses_the_ukfs_propagated_sigma_points_in_one_message() -> None:
    from robustrack.config.scenario import ScenarioError, validate_scenario

    with pytest.raises(ScenarioError, match=r"filter\.update_sigma_points: 'propagated' reuses the UKF's"):
        validate_scenario({"filter": {"kind": "ekf", "update_sigma_points": "propagated"}})


def test_the_ekf_takes_any_kappa_it_does_not_use() -> None:
    """kappa is the UKF's: a value the UKF refuses (n + kappa <= 0) is the EKF's, with the same numbers."""
    from robustrack.sim.runner import execute

    base = Scenario().with_overrides(filter={"kind": "ekf"}, simulation={"duration_s": 0.3, "trials": 2})
    odd = base.with_overrides(filter={"kappa": -10.0})
    a, b = (execute(sc, None, backend="numpy", workers=1)["per_trial"] for sc in (base, odd))
    assert a == b
