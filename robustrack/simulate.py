"""The closed-loop time loop over all trials at once, with seeded per-trial noise streams.

One Python loop over time steps; every array inside carries the trial axis
first: truth (T, 4), estimate (T, 9), covariance (T, 9, 9), sigma points
(T, 19, 9). Results leave the loop in chunks of records, handed to *sinks*
(the HDF5 writer, the metrics accumulator), so memory does not grow with the
run's length and this module writes no files.

Step k (time t_k = k dt), for k = 0..N (N = duration / dt, so N + 1 records):

1. sensors that fire at k measure the true plant (position first, then joints);
2. the filter updates its estimate with them (at k = 0 from the prior);
3. the controller computes the torque u_k from the estimate (or, in mode
   'perfect', from the truth) and the reference at t_k;
4. for k < N, the truth advances over dt with u_k held (RK4, ``substeps``),
   and the filter predicts through one RK4 step with the same u_k.

Trial k's noise comes from ``SeedSequence(seed + k)``, so trial k of a batch
equals a one-trial run with seed ``seed + k``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Protocol

import numpy as np

from robustrack import arm, control, reference, ukf
from robustrack.config import Scenario

__all__ = ["Failure", "RunResult", "Sink", "run", "sample_truth", "trial_rngs"]


class Failure(IntEnum):
    """Why a trial stopped counting (0: it did not)."""

    OK = 0
    COVARIANCE_NOT_PD = 1
    DIVERGED = 2
    JACOBIAN_SINGULAR = 3

    @property
    def label(self) -> str:
        return self.name.lower()


class Sink(Protocol):
    """Receives the records ``start .. start + len(chunk['t'])`` of a run."""

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None: ...


@dataclass
class RunResult:
    """What the loop returns besides the chunks it streamed."""

    n_records: int
    trials: int
    true_params: np.ndarray  # (T, 5) [a, b, d, L1, L2]
    failure: np.ndarray  # (T,) Failure codes
    failure_step: np.ndarray  # (T,) step of the failure, -1 if none
    wall_time_s: float
    extras: dict[str, Any] = field(default_factory=dict)

    def status(self, dt: float) -> list[str]:
        """Per-trial status text: 'ok' or 'reason at step k (t = ... s)'."""
        out = []
        for code, step in zip(self.failure, self.failure_step, strict=True):
            if code == Failure.OK:
                out.append("ok")
            else:
                out.append(f"{Failure(int(code)).label} at step {int(step)} (t = {step * dt:.2f} s)")
        return out


def trial_rngs(seed: int, trials: int) -> tuple[list[np.random.Generator], list[np.random.Generator]]:
    """Per-trial (noise, truth) generators from ``SeedSequence(seed + k)``."""
    noise, truth = [], []
    for k in range(trials):
        n_ss, t_ss = np.random.SeedSequence(seed + k).spawn(2)
        noise.append(np.random.default_rng(n_ss))
        truth.append(np.random.default_rng(t_ss))
    return noise, truth


def sample_truth(scenario: Scenario) -> np.ndarray:
    """True ``[a, b, d, L1, L2]`` of each trial (T, 5), from each trial's own truth stream."""
    trials = scenario.simulation.trials
    if scenario.simulation.truth == "fixed":
        return np.broadcast_to(scenario.true_params(), (trials, 5)).copy()
    mean, std = scenario.prior_mean()[4:], scenario.prior_std()[4:]
    _, rngs = trial_rngs(scenario.simulation.seed, trials)
    draws = np.stack([rng.standard_normal(5) for rng in rngs])
    # A draw more than 3 std away would not be "within the prior's uncertainty".
    return mean + std * np.clip(draws, -3.0, 3.0)


def _draw_noise(rngs: list[np.random.Generator], steps: int) -> np.ndarray:
    """Standard normals (steps, T, 4): joint (2) then position (2), drawn every step."""
    return np.stack([rng.standard_normal((steps, 4)) for rng in rngs], axis=1)


