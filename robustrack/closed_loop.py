"""One step of the closed loop (sensors, UKF, controller, plant) as a pure function.

``step(params, trial, carry, inputs) -> (carry, record)`` is written against
the array namespace of its inputs, so the numpy driver (a Python loop over
time) and the JAX driver (a compiled loop) run the same maths
(``robustrack.simulate``). No Python ``if`` on array values: sensors that may
or may not fire at a step are applied and then selected with ``where``; only
static facts (a sensor is disabled, the mode) are Python branches.

``params`` (:class:`LoopParams`) are the numbers every trial of the batch
shares; ``trial`` (:class:`TrialParams`) those that may differ per trial
(true parameters, initial state, prior, sensor noise and rates), so one
batch can hold trials of several scenarios.

Shapes: ``T`` trials, written ``(T, ...)`` below; the step is batch-first
throughout, so the same code also runs with the trials stored last (the JAX
driver's ``TrialsLast``). carry: ``x`` (T, 4) truth, ``x_hat`` (T, 9), ``P``
(T, 9, 9) covariance (filter ``ukf``) or ``S`` (T, 9, 9) its lower Cholesky
factor (filter ``srukf``, :mod:`robustrack.srukf`), ``sig`` (T, 19, 9) sigma
points of the last time update, ``e_int`` (T, 2), ``failure`` (T,) int8
codes, ``failure_step`` (T,). inputs: ``k`` step index, ``noise`` (T, 4)
standard normals (joint 2, position 2), ``last`` (scalar), ``corrupt`` (T,)
bool (fault injection: replace P by -I, or S by NaN, before the predict, for
tests). The records are the same for both filters (``P_diag``, ``P`` from
``S S^T``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from robustrack import arm, control, reference, srukf, ukf
from robustrack._xp import namespace
from robustrack.config import Scenario

__all__ = [
    "COVARIANCE_NOT_PD",
    "DIVERGED",
    "JACOBIAN_SINGULAR",
    "SHARED_RECORDS",
    "LoopParams",
    "TrialParams",
    "fires",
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
    """Numbers of a scenario's loop that every trial of a batch shares (numpy arrays and Python scalars)."""

    dt: float
    substeps: int
    K: np.ndarray  # (2, 6)
    sin_min: float
    path: reference.PathParams
    filter: bool  # mode 'filter' (else 'perfect')
    kind: str  # estimator: 'ukf' (covariance P in the carry) or 'srukf' (its factor S)
    joint_on: bool
    pos_on: bool
    Q: np.ndarray  # (9, 9)
    Q_root: np.ndarray  # (9, 9), Q = Q_root Q_root^T (for srukf)
    weights: ukf.UKFWeights
    reuse_sigma: bool
    full_cov: bool

    @classmethod
    def from_scenario(cls, sc: Scenario) -> LoopParams:
        f = sc.filter
        q_rate = f.rate_noise_std_rad_s**2
        Q = np.diag([0.0, 0.0, q_rate, q_rate, *f.param_noise_var.values()])
        return cls(
            dt=sc.simulation.dt_s,
            substeps=sc.simulation.substeps,
            K=np.asarray(sc.controller.K, dtype=float),
            sin_min=sc.controller.sin_elbow_min,
            path=sc.reference.path(),
            filter=sc.mode == "filter",
            kind=f.kind,
            joint_on=sc.mode == "filter" and sc.sensors.joint.enabled,
            pos_on=sc.mode == "filter" and sc.sensors.position.enabled,
            Q=Q,
            Q_root=srukf.matrix_root(Q),
            weights=ukf.ukf_weights(9, f.alpha, f.beta, f.kappa),
            reuse_sigma=f.update_sigma_points == "propagated",
            full_cov=sc.simulation.log_full_covariance,
        )


