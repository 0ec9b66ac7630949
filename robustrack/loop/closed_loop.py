"""One step of the closed loop (sensors, UKF, controller, plant) as a pure function.

``step(params, trial, carry, inputs) -> (carry, record)`` is written against
the array namespace of its inputs, so the numpy driver (a Python loop over
time) and the JAX driver (a compiled loop) run the same maths
(``robustrack.sim.simulate``). No Python ``if`` on array values: sensors that may
or may not fire at a step are applied and then selected with ``where``; only
static facts (a sensor is disabled, the mode) are Python branches.

``params`` (:class:`LoopParams`) are the numbers every trial of the batch
shares; ``trial`` (:class:`TrialParams`) those that may differ per trial
(true parameters, initial state, prior, sensor noise and rates), so one
batch can hold trials of several scenarios.

Shapes: ``T`` trials, written ``(T, ...)`` below; the step is batch-first
throughout, so the same code also runs with the trials stored last (the JAX
driver's ``TrialsLast``). Sizes come from the scenario's
:class:`~robustrack.model.layout.StateLayout` (n joints, ``n_state`` estimated
states, ``n_sigma`` sigma points; the paper: 2, 9, 19). carry: ``x`` (T, 2n)
truth; the estimator's state under its ``state_keys`` (:mod:`robustrack.estimation.estimator`:
``x_hat`` (T, n_state) always, and ``P`` (T, n_state, n_state) with the time
update's sigma points ``sig`` (T, n_sigma, n_state) for the UKF, ``S`` the
lower Cholesky factor of P and ``sig`` for the square-root UKF, ``P`` for the
EKF); the controller's under its ``state_keys`` (``e_int`` (T, n_task)); ``failure`` (T,) int8 codes,
``failure_step`` (T,). inputs: ``k`` step index, ``noise_<sensor>`` (T, dim)
standard normals of each enabled sensor (:func:`noise_key`; its own stream,
:func:`robustrack.model.sensors.noise_seed`), ``last`` (scalar), and only in a
run with injected faults ``corrupt`` (T,) bool (replace P by -I, or S by NaN,
before the predict, for tests; absent, the step has no such branch: on XLA an
always-false mask as an input cost 8-15 % of the step). The sensors are
:class:`~robustrack.model.sensors.Sensor` records, updated in their order (a
static loop). The records are the same for both filters (``P_diag``, ``P``
from ``S S^T``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from robustrack.control import controller as controller_mod
from robustrack.core.xp import namespace
from robustrack.estimation import estimator as estimator_mod
from robustrack.estimation import ukf
from robustrack.loop.records import SHARED as SHARED_RECORDS  # records without a trial axis
from robustrack.model import arm as model_mod
from robustrack.model import reference
from robustrack.model.layout import StateLayout
from robustrack.model.sensors import Sensor

__all__ = [
    "SHARED_RECORDS",
    "Failure",
    "LoopParams",
    "TrialParams",
    "fires",
    "init_carry",
    "noise_key",
    "schedule",
    "step",
]

Array = Any


class Failure(IntEnum):
    """Why a trial stopped counting (0: it did not): the one definition the loop, logs, stores and reports use.

    The loop records the first failure of each trial and the step it happened at.
    """

    OK = 0
    COVARIANCE_NOT_PD = 1
    DIVERGED = 2
    JACOBIAN_SINGULAR = 3

    @property
    def label(self) -> str:
        """The name in logs, stores' flag meanings and reports, e.g. 'covariance_not_pd'."""
        return self.name.lower()

    @classmethod
    def labels(cls) -> dict[int, str]:
        """Every code and its label."""
        return {int(f): f.label for f in cls}


