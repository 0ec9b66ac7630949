"""One step of the closed loop (sensors, UKF, controller, plant) as a pure function.

``step(params, truth, carry, inputs) -> (carry, record)`` is written against
the array namespace of its inputs, so the numpy driver (a Python loop over
time) and the JAX driver (``lax.scan``) run the same maths
(``robustrack.simulate``). No Python ``if`` on array values: sensors that may
or may not fire at a step are applied and then selected with ``where``; only
static facts (a sensor is disabled, the mode) are Python branches.

Shapes: ``T`` trials, written ``(T, ...)`` below; the step is batch-first
throughout, so the same code also runs on a single trial (no T axis), which
the JAX driver vmaps with trials stored last. carry: ``x`` (T, 4) truth, ``x_hat`` (T, 9), ``P``
(T, 9, 9), ``sig`` (T, 19, 9) sigma points of the last time update, ``e_int``
(T, 2), ``failure`` (T,) int8 codes, ``failure_step`` (T,). inputs: ``k``
step index, ``noise`` (T, 4) standard normals (joint 2, position 2),
``fire_pos``, ``fire_joint``, ``last`` (scalars), ``corrupt`` (T,) bool
(fault injection: replace P by -I before the predict, for tests).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from robustrack import arm, control, reference, ukf
from robustrack._xp import namespace
from robustrack.config import Scenario

__all__ = [
    "COVARIANCE_NOT_PD",
    "DIVERGED",
    "JACOBIAN_SINGULAR",
    "SHARED_RECORDS",
    "LoopParams",
    "init_carry",
    "schedule",
    "step",
]

Array = Any
COVARIANCE_NOT_PD, DIVERGED, JACOBIAN_SINGULAR = 1, 2, 3
#: Records of a step that have no trial axis (the reference is the same for every trial).
SHARED_RECORDS = ("z_ref", "dz_ref", "ddz_ref")


@dataclass(frozen=True)
class LoopParams:
    """Static numbers of a scenario's loop (numpy arrays and Python scalars)."""

    dt: float
    substeps: int
    K: np.ndarray  # (2, 6)
    sin_min: float
    path: reference.PathParams
    filter: bool  # mode 'filter' (else 'perfect')
    joint_on: bool
    pos_on: bool
    std_joint: float
    std_pos: float
    Q: np.ndarray  # (9, 9)
    weights: ukf.UKFWeights
    bound: np.ndarray  # (9,) divergence bound
    x0_hat: np.ndarray  # (9,)
    P0: np.ndarray  # (9, 9)
    x0: np.ndarray  # (4,) true initial state
    reuse_sigma: bool
    full_cov: bool

    @classmethod
    def from_scenario(cls, sc: Scenario) -> LoopParams:
        f = sc.filter
        q_rate = f.rate_noise_std_rad_s**2
        std0 = sc.prior_std()
        return cls(
            dt=sc.simulation.dt_s,
            substeps=sc.simulation.substeps,
            K=np.asarray(sc.controller.K, dtype=float),
            sin_min=sc.controller.sin_elbow_min,
            path=sc.reference.path(),
            filter=sc.mode == "filter",
            joint_on=sc.mode == "filter" and sc.sensors.joint.enabled,
            pos_on=sc.mode == "filter" and sc.sensors.position.enabled,
            std_joint=sc.sensors.joint.std_rad,
            std_pos=sc.sensors.position.std_m,
            Q=np.diag([0.0, 0.0, q_rate, q_rate, *f.param_noise_var.values()]),
            weights=ukf.ukf_weights(9, f.alpha, f.beta, f.kappa),
            bound=f.divergence_sigma * std0,
            x0_hat=sc.prior_mean(),
            P0=np.diag(std0**2),
            x0=np.asarray([*sc.plant.q0_rad, *sc.plant.w0_rad_s], dtype=float),
            reuse_sigma=f.update_sigma_points == "propagated",
            full_cov=sc.simulation.log_full_covariance,
        )

    def every(self, sc: Scenario) -> tuple[int, int]:
        """Steps between position and joint measurements (0: that sensor is off)."""
        dt = self.dt
        pos = round(1.0 / (dt * sc.sensors.position.rate_hz)) if self.pos_on else 0
        joint = round(1.0 / (dt * sc.sensors.joint.rate_hz)) if self.joint_on else 0
        return pos, joint