def run(
    scenario: Scenario,
    sinks: Sequence[Sink] = (),
    progress: Callable[[int], None] | None = None,
    chunk_steps: int = 250,
    force_covariance_failure: dict[int, int] | None = None,
) -> RunResult:
    """Simulate ``scenario``; stream chunks of records to ``sinks``; return the run's result.

    ``progress(records_done)`` is called after every chunk.
    ``force_covariance_failure`` {trial: step} corrupts that trial's covariance
    at that step (for tests of the failure path only).
    """
    sim = scenario.simulation
    T, N, dt = sim.trials, sim.n_steps, sim.dt_s
    filt = scenario.mode == "filter"
    path = scenario.reference.path()
    K = np.asarray(scenario.controller.K, dtype=float)
    sin_min = scenario.controller.sin_elbow_min
    noise_rngs, _ = trial_rngs(sim.seed, T)
    params = sample_truth(scenario)  # (T, 5)
    abd_true, L_true = params[:, 0:3], params[:, 3:5]
    x_true = np.broadcast_to(np.asarray([*scenario.plant.q0_rad, *scenario.plant.w0_rad_s]), (T, 4)).copy()

    joint, pos = scenario.sensors.joint, scenario.sensors.position
    joint_every = round(1.0 / (dt * joint.rate_hz)) if (filt and joint.enabled) else 0
    pos_every = round(1.0 / (dt * pos.rate_hz)) if (filt and pos.enabled) else 0
    R_joint = np.eye(2) * joint.std_rad**2
    R_pos = np.eye(2) * pos.std_m**2
    H_joint = np.concatenate([np.eye(2), np.zeros((2, 7))], axis=1)

    x0_hat = scenario.prior_mean()
    std0 = scenario.prior_std()
    x_hat = np.broadcast_to(x0_hat, (T, 9)).copy()
    P = np.broadcast_to(np.diag(std0**2), (T, 9, 9)).copy()
    weights = ukf.ukf_weights(9, scenario.filter.alpha, scenario.filter.beta, scenario.filter.kappa)
    q_rate = scenario.filter.rate_noise_std_rad_s**2
    Q = np.diag([0.0, 0.0, q_rate, q_rate, *scenario.filter.param_noise_var.values()])
    bound = scenario.filter.divergence_sigma * std0
    sig_pred: np.ndarray | None = None  # sigma points of the last time update
    reuse = scenario.filter.update_sigma_points == "propagated"

    e_int = np.zeros((T, 2))
    failure = np.zeros(T, dtype=np.int8)
    failure_step = np.full(T, -1, dtype=np.int64)
    force = force_covariance_failure or {}

    def fail(mask: np.ndarray, code: Failure, k: int) -> None:
        new = mask & (failure == Failure.OK)
        failure[new] = code
        failure_step[new] = k

    def process(sig: np.ndarray, u: np.ndarray) -> np.ndarray:
        # Each sigma point moves with its own a, b, d; parameters are a random walk.
        x4 = arm.rk4_step(sig[..., 0:4], u[:, None, :], sig[..., 4:7], dt, 1)
        return np.concatenate([x4, sig[..., 4:]], axis=-1)

    def h_pos(sig: np.ndarray) -> np.ndarray:
        return arm.forward_kinematics(sig[..., 0:2], sig[..., 7:9])

    t_start = time.perf_counter()
    n_records = N + 1
    for c0 in range(0, n_records, chunk_steps):
        S = min(chunk_steps, n_records - c0)
        noise = _draw_noise(noise_rngs, S)
        buf: dict[str, list[np.ndarray]] = {}

        def rec(name: str, value: np.ndarray, buf: dict[str, list[np.ndarray]] = buf) -> None:
            buf.setdefault(name, []).append(value)

        for j in range(S):
            k = c0 + j
            t = k * dt
            z_true = arm.forward_kinematics(x_true[:, 0:2], L_true)
            z_ref, dz_ref, ddz_ref = reference.reference(np.asarray(t), path)

            if filt:
                alive = failure == Failure.OK
                x_old, P_old = x_hat, P
                nan2 = np.full((T, 2), np.nan)
                y_pos, y_joint = nan2, nan2
                if pos_every and k % pos_every == 0:
                    y_pos = z_true + pos.std_m * noise[j, :, 2:4]
                    x_hat, P, ok = ukf.unscented_update(
                        x_hat, P, h_pos, y_pos, R_pos, weights, sig=sig_pred if reuse else None
                    )
                    fail(~ok, Failure.COVARIANCE_NOT_PD, k)
                if joint_every and k % joint_every == 0:
                    y_joint = x_true[:, 0:2] + joint.std_rad * noise[j, :, 0:2]
                    x_hat, P = ukf.linear_update(x_hat, P, H_joint, y_joint, R_joint)
                err = x_hat - np.concatenate([x_true, params], axis=1)
                diverged = ~np.all(np.abs(err) <= bound, axis=1)  # also catches NaN
                fail(diverged & alive, Failure.DIVERGED, k)
                alive = failure == Failure.OK
                x_hat = np.where(alive[:, None], x_hat, x_old)
                P = np.where(alive[:, None, None], P, P_old)
                est_q, est_w, est_abd, est_L = x_hat[:, 0:2], x_hat[:, 2:4], x_hat[:, 4:7], x_hat[:, 7:9]
            else:
                est_q, est_w, est_abd, est_L = x_true[:, 0:2], x_true[:, 2:4], abd_true, L_true

            z_hat = arm.forward_kinematics(est_q, est_L)
            x_e = control.error_state(z_ref, dz_ref, z_hat, est_q, est_w, est_L, e_int)
            u, singular = control.control_law(K, x_e, ddz_ref, est_q, est_w, est_abd, est_L, sin_min)
            fail(singular, Failure.JACOBIAN_SINGULAR, k)
            alive = failure == Failure.OK
            u = np.where(alive[:, None], u, 0.0)

            rec("q", x_true[:, 0:2])
            rec("w", x_true[:, 2:4])
            rec("z", z_true)
            rec("z_ref", z_ref)
            rec("dz_ref", dz_ref)
            rec("ddz_ref", ddz_ref)
            rec("u", u)
            rec("e_int", e_int)
            if filt:
                rec("x_hat", x_hat)
                rec("P_diag", np.diagonal(P, axis1=1, axis2=2))
                if scenario.simulation.log_full_covariance:
                    rec("P", P)
                rec("nees", np.where(alive, ukf.nees(err, P), np.nan))
                rec("z_hat", z_hat)
                rec("y_joint", y_joint)
                rec("y_pos", y_pos)

            e_int = control.integrate_error(e_int, z_ref, z_hat, dt)
            if k == N:
                break
            x_true = arm.rk4_step(x_true, u, abd_true, dt, sim.substeps)
            if filt:
                for trial, step in force.items():
                    if step == k:
                        P = P.copy()
                        P[trial] = -np.eye(9)
                x_pred, P_pred, sig_pred, ok = ukf.predict(x_hat, P, lambda s, u=u: process(s, u), Q, weights)
                fail(~ok, Failure.COVARIANCE_NOT_PD, k)
                alive = failure == Failure.OK
                x_hat = np.where(alive[:, None], x_pred, x_hat)
                P = np.where(alive[:, None, None], P_pred, np.broadcast_to(np.diag(std0**2), P.shape))

        chunk = {name: np.stack(vals) for name, vals in buf.items()}
        chunk["t"] = np.arange(c0, c0 + S) * dt
        for sink in sinks:
            sink(c0, chunk)
        if progress is not None:
            progress(c0 + S)

    return RunResult(
        n_records=n_records,
        trials=T,
        true_params=params,
        failure=failure,
        failure_step=failure_step,
        wall_time_s=time.perf_counter() - t_start,
    )