@dataclass(frozen=True)
class LoopParams:
    """Numbers of a scenario's loop that every trial of a batch shares (numpy arrays and Python scalars); built by
    the composition root, :func:`robustrack.sim.system.loop_params`."""

    dt: float
    substeps: int
    K: np.ndarray  # (n_task, 3 n_task)
    sin_min: float
    path: reference.PathParams
    filter: bool  # mode 'filter' (else 'perfect')
    kind: str  # estimator (robustrack.estimation.estimator.KINDS): 'ukf', 'srukf' or 'ekf'
    controller_kind: str  # robustrack.control.controller.KINDS
    layout: StateLayout
    arm: model_mod.ArmModel  # the plant's and the filter's model (robustrack.model.arm)
    sensors: tuple[Sensor, ...]  # the enabled sensors, in update order
    nominal: np.ndarray  # (n_model,) the filter's value of each model parameter it does not estimate (prior mean)
    Q: np.ndarray  # (n_state, n_state)
    Q_root: np.ndarray  # (n_state, n_state), Q = Q_root Q_root^T (for srukf)
    weights: ukf.UKFWeights
    reuse_sigma: bool
    full_cov: bool


@dataclass(frozen=True)
class TrialParams:
    """Numbers that may differ from trial to trial within one batch.

    Each field is either *shared*, with its own shape (``x0_hat`` (n_state,)), or
    *per trial*, with the trial axis first (``x0_hat`` (T, n_state)); which one is
    read off its number of axes (:data:`BASE_NDIM`). A scenario's own numbers
    are shared (no cost per trial), except the true parameters, which are
    always per trial; a batch of trials of several scenarios (a sweep's
    points, a worst-case search's candidates) has per-trial fields where the
    scenarios differ. The step broadcasts either kind.
    """

    truth: Array  # (T, n_model) true model parameters (the paper: [a, b, d, L1, L2])
    x0: Array  # (2n,) true initial state [q, w]
    x0_hat: Array  # (n_state,) initial estimate
    P0: Array  # (n_state, n_state) initial covariance
    bound: Array  # (n_state,) divergence bound per state
    std: dict[str, Array]  # sensor name -> (dim,) noise std per component (joint [rad], position [m], ...)
    every: dict[str, Array]  # sensor name -> () int, steps between its measurements

    @property
    def trials(self) -> int:
        return int(self.truth.shape[0])

    def per_trial(self, name: str, key: str | None = None) -> bool:
        """Whether field ``name`` (entry ``key`` of a per-sensor field) carries a trial axis (first, or last in
        the JAX driver's layout)."""
        v = getattr(self, name)
        return (v if key is None else v[key]).ndim > BASE_NDIM[name]

    def _apply(self, fn: Any) -> TrialParams:
        """Every array through ``fn(field, key, value)`` (key: the sensor of a per-sensor field, else None)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = {k: fn(f.name, k, a) for k, a in v.items()} if isinstance(v, dict) else fn(f.name, None, v)
        return TrialParams(**out)

    def map(self, per_trial: Any, shared: Any = None) -> TrialParams:
        """Fields through ``per_trial`` (those with a trial axis) and ``shared`` (the others; default unchanged)."""

        def one(name: str, key: str | None, v: Any) -> Any:
            return per_trial(v) if self.per_trial(name, key) else (v if shared is None else shared(v))

        return self._apply(one)

    def select(self, trials: slice) -> TrialParams:
        """The trials ``trials`` (numpy layout, trial axis first)."""
        return self.map(lambda a: a[trials])

    def full(self, name: str, key: str | None = None) -> np.ndarray:
        """Field ``name`` (entry ``key``) with its trial axis (T, ...), broadcast if it is shared (numpy layout)."""
        v = getattr(self, name)
        v = np.asarray(v if key is None else v[key])
        return v if self.per_trial(name, key) else np.broadcast_to(v, (self.trials, *v.shape))

    @staticmethod
    def concat(parts: list[TrialParams]) -> TrialParams:
        """The trials of several batches, in order, as one; a field all parts share stays shared (numpy)."""

        def one(name: str, key: str | None, _: Any) -> np.ndarray:
            def get(p: TrialParams) -> np.ndarray:
                v = getattr(p, name)
                return np.asarray(v if key is None else v[key])

            values = [get(p) for p in parts]
            shared = not any(p.per_trial(name, key) for p in parts)
            if shared and all(np.array_equal(v, values[0]) for v in values[1:]):
                return values[0]
            return np.concatenate([p.full(name, key) for p in parts])

        return parts[0]._apply(one)


#: Axes of each :class:`TrialParams` field (of each sensor's entry, for ``std`` and ``every``) without a trial axis.
BASE_NDIM = {"truth": 1, "x0": 1, "x0_hat": 1, "P0": 2, "bound": 1, "std": 1, "every": 0}


def init_carry(params: LoopParams, trial: TrialParams, xp: Any = np) -> dict[str, Array]:
    """The loop's state before step 0, in namespace ``xp`` (from numpy ``trial`` arrays)."""
    T = trial.trials
    est_state = estimator(params).initialise(
        xp.asarray(np.array(trial.full("x0_hat"), dtype=float)), xp.asarray(np.array(trial.full("P0"), dtype=float))
    )
    return {
        "x": xp.asarray(np.array(trial.full("x0"), dtype=float)),
        **est_state,
        **controller(params).initial_state(T, params.layout.n_task, xp),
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


def controller(params: LoopParams, K: Array | None = None) -> controller_mod.FeedbackLinearising:
    """The loop's controller (:mod:`robustrack.control.controller`), with gain ``K`` (default ``params.K``)."""
    return controller_mod.from_kind(
        params.controller_kind, params.K if K is None else K, params.sin_min, params.dt, params.arm
    )


def estimator(params: LoopParams) -> estimator_mod.Estimator:
    """The loop's estimator (:mod:`robustrack.estimation.estimator`); the carry holds its state under its
    ``state_keys``."""
    return estimator_mod.from_kind(params.kind, params.weights, params.reuse_sigma)


def noise_key(name: str) -> str:
    """The step input holding sensor ``name``'s standard normals (T, dim)."""
    return f"noise_{name}"


def _fail(xp: Any, failure: Array, failure_step: Array, mask: Array, code: int, k: Array) -> tuple[Array, Array]:
    new = mask & (failure == 0)
    return xp.where(new, xp.asarray(int(code), dtype=failure.dtype), failure), xp.where(new, k, failure_step)


def _measure(
    params: LoopParams,
    trial: TrialParams,
    carry: dict[str, Array],
    inp: dict[str, Array],
    est_state: estimator_mod.State,
    failure: Array,
    failure_step: Array,
    rec: dict[str, Array],
) -> tuple[estimator_mod.State, Array, Array]:
    """Every enabled sensor's measurement of the truth and the filter's update with it, in order.

    Returns ``(estimator state, failure, failure_step)``; writes each sensor's record into ``rec``.
    """
    x, truth, k = carry["x"], trial.truth, inp["k"]
    xp = namespace(x, truth)
    layout, est = params.layout, estimator(params)
    for i, sensor in enumerate(params.sensors):
        std = trial.std[sensor.name]
        y = sensor.h(x, truth, layout, params.arm) + std * inp[noise_key(sensor.name)]
        fire = fires(k, trial.every[sensor.name])
        if sensor.linear:  # ok is None where the update cannot fail
            updated, ok = est.update_selected(est_state, y, std, sensor.states)
        else:
            updated, ok = est.update_unscented(est_state, measurement_model(sensor, params), y, std, i == 0)
        est_state = estimator_mod.select(fire, updated, est_state)
        if ok is not None:
            failure, failure_step = _fail(xp, failure, failure_step, fire & ~ok, Failure.COVARIANCE_NOT_PD, k)
        rec[sensor.record] = xp.where(fire[..., None], y, xp.full(y.shape, xp.nan, dtype=x.dtype))
    return est_state, failure, failure_step


def measurement_model(sensor: Sensor, params: LoopParams) -> Any:
    """``sensor``'s measurement model of the estimator's states: points (..., k, n_state) -> (..., k, dim), each
    point with its own model parameters (the sigma points; the EKF's and the bound's difference stencils)."""
    layout, nominal, arm = params.layout, params.nominal, params.arm
    return lambda sig: sensor.h(sig, layout.model_vector(sig, nominal), layout, arm)


def process_model(params: LoopParams, u: Array) -> Any:
    """The estimator's process model under torque ``u`` (..., n_joints): points (..., k, n_state) -> (..., k, n_state).

    One RK4 step of dt (the filter's: one substep) of the joint states, each point with its own model
    parameters; the parameters are a random walk (their mean does not move).
    """
    layout, arm = params.layout, params.arm

    def process(sig: Array) -> Array:
        p_sig = layout.model_vector(sig, params.nominal)
        abd_sig, L_sig = p_sig[..., layout.model_dynamics], p_sig[..., layout.model_lengths]
        xj = arm.rk4_step(sig[..., layout.joint], u[..., None, :], abd_sig, L_sig, params.dt, 1)
        return namespace(sig, u).concat([xj, sig[..., layout.p]], axis=-1)

    return process


Fails = tuple[Array, Array]  # (failure (T,) codes, failure_step (T,)): the first failure of each trial


def step(
    params: LoopParams, trial: TrialParams, carry: dict[str, Array], inp: dict[str, Array]
) -> tuple[dict[str, Array], dict[str, Array]]:
    """Advance every trial by one step; return the new carry and this step's record.

    ``trial`` holds the per-trial numbers (true model parameters, priors, sensor noise and rates). The order:
    the sensors and the filter's updates (:func:`_estimate`), the controller on the estimate
    (:func:`_control`), the plant's RK4 step under its torque, the filter's time update (:func:`_predict`).
    """
    x, truth, k = carry["x"], trial.truth, inp["k"]
    layout, arm = params.layout, params.arm
    abd_true, L_true = truth[..., layout.model_dynamics], truth[..., layout.model_lengths]
    refs, rec = _reference(params, x, L_true, k)
    fails: Fails = (carry["failure"], carry["failure_step"])
    est = estimator(params)
    est_before = {key: carry[key] for key in est.state_keys}
    if params.filter:
        est_state, err, fails = _estimate(params, trial, carry, inp, est_before, fails, rec)
        estimate = _model_estimate(params, est_state["x_hat"])
    else:
        estimate = (x[..., layout.q], x[..., layout.w], abd_true, L_true)
    u, z_hat, ctrl_next, fails = _control(params, carry, refs, estimate, fails, k, rec)
    new: dict[str, Array] = {"x": arm.rk4_step(x, u, abd_true, L_true, params.dt, params.substeps), **ctrl_next}
    if params.filter:
        # The records hold the covariance whichever the filter.
        rec.update(x_hat=est_state["x_hat"], P_diag=est.variances(est_state), z_hat=z_hat)
        if params.full_cov:
            rec["P"] = est.covariance(est_state)
        est_next, fails = _predict(params, trial, inp, est_state, err, u, fails, rec)
        new.update(est_next)
    else:
        new.update(est_before)
    new["failure"], new["failure_step"] = fails
    return new, rec


def _reference(params: LoopParams, x: Array, L_true: Array, k: Array) -> tuple[tuple[Array, ...], dict[str, Array]]:
    """The task reference ``(z_ref, dz_ref, ddz_ref)`` at step ``k`` and the step's first records (the truth's
    joint states and task output, the reference)."""
    xp, layout, arm = namespace(x), params.layout, params.arm
    z_ref, dz_ref, ddz_ref = reference.task_reference(xp.asarray(k * params.dt, dtype=x.dtype), params.path, arm.task)
    rec: dict[str, Array] = {
        "q": x[..., layout.q],
        "w": x[..., layout.w],
        "z": arm.forward_kinematics(x[..., layout.q], L_true),
        "z_ref": z_ref,
        "dz_ref": dz_ref,
        "ddz_ref": ddz_ref,
    }
    return (z_ref, dz_ref, ddz_ref), rec


def _estimate(
    params: LoopParams,
    trial: TrialParams,
    carry: dict[str, Array],
    inp: dict[str, Array],
    est_before: estimator_mod.State,
    fails: Fails,
    rec: dict[str, Array],
) -> tuple[estimator_mod.State, Array, Fails]:
    """The sensors' updates and the divergence check: ``(estimator state, error of its mean (T, n_state),
    fails)``; a trial that failed keeps its last good state, so its numbers stay finite."""
    x, k = carry["x"], inp["k"]
    xp = namespace(x, trial.truth)
    est_state, failure, failure_step = _measure(params, trial, carry, inp, est_before, *fails, rec)
    err = est_state["x_hat"] - params.layout.augment(x, trial.truth)
    diverged = ~xp.all(xp.abs(err) <= trial.bound, axis=-1)  # also NaN
    failure, failure_step = _fail(xp, failure, failure_step, diverged, Failure.DIVERGED, k)
    return estimator_mod.select(failure == 0, est_state, est_before), err, (failure, failure_step)


def _model_estimate(params: LoopParams, x_hat: Array) -> tuple[Array, Array, Array, Array]:
    """The controller's view of the estimate ``x_hat`` (T, n_state): ``(q, w, dynamics parameters, lengths)``."""
    lay = params.layout
    p_hat = lay.model_vector(x_hat, params.nominal)
    return x_hat[..., lay.q], x_hat[..., lay.w], p_hat[..., lay.model_dynamics], p_hat[..., lay.model_lengths]


def _control(
    params: LoopParams,
    carry: dict[str, Array],
    refs: tuple[Array, ...],
    estimate: tuple[Array, Array, Array, Array],
    fails: Fails,
    k: Array,
    rec: dict[str, Array],
) -> tuple[Array, Array, dict[str, Array], Fails]:
    """The controller's torque (zero for a failed trial), estimated task output, next state, and fails."""
    x = carry["x"]
    xp = namespace(x)
    ctrl = controller(params, xp.asarray(params.K, dtype=x.dtype))
    ctrl_state = {name: carry[name] for name in ctrl.state_keys}
    u, singular, z_hat, ctrl_next = ctrl.step(ctrl_state, *refs, *estimate)
    failure, failure_step = _fail(xp, *fails, singular, Failure.JACOBIAN_SINGULAR, k)
    u = xp.where((failure == 0)[..., None], u, 0.0 * u)
    rec.update(u=u, **ctrl_state)  # the controller's state as this step used it
    return u, z_hat, ctrl_next, (failure, failure_step)


def _predict(
    params: LoopParams,
    trial: TrialParams,
    inp: dict[str, Array],
    est_state: estimator_mod.State,
    err: Array,
    u: Array,
    fails: Fails,
    rec: dict[str, Array],
) -> tuple[estimator_mod.State, Fails]:
    """The NEES record of ``err`` and the filter's time update under torque ``u``: the next state and fails."""
    est = estimator(params)
    xp = namespace(err, u)
    process = process_model(params, u)
    # A structural choice (the input's presence), not a test of array values.
    corrupted = est.corrupt(est_state, inp["corrupt"][..., None, None]) if "corrupt" in inp else est_state
    nees, finite, reuse = est.nees_and_factor(err, corrupted)
    rec["nees"] = xp.where((fails[0] == 0) & finite, nees, xp.nan)
    noise = estimator_mod.ProcessNoise(
        xp.asarray(params.Q, dtype=err.dtype), xp.asarray(params.Q_root, dtype=err.dtype)
    )
    predicted, ok = est.predict(corrupted, process, noise, reuse=reuse)
    # A failure in the predict after the last record belongs to no logged step.
    failure, failure_step = _fail(xp, *fails, ~ok & ~inp["last"], Failure.COVARIANCE_NOT_PD, inp["k"])
    # A dead trial keeps its estimate, its covariance reset to the prior (its factor kept): it stays factorable.
    est_next = estimator_mod.select(failure == 0, predicted, est.reset(est_state, trial.P0))
    return est_next, (failure, failure_step)