def init_carry(params: LoopParams, trials: int, xp: Any = np) -> dict[str, Array]:
    """The loop's state before step 0, in namespace ``xp``."""
    T = trials
    x_hat = xp.asarray(np.broadcast_to(params.x0_hat, (T, 9)).copy())
    P = xp.asarray(np.broadcast_to(params.P0, (T, 9, 9)).copy())
    L, _ = ukf.cholesky(P)
    return {
        "x": xp.asarray(np.broadcast_to(params.x0, (T, 4)).copy()),
        "x_hat": x_hat,
        "P": P,
        # The first update comes before any predict: its sigma points are the prior's.
        "sig": ukf.sigma_points(x_hat, L, params.weights.gamma),
        "e_int": xp.asarray(np.zeros((T, 2))),
        "failure": xp.asarray(np.zeros(T, dtype=np.int8)),
        "failure_step": xp.asarray(np.full(T, -1, dtype=np.int64)),
    }


def schedule(k: Any, every: tuple[int, int], N: int) -> dict[str, Any]:
    """Which sensors fire at step(s) ``k`` (an int or an integer array) and whether it is the last record.

    ``every`` is :meth:`LoopParams.every` (0: that sensor is off); the one rule both drivers use.
    """
    pos_every, joint_every = every
    return {
        "fire_pos": (pos_every > 0) & (k % max(pos_every, 1) == 0),
        "fire_joint": (joint_every > 0) & (k % max(joint_every, 1) == 0),
        "last": k >= N,
    }


def _fail(xp: Any, failure: Array, failure_step: Array, mask: Array, code: int, k: Array) -> tuple[Array, Array]:
    new = mask & (failure == 0)
    return xp.where(new, xp.asarray(code, dtype=failure.dtype), failure), xp.where(new, k, failure_step)