@dataclass(frozen=True)
class TrialParams:
    """Numbers that may differ from trial to trial within one batch.

    Each field is either *shared*, with its own shape (``x0_hat`` (9,)), or
    *per trial*, with the trial axis first (``x0_hat`` (T, 9)); which one is
    read off its number of axes (:data:`BASE_NDIM`). A scenario's own numbers
    are shared (no cost per trial), except the true parameters, which are
    always per trial; a batch of trials of several scenarios (a sweep's
    points, a worst-case search's candidates) has per-trial fields where the
    scenarios differ. The step broadcasts either kind.
    """

    truth: Array  # (T, 5) true [a, b, d, L1, L2]
    x0: Array  # (4,) true initial state [q, w]
    x0_hat: Array  # (9,) initial estimate
    P0: Array  # (9, 9) initial covariance
    bound: Array  # (9,) divergence bound per state
    std_joint: Array  # () joint-sensor noise std [rad]
    std_pos: Array  # () position-sensor noise std [m]
    every_joint: Array  # () int, steps between joint measurements (1 when off: never used then)
    every_pos: Array  # () int, steps between position measurements

    @classmethod
    def from_scenario(cls, sc: Scenario, truth: np.ndarray) -> TrialParams:
        """The scenario's numbers, shared by its trials, with their true parameters ``truth`` (T, 5)."""
        from robustrack import uncertainty  # config resolution, not loop maths

        std0 = sc.prior_std()
        dt = sc.simulation.dt_s
        std_joint, std_pos = uncertainty.trial_noise_std(sc)

        def every(rate_hz: float) -> np.ndarray:
            return np.asarray(max(1, round(1.0 / (dt * rate_hz))), dtype=np.int64)

        return cls(
            truth=np.asarray(truth, dtype=float),
            x0=np.asarray([*sc.plant.q0_rad, *sc.plant.w0_rad_s], dtype=float),
            x0_hat=sc.prior_mean(),
            P0=np.diag(std0**2),
            bound=sc.filter.divergence_sigma * std0,
            std_joint=std_joint,
            std_pos=std_pos,
            every_joint=every(sc.sensors.joint.rate_hz),
            every_pos=every(sc.sensors.position.rate_hz),
        )

    @property
    def trials(self) -> int:
        return int(self.truth.shape[0])

    def per_trial(self, name: str) -> bool:
        """Whether field ``name`` carries a trial axis (first, or last in the JAX driver's layout)."""
        return getattr(self, name).ndim > BASE_NDIM[name]

    def map(self, per_trial: Any, shared: Any = None) -> TrialParams:
        """Fields through ``per_trial`` (those with a trial axis) and ``shared`` (the others; default unchanged)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = per_trial(v) if self.per_trial(f.name) else (v if shared is None else shared(v))
        return TrialParams(**out)

    def select(self, trials: slice) -> TrialParams:
        """The trials ``trials`` (numpy layout, trial axis first)."""
        return self.map(lambda a: a[trials])

    def full(self, name: str) -> np.ndarray:
        """Field ``name`` with its trial axis (T, ...), broadcast if it is shared (numpy layout)."""
        v = np.asarray(getattr(self, name))
        return v if self.per_trial(name) else np.broadcast_to(v, (self.trials, *v.shape))

    @staticmethod
    def concat(parts: list[TrialParams]) -> TrialParams:
        """The trials of several batches, in order, as one; a field all parts share stays shared (numpy)."""
        out = {}
        for f in dataclasses.fields(TrialParams):
            values = [np.asarray(getattr(p, f.name)) for p in parts]
            shared = not any(p.per_trial(f.name) for p in parts)
            if shared and all(np.array_equal(v, values[0]) for v in values[1:]):
                out[f.name] = values[0]
            else:
                out[f.name] = np.concatenate([p.full(f.name) for p in parts])
        return TrialParams(**out)


#: Axes of each :class:`TrialParams` field without a trial axis.
BASE_NDIM = {
    "truth": 1,
    "x0": 1,
    "x0_hat": 1,
    "P0": 2,
    "bound": 1,
    "std_joint": 0,
    "std_pos": 0,
    "every_joint": 0,
    "every_pos": 0,
}


def init_carry(params: LoopParams, trial: TrialParams, xp: Any = np) -> dict[str, Array]:
    """The loop's state before step 0, in namespace ``xp`` (from numpy ``trial`` arrays)."""
    T = trial.trials
    x_hat = xp.asarray(np.array(trial.full("x0_hat"), dtype=float))
    P = xp.asarray(np.array(trial.full("P0"), dtype=float))
    L, _ = ukf.cholesky(P)
    return {
        "x": xp.asarray(np.array(trial.full("x0"), dtype=float)),
        "x_hat": x_hat,
        _cov_key(params): L if params.kind == "srukf" else P,
        # The first update comes before any predict: its sigma points are the prior's.
        "sig": ukf.sigma_points(x_hat, L, params.weights.gamma),
        "e_int": xp.asarray(np.zeros((T, 2))),
        "failure": xp.asarray(np.zeros(T, dtype=np.int8)),
        "failure_step": xp.asarray(np.full(T, -1, dtype=np.int64)),
    }


