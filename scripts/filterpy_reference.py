"""Per-trial reference loop built on filterpy's UnscentedKalmanFilter (bench and tests only).

This is the loop a user writes today: one filter object per trial, a Python
loop over time, 19 Python RK4 calls per predict. It shares robustrack's plant,
controller and noise streams, so on identical measurements its estimates must
equal robustrack's default (``filter.update_sigma_points: redraw``: filterpy's
predict also redraws the sigma points from the predicted mean and covariance).

Pitfalls handled as the issue lists them: the first update (before any
predict) uses sigma points of the prior, and the joint update after a
position update uses sigma points redrawn from the updated mean and covariance.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from robustrack.config.scenario import Scenario
from robustrack.model import control_law as control
from robustrack.model import reference
from robustrack.model import two_link as arm
from robustrack.sim.simulate import sensor_rngs
from robustrack.sim.system import sample_truth


def run_filterpy(sc: Scenario, trial: int = 0) -> dict[str, np.ndarray]:
    """Simulate trial ``trial`` of ``sc`` (mode filter); return its records (S, ...) as arrays."""
    sim, f = sc.simulation, sc.filter
    dt, N = sim.dt_s, sim.n_steps
    # Each sensor's own stream (robustrack.model.sensors.noise_seed), drawn every step as the loop does.
    rngs = sensor_rngs([sim.seed + trial], ("joint", "position", "tachometer"))
    noise = {name: r[0].standard_normal((N + 1, 2)) for name, r in rngs.items()}
    truth = sample_truth(sc.with_overrides(simulation={"trials": 1, "seed": sim.seed + trial}))[0]
    abd, L = truth[:3], truth[3:]
    x = np.asarray([*sc.plant.q0_rad, *sc.plant.w0_rad_s], dtype=float)
    K = np.asarray(sc.controller.K)
    path = sc.reference.path()
    js, ps, ts = sc.sensors.joint, sc.sensors.position, sc.sensors.tachometer
    joint_every = round(1 / (dt * js.rate_hz)) if js.enabled else 0
    pos_every = round(1 / (dt * ps.rate_hz)) if ps.enabled else 0
    rate_every = round(1 / (dt * ts.rate_hz)) if ts.enabled else 0

    def fx(s: np.ndarray, dt_: float, u: np.ndarray) -> np.ndarray:
        return np.concatenate([arm.rk4_step(s[:4], u, s[4:7], dt_, 1), s[4:]])

    def h_pos(s: np.ndarray) -> np.ndarray:
        return arm.forward_kinematics(s[0:2], s[7:9])

    def h_joint(s: np.ndarray) -> np.ndarray:
        return s[0:2]

    def h_rate(s: np.ndarray) -> np.ndarray:
        return s[2:4]

    points = MerweScaledSigmaPoints(9, alpha=f.alpha, beta=f.beta, kappa=f.kappa)
    ukf = UnscentedKalmanFilter(dim_x=9, dim_z=2, dt=dt, hx=h_pos, fx=fx, points=points)
    ukf.x = sc.prior_mean().copy()
    ukf.P = np.diag(sc.prior_std() ** 2)
    q_rate = f.rate_noise_std_rad_s**2
    ukf.Q = np.diag([0.0, 0.0, q_rate, q_rate, *f.param_noise_var.values()])
    # Sigma points of the position update: robustrack's 'propagated' mode takes those of the last time update
    # (before any predict: the prior's); 'redraw' draws them from the current mean and covariance.
    propagated = points.sigma_points(ukf.x, ukf.P)
    e_int = np.zeros(2)
    out: dict[str, list[np.ndarray]] = {"x_hat": [], "u": [], "q": [], "P_diag": []}
    for k in range(N + 1):
        z_true = arm.forward_kinematics(x[:2], L)
        if pos_every and k % pos_every == 0:
            redraw = f.update_sigma_points == "redraw"
            ukf.sigmas_f = points.sigma_points(ukf.x, ukf.P) if redraw else propagated
            ukf.update(z_true + ps.std_m * noise["position"][k], R=np.eye(2) * ps.std_m**2, hx=h_pos)
        if joint_every and k % joint_every == 0:
            # robustrack's joint update is the exact linear one: filterpy's equals it on fresh sigma points.
            ukf.sigmas_f = points.sigma_points(ukf.x, ukf.P)
            ukf.update(x[:2] + js.std_rad * noise["joint"][k], R=np.eye(2) * js.std_rad**2, hx=h_joint)
        if rate_every and k % rate_every == 0:
            ukf.sigmas_f = points.sigma_points(ukf.x, ukf.P)
            ukf.update(x[2:4] + ts.std_rad_s * noise["tachometer"][k], R=np.eye(2) * ts.std_rad_s**2, hx=h_rate)
        xh = ukf.x.copy()
        z_ref, dz_ref, ddz_ref = reference.reference(np.asarray(k * dt), path)
        z_hat = arm.forward_kinematics(xh[:2], xh[7:9])
        x_e = control.error_state(z_ref, dz_ref, z_hat, xh[:2], xh[2:4], xh[7:9], e_int)
        u, _ = control.control_law(K, x_e, ddz_ref, xh[:2], xh[2:4], xh[4:7], xh[7:9], sc.controller.sin_elbow_min)
        out["x_hat"].append(xh)
        out["P_diag"].append(np.diag(ukf.P).copy())
        out["u"].append(u)
        out["q"].append(x[:2].copy())
        e_int = control.integrate_error(e_int, z_ref, z_hat, dt)
        x = arm.rk4_step(x, u, abd, dt, sim.substeps)
        propagated = np.stack([fx(s, dt, u) for s in points.sigma_points(ukf.x, ukf.P)])
        ukf.predict(u=u)
    return {k: np.stack(v) for k, v in out.items()}
