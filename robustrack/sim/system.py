"""The composition root: a validated scenario, or several that share one batch, into the system the drivers run.

:func:`compose` is the one function that reads a :class:`~robustrack.config.scenario.Scenario` for a run. It
builds, once, the loop's shared numbers (:class:`~robustrack.loop.closed_loop.LoopParams`: the arm model, the
state layout, the sensors, the estimator's and the controller's kinds, the reference, the step's constants), the
numbers of each trial (:class:`~robustrack.loop.closed_loop.TrialParams`: true parameters, initial state, prior,
sensor noise and rates), the number of steps and each trial's noise seed. Everything after it (the numpy and JAX
drivers, the metrics, the log's sizes) takes the :class:`System`, never the scenario. docs/architecture.md.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from robustrack.config import build
from robustrack.config.scenario import Scenario
from robustrack.core.seeds import trial_rngs
from robustrack.estimation import srukf, ukf
from robustrack.loop.closed_loop import LoopParams, TrialParams
from robustrack.loop.metrics import MetricsAccumulator
from robustrack.model.layout import StateLayout

__all__ = ["System", "batch_key", "compose", "loop_params", "sample_truth", "trial_params"]


@dataclass(frozen=True)
class System:
    """What a run simulates: the loop, its trials, its length and the trials' noise seeds."""

    params: LoopParams  # shared by every trial
    trial: TrialParams  # per trial (T trials)
    n_steps: int  # N steps of dt, N + 1 records
    seeds: tuple[int, ...]  # (T,) trial k's noise seed (robustrack.model.sensors.noise_seed)

    @property
    def layout(self) -> StateLayout:
        return self.params.layout

    @property
    def trials(self) -> int:
        return self.trial.trials

    @property
    def n_records(self) -> int:
        return self.n_steps + 1

    @property
    def pose(self) -> bool:
        """The task output is the pose (x, y, theta) of a 3-link arm, else the position (x, y)."""
        return self.params.arm.task == "pose"

    def accumulator(self) -> MetricsAccumulator:
        """The metrics of a run of this system (its records, trials, step, filter mode and task), the trials'
        truth set."""
        p = self.params
        acc = MetricsAccumulator(self.n_records, self.trials, p.dt, p.filter, layout=p.layout, pose=self.pose)
        acc.set_truth(self.trial.truth)
        return acc


def loop_params(sc: Scenario) -> LoopParams:
    """The numbers of ``sc``'s loop that every trial of a batch shares."""
    f = sc.filter
    layout = build.layout(sc)
    q_rate = f.rate_noise_std_rad_s**2
    param_var = layout.select_params(sc.param_noise_var())
    Q = np.diag([*([0.0] * layout.n_joints), *([q_rate] * layout.n_joints), *param_var])
    return LoopParams(
        dt=sc.simulation.dt_s,
        substeps=sc.simulation.substeps,
        K=np.asarray(sc.controller.K, dtype=float),
        sin_min=sc.controller.sin_elbow_min,
        path=sc.reference.path(),
        filter=sc.mode == "filter",
        kind=f.kind,
        controller_kind=sc.controller.kind,
        layout=layout,
        arm=build.arm_model(sc),
        sensors=build.sensors(sc, layout),
        nominal=sc.prior_mean()[layout.n_joint_state :],
        Q=Q,
        Q_root=srukf.matrix_root(Q),
        # The EKF uses no weights: its kappa is not checked, so the weights take kappa's default.
        weights=ukf.ukf_weights(layout.n_state, f.alpha, f.beta, f.kappa if f.kind != "ekf" else 0.0),
        reuse_sigma=f.update_sigma_points == "propagated",
        full_cov=sc.simulation.log_full_covariance,
    )


def trial_params(sc: Scenario, truth: np.ndarray) -> TrialParams:
    """``sc``'s numbers, shared by its trials, with their true parameters ``truth`` (T, n_model)."""
    from robustrack.config import uncertainty

    layout = build.layout(sc)
    std0 = layout.from_full(sc.prior_std())
    sensors = build.sensors(sc, layout)
    std = {s.name: np.asarray(s.std, dtype=float) for s in sensors}
    # The uncertainty section may give each trial its own noise std of a sensor.
    for name, v in uncertainty.trial_noise_std(sc).items():
        if name in std:
            std[name] = np.multiply.outer(v, np.ones_like(std[name]))
    return TrialParams(
        truth=np.asarray(truth, dtype=float),
        x0=sc.initial_state(),
        x0_hat=layout.from_full(sc.prior_mean()),
        P0=np.diag(std0**2),
        bound=sc.filter.divergence_sigma * std0,
        std=std,
        every={s.name: np.asarray(s.every, dtype=np.int64) for s in sensors},
    )


def sample_truth(scenario: Scenario) -> np.ndarray:
    """True model parameters of each trial (T, n_model), from each trial's own truth stream."""
    trials = scenario.simulation.trials
    if scenario.uncertainty is not None:  # fixed at uncertainty.at (or nominal), or drawn from the box
        from robustrack.config import uncertainty

        return uncertainty.true_params_at(scenario, uncertainty.points(scenario))
    truth = scenario.true_params()
    if scenario.simulation.truth == "fixed":
        return np.broadcast_to(truth, (trials, truth.shape[-1])).copy()
    n = truth.shape[-1]
    mean, std = scenario.prior_mean()[-n:], scenario.prior_std()[-n:]
    _, rngs = trial_rngs(scenario.simulation.seed, trials)
    draws = np.stack([rng.standard_normal(n) for rng in rngs])
    # A draw more than 3 std away would not be "within the prior's uncertainty".
    return mean + std * np.clip(draws, -3.0, 3.0)


def batch_key(scenario: Scenario) -> str:
    """What trials of one batch must share: the scenario without the fields :class:`TrialParams` carries.

    Scenarios with equal keys run as one batch (:func:`compose`), trial by trial exactly as they would alone.
    """
    d = scenario.model_dump(mode="json")
    for section in ("plant", "prior"):
        d.pop(section)
    for sensor in d["sensors"]:
        d["sensors"][sensor] = {"enabled": d["sensors"][sensor]["enabled"]}
    for field_ in ("seed", "trials", "truth"):
        d["simulation"].pop(field_)
    d["filter"].pop("divergence_sigma")
    d.pop("uncertainty")  # its truth and noise stds are per trial
    d["controller"].pop("gain_file")  # its K is in the key
    return json.dumps(d, sort_keys=True)


def compose(members: Sequence[Scenario], truths: Sequence[np.ndarray] | None = None) -> System:
    """The system of the trials of ``members`` (scenarios of one :func:`batch_key`) as one batch.

    Trial ``j`` of member ``m`` is trial ``offset_m + j`` of the batch: the same seed, truth, prior, noise
    and sensor rates as trial ``j`` of ``m`` alone. ``truths`` are the members' true parameters (T_m, n_model)
    when the caller drew them (default: :func:`sample_truth`).
    """
    key = batch_key(members[0])
    if any(batch_key(m) != key for m in members[1:]):
        raise ValueError("run_batch: the scenarios differ in more than per-trial numbers (batch_key)")
    if truths is None:
        truths = [sample_truth(m) for m in members]
    trial = TrialParams.concat([trial_params(m, t) for m, t in zip(members, truths, strict=True)])
    seeds = tuple(m.simulation.seed + k for m in members for k in range(m.simulation.trials))
    return System(loop_params(members[0]), trial, members[0].simulation.n_steps, seeds)