def schedule(k: Any, N: int) -> dict[str, Any]:
    """Step inputs shared by every trial at step(s) ``k`` (an int or an integer array): whether it is the last record.

    Which sensors fire is per trial (:func:`fires`), from each trial's sensor rate.
    """
    return {"last": k >= N}


def fires(k: Any, every: Array) -> Array:
    """Whether a sensor measuring every ``every`` steps (per trial, >= 1) fires at step ``k``: (T,) bool."""
    return (k % every) == 0


def _cov_key(params: LoopParams) -> str:
    """The carry key of the estimate's uncertainty: ``S`` (the factor, srukf) or ``P`` (the covariance, ukf)."""
    return "S" if params.kind == "srukf" else "P"


def _noise(xp: Any, std: Array, sr: bool, dtype: Any) -> Array:
    """A 2-D sensor's noise covariance ``std^2 I`` (ukf), or its root ``std I`` (srukf): (T, 2, 2)."""
    scale = std if sr else std * std
    return scale[..., None, None] * xp.eye(2, dtype=dtype)


def _fail(xp: Any, failure: Array, failure_step: Array, mask: Array, code: int, k: Array) -> tuple[Array, Array]:
    new = mask & (failure == 0)
    return xp.where(new, xp.asarray(code, dtype=failure.dtype), failure), xp.where(new, k, failure_step)


