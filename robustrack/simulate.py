"""The closed-loop time loop over all trials at once, with seeded per-trial noise streams.

The maths of a step is :func:`robustrack.closed_loop.step`; this module
drives it: on numpy, one Python loop over time steps with every array
carrying the trial axis first (truth (T, 4), estimate (T, 9), covariance
(T, 9, 9), sigma points (T, 19, 9)); on JAX, ``robustrack.backend_jax``.
Results leave the loop in chunks of records, handed to *sinks* (the HDF5
writer, the metrics accumulator), so memory does not grow with the run's
length and this module writes no files.

Step k (time t_k = k dt), for k = 0..N (N = duration / dt, so N + 1 records):

1. sensors that fire at k measure the true plant (position first, then joints);
2. the filter updates its estimate with them (at k = 0 from the prior);
3. the controller computes the torque u_k from the estimate (or, in mode
   'perfect', from the truth) and the reference at t_k;
4. the truth advances over dt with u_k held (RK4, ``substeps``), and the
   filter predicts through one RK4 step with the same u_k (after the last
   record this only feeds a carry that is discarded).

Trial k's noise comes from ``SeedSequence(seed + k)``, so trial k of a batch
equals a one-trial run with seed ``seed + k``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Protocol

import numpy as np

from robustrack import closed_loop
from robustrack.config import Scenario

__all__ = ["Failure", "RunResult", "Sink", "run", "sample_truth", "trial_rngs"]


class Failure(IntEnum):
    """Why a trial stopped counting (0: it did not)."""

    OK = 0
    COVARIANCE_NOT_PD = closed_loop.COVARIANCE_NOT_PD
    DIVERGED = closed_loop.DIVERGED
    JACOBIAN_SINGULAR = closed_loop.JACOBIAN_SINGULAR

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
    block_trials: int | None = None,
    backend: str = "numpy",
    truth: np.ndarray | None = None,
) -> RunResult:
    """Simulate ``scenario``; stream chunks of records to ``sinks``; return the run's result.

    ``backend`` 'numpy' (the reference) or 'jax' (robustrack.backend_jax): the
    same step function, the same noise. On numpy, trials are processed in
    blocks of ``block_trials`` (default: one block per core, at most 1024
    trials), the blocks of a chunk in parallel threads (docs/performance.md). ``progress(records_done)``
    is called after every chunk. ``force_covariance_failure`` {trial: step}
    corrupts that trial's covariance at that step (fault injection for tests).
    ``truth`` (T, 5) is :func:`sample_truth` of the scenario when the caller
    already drew it.
    """
    sim = scenario.simulation
    T, N = sim.trials, sim.n_steps
    noise_rngs, _ = trial_rngs(sim.seed, T)
    truth = sample_truth(scenario) if truth is None else truth  # (T, 5)
    corrupt_at: dict[int, np.ndarray] = {}
    for trial, at in (force_covariance_failure or {}).items():
        corrupt_at.setdefault(at, np.zeros(T, dtype=bool))[trial] = True
    n_records = N + 1
    t_start = time.perf_counter()
    if backend == "jax":
        from robustrack.backend_jax import run_jax

        failure, failure_step, extras = run_jax(
            scenario, truth, lambda S: _draw_noise(noise_rngs, S), sinks, progress, chunk_steps, corrupt_at
        )
        return RunResult(
            n_records, T, truth, failure, failure_step, time.perf_counter() - t_start, {"backend": "jax", **extras}
        )
    if backend != "numpy":
        raise ValueError(f"unknown backend {backend!r}: use numpy or jax")

    params = closed_loop.LoopParams.from_scenario(scenario)
    pos_every, joint_every = params.every(scenario)
    if block_trials is None:
        # One block per core (numpy releases the GIL inside its array operations), at most 1024.
        workers = min(os.cpu_count() or 1, T)
        block_trials = min(-(-T // workers), 1024)
    blocks = [slice(b, min(b + block_trials, T)) for b in range(0, T, block_trials)]
    carries = [closed_loop.init_carry(params, blk.stop - blk.start) for blk in blocks]
    no_corrupt = np.zeros(T, dtype=bool)

    def advance(b: int, c0: int, S: int, noise: np.ndarray) -> dict[str, np.ndarray]:
        """Run block b over records c0 .. c0 + S - 1; return its records stacked over steps."""
        blk = blocks[b]
        carry, tr = carries[b], truth[blk]
        buf: dict[str, list[np.ndarray]] = {}
        for j in range(S):
            k = c0 + j
            inp = {
                "k": k,
                "noise": noise[j, blk],
                "fire_pos": pos_every > 0 and k % pos_every == 0,
                "fire_joint": joint_every > 0 and k % joint_every == 0,
                "last": k == N,
                "corrupt": corrupt_at.get(k, no_corrupt)[blk],
            }
            carry, rec = closed_loop.step(params, tr, carry, inp)
            for name, value in rec.items():
                buf.setdefault(name, []).append(value)
        carries[b] = carry
        return {name: np.stack(vals) for name, vals in buf.items()}

    with ThreadPoolExecutor(max_workers=len(blocks)) as pool:
        for c0 in range(0, n_records, chunk_steps):
            S = min(chunk_steps, n_records - c0)
            noise = _draw_noise(noise_rngs, S)
            parts = list(pool.map(lambda b, c0=c0, S=S, noise=noise: advance(b, c0, S, noise), range(len(blocks))))
            chunk = {
                name: parts[0][name]
                if name in closed_loop.SHARED_RECORDS
                else np.concatenate([p[name] for p in parts], axis=1)
                for name in parts[0]
            }
            chunk["t"] = np.arange(c0, c0 + S) * sim.dt_s
            for sink in sinks:
                sink(c0, chunk)
            if progress is not None:
                progress(c0 + S)

    return RunResult(
        n_records=n_records,
        trials=T,
        true_params=truth,
        failure=np.concatenate([c["failure"] for c in carries]),
        failure_step=np.concatenate([c["failure_step"] for c in carries]),
        wall_time_s=time.perf_counter() - t_start,
        extras={"backend": "numpy", "compile_s": 0.0, "device": "cpu"},
    )