def step(
    params: LoopParams, truth: Array, carry: dict[str, Array], inp: dict[str, Array]
) -> tuple[dict[str, Array], dict[str, Array]]:
    """Advance every trial by one step; return the new carry and this step's record.

    ``truth`` (T, 5) are the trials' true ``[a, b, d, L1, L2]``.
    """
    x, e_int = carry["x"], carry["e_int"]
    xp = namespace(x, truth)
    failure, failure_step = carry["failure"], carry["failure_step"]
    k = inp["k"]
    abd_true, L_true = truth[..., 0:3], truth[..., 3:5]
    t = k * params.dt
    z_true = arm.forward_kinematics(x[..., 0:2], L_true)
    z_ref, dz_ref, ddz_ref = reference.reference(xp.asarray(t, dtype=x.dtype), params.path)
    rec: dict[str, Array] = {
        "q": x[..., 0:2],
        "w": x[..., 2:4],
        "z": z_true,
        "z_ref": z_ref,
        "dz_ref": dz_ref,
        "ddz_ref": ddz_ref,
    }
    nan2 = xp.full(z_true.shape, xp.nan, dtype=x.dtype)

    if params.filter:
        x_hat, P = carry["x_hat"], carry["P"]
        w = params.weights
        if params.pos_on:
            y_pos = z_true + params.std_pos * inp["noise"][..., 2:4]
            R_pos = xp.asarray(np.eye(2) * params.std_pos**2, dtype=x.dtype)
            xu, Pu, ok = ukf.unscented_update(
                x_hat, P, _h_pos, y_pos, R_pos, w, sig=carry["sig"] if params.reuse_sigma else None
            )
            fire = inp["fire_pos"]
            x_hat = xp.where(fire, xu, x_hat)
            P = xp.where(fire, Pu, P)
            failure, failure_step = _fail(xp, failure, failure_step, fire & ~ok, COVARIANCE_NOT_PD, k)
            rec["y_pos"] = xp.where(fire, y_pos, nan2)
        else:
            rec["y_pos"] = nan2
        if params.joint_on:
            y_joint = x[..., 0:2] + params.std_joint * inp["noise"][..., 0:2]
            R_joint = xp.asarray(np.eye(2) * params.std_joint**2, dtype=x.dtype)
            xu, Pu = ukf.leading_update(x_hat, P, y_joint, R_joint)
            fire = inp["fire_joint"]
            x_hat = xp.where(fire, xu, x_hat)
            P = xp.where(fire, Pu, P)
            rec["y_joint"] = xp.where(fire, y_joint, nan2)
        else:
            rec["y_joint"] = nan2
        err = x_hat - xp.concat([x, truth], axis=-1)
        diverged = ~xp.all(xp.abs(err) <= xp.asarray(params.bound, dtype=x.dtype), axis=-1)  # also NaN
        failure, failure_step = _fail(xp, failure, failure_step, diverged, DIVERGED, k)
        alive = failure == 0
        # A failed trial keeps its last good estimate, so its numbers stay finite.
        x_hat = xp.where(alive[..., None], x_hat, carry["x_hat"])
        P = xp.where(alive[..., None, None], P, carry["P"])
        est_q, est_w, est_abd, est_L = x_hat[..., 0:2], x_hat[..., 2:4], x_hat[..., 4:7], x_hat[..., 7:9]
    else:
        est_q, est_w, est_abd, est_L = x[..., 0:2], x[..., 2:4], abd_true, L_true

    z_hat = arm.forward_kinematics(est_q, est_L)
    x_e = control.error_state(z_ref, dz_ref, z_hat, est_q, est_w, est_L, e_int)
    K = xp.asarray(params.K, dtype=x.dtype)
    u, singular = control.control_law(K, x_e, ddz_ref, est_q, est_w, est_abd, est_L, params.sin_min)
    failure, failure_step = _fail(xp, failure, failure_step, singular, JACOBIAN_SINGULAR, k)
    alive = failure == 0
    u = xp.where(alive[..., None], u, 0.0 * u)
    rec.update(u=u, e_int=e_int)

    new: dict[str, Array] = {
        "x": arm.rk4_step(x, u, abd_true, params.dt, params.substeps),
        "e_int": control.integrate_error(e_int, z_ref, z_hat, params.dt),
        "failure": failure,
        "failure_step": failure_step,
    }
    if params.filter:
        rec.update(x_hat=x_hat, P_diag=xp.linalg.diagonal(P), z_hat=z_hat)
        if params.full_cov:
            rec["P"] = P
        eye9 = xp.eye(9, dtype=x.dtype)
        P_in = xp.where(inp["corrupt"][..., None, None], -eye9, P)
        # One factor serves the NEES and the time update's sigma points.
        chol = ukf.cholesky(P_in)
        rec["nees"] = xp.where(alive & chol[1], ukf.nees_from_factor(err, chol[0]), xp.nan)

        def process(sig: Array) -> Array:
            # Each sigma point moves with its own a, b, d; the parameters are a random walk.
            x4 = arm.rk4_step(sig[..., 0:4], u[..., None, :], sig[..., 4:7], params.dt, 1)
            return xp.concat([x4, sig[..., 4:]], axis=-1)

        Q = xp.asarray(params.Q, dtype=x.dtype)
        x_pred, P_pred, sig_pred, ok = ukf.predict(x_hat, P_in, process, Q, params.weights, chol=chol)
        # A failure in the predict after the last record belongs to no logged step.
        failure, failure_step = _fail(xp, failure, failure_step, ~ok & ~inp["last"], COVARIANCE_NOT_PD, k)
        alive = failure == 0
        new.update(
            failure=failure,
            failure_step=failure_step,
            x_hat=xp.where(alive[..., None], x_pred, x_hat),
            # A dead trial's covariance is reset to the prior so its Cholesky stays defined.
            P=xp.where(alive[..., None, None], P_pred, xp.asarray(params.P0, dtype=x.dtype)),
            sig=sig_pred,
        )
    else:
        new.update(x_hat=carry["x_hat"], P=carry["P"], sig=carry["sig"])
    return new, rec


def _h_pos(sig: Array) -> Array:
    """Position sensor of each sigma point, with its own L1, L2: (..., 19, 2)."""
    return arm.forward_kinematics(sig[..., 0:2], sig[..., 7:9])