def step(
    params: LoopParams, trial: TrialParams, carry: dict[str, Array], inp: dict[str, Array]
) -> tuple[dict[str, Array], dict[str, Array]]:
    """Advance every trial by one step; return the new carry and this step's record.

    ``trial`` holds the per-trial numbers (true ``[a, b, d, L1, L2]``, priors, sensor noise and rates).
    """
    x, e_int = carry["x"], carry["e_int"]
    truth = trial.truth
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

    sr, key = params.kind == "srukf", _cov_key(params)
    if params.filter:
        # C is the covariance P (ukf) or its lower Cholesky factor S (srukf).
        x_hat, C = carry["x_hat"], carry[key]
        w = params.weights
        if params.pos_on:
            std = trial.std_pos
            y_pos = z_true + std[..., None] * inp["noise"][..., 2:4]
            update = srukf.unscented_update if sr else ukf.unscented_update
            sig = carry["sig"] if params.reuse_sigma else None
            xu, Cu, ok = update(x_hat, C, _h_pos, y_pos, _noise(xp, std, sr, x.dtype), w, sig=sig)
            fire = fires(k, trial.every_pos)
            x_hat = xp.where(fire[..., None], xu, x_hat)
            C = xp.where(fire[..., None, None], Cu, C)
            failure, failure_step = _fail(xp, failure, failure_step, fire & ~ok, COVARIANCE_NOT_PD, k)
            rec["y_pos"] = xp.where(fire[..., None], y_pos, nan2)
        else:
            rec["y_pos"] = nan2
        if params.joint_on:
            std = trial.std_joint
            y_joint = x[..., 0:2] + std[..., None] * inp["noise"][..., 0:2]
            R_joint = _noise(xp, std, sr, x.dtype)
            fire = fires(k, trial.every_joint)
            if sr:  # a downdate can fail; the Joseph form cannot (its failures show in the next Cholesky)
                xu, Cu, ok = srukf.leading_update(x_hat, C, y_joint, R_joint)
                failure, failure_step = _fail(xp, failure, failure_step, fire & ~ok, COVARIANCE_NOT_PD, k)
            else:
                xu, Cu = ukf.leading_update(x_hat, C, y_joint, R_joint)
            x_hat = xp.where(fire[..., None], xu, x_hat)
            C = xp.where(fire[..., None, None], Cu, C)
            rec["y_joint"] = xp.where(fire[..., None], y_joint, nan2)
        else:
            rec["y_joint"] = nan2
        err = x_hat - xp.concat([x, truth], axis=-1)
        diverged = ~xp.all(xp.abs(err) <= trial.bound, axis=-1)  # also NaN
        failure, failure_step = _fail(xp, failure, failure_step, diverged, DIVERGED, k)
        alive = failure == 0
        # A failed trial keeps its last good estimate, so its numbers stay finite.
        x_hat = xp.where(alive[..., None], x_hat, carry["x_hat"])
        C = xp.where(alive[..., None, None], C, carry[key])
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
        # The records hold the covariance whichever the filter: P = S S^T (its diagonal: S's row sums of squares).
        P_diag = xp.sum(C * C, axis=-1) if sr else xp.linalg.diagonal(C)
        rec.update(x_hat=x_hat, P_diag=P_diag, z_hat=z_hat)
        if params.full_cov:
            rec["P"] = srukf.covariance(C) if sr else C

        def process(sig: Array) -> Array:
            # Each sigma point moves with its own a, b, d; the parameters are a random walk.
            x4 = arm.rk4_step(sig[..., 0:4], u[..., None, :], sig[..., 4:7], params.dt, 1)
            return xp.concat([x4, sig[..., 4:]], axis=-1)

        corrupt = inp["corrupt"][..., None, None]
        if sr:
            S_in = xp.where(corrupt, xp.nan, C)
            finite = xp.all(xp.isfinite(S_in), axis=(-2, -1))
            rec["nees"] = xp.where(alive & finite, ukf.nees_from_factor(err, S_in), xp.nan)
            Q_root = xp.asarray(params.Q_root, dtype=x.dtype)
            x_pred, C_pred, sig_pred, ok = srukf.predict(x_hat, S_in, process, Q_root, w)
        else:
            P_in = xp.where(corrupt, -xp.eye(9, dtype=x.dtype), C)
            # One factor serves the NEES and the time update's sigma points.
            chol = ukf.cholesky(P_in)
            rec["nees"] = xp.where(alive & chol[1], ukf.nees_from_factor(err, chol[0]), xp.nan)
            Q = xp.asarray(params.Q, dtype=x.dtype)
            x_pred, C_pred, sig_pred, ok = ukf.predict(x_hat, P_in, process, Q, w, chol=chol)
        # A failure in the predict after the last record belongs to no logged step.
        failure, failure_step = _fail(xp, failure, failure_step, ~ok & ~inp["last"], COVARIANCE_NOT_PD, k)
        alive = failure == 0
        new.update(
            failure=failure,
            failure_step=failure_step,
            x_hat=xp.where(alive[..., None], x_pred, x_hat),
            # A dead trial's covariance is reset to the prior (its factor kept) so it stays factorable.
            **{key: xp.where(alive[..., None, None], C_pred, C if sr else trial.P0)},
            sig=sig_pred,
        )
    else:
        new.update(x_hat=carry["x_hat"], sig=carry["sig"], **{key: carry[key]})
    return new, rec


def _h_pos(sig: Array) -> Array:
    """Position sensor of each sigma point, with its own L1, L2: (..., 19, 2)."""
    return arm.forward_kinematics(sig[..., 0:2], sig[..., 7:9])
