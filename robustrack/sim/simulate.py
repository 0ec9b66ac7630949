"""The closed-loop time loop over all trials at once, with seeded per-trial noise streams.

The maths of a step is :func:`robustrack.loop.closed_loop.step`; this module
drives it: on numpy, one Python loop over time steps with every array
carrying the trial axis first (truth (T, 2n), estimate (T, n_state),
covariance (T, n_state, n_state), sigma points (T, n_sigma, n_state): sizes of
the scenario's :class:`~robustrack.model.layout.StateLayout`); on JAX,
``robustrack.sim.backend_jax``.
Results leave the loop in chunks of records (:mod:`robustrack.loop.records`),
handed to *sinks* (the HDF5 writer, the metrics accumulator) by the one
chunk loop of :func:`robustrack.sim.driver.drive`, so memory does not grow with
the run's length and this module writes no files.

Step k (time t_k = k dt), for k = 0..N (N = duration / dt, so N + 1 records):

1. sensors that fire at k measure the true plant (position first, then joints);
2. the filter updates its estimate with them (at k = 0 from the prior);
3. the controller computes the torque u_k from the estimate (or, in mode
   'perfect', from the truth) and the reference at t_k;
4. the truth advances over dt with u_k held (RK4, ``substeps``), and the
   filter predicts through one RK4 step with the same u_k (after the last
   record this only feeds a carry that is discarded).

Trial k's noise comes from ``SeedSequence(seed + k)``, so trial k of a batch
equals a one-trial run with seed ``seed + k``: each sensor draws from its own
stream, spawned from that seed by the sensor's name
(:func:`robustrack.model.sensors.noise_seed`), so enabling a sensor changes no
other sensor's noise.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robustrack.config.scenario import CHUNK_STEPS, Scenario, chunk_steps_for
from robustrack.core import interrupt, primitives
from robustrack.core.seeds import seed_rngs, trial_rngs
from robustrack.loop import closed_loop
from robustrack.model import sensors
from robustrack.sim import driver, executor
from robustrack.sim.system import System, compose

__all__ = [
    "Failure",
    "RunResult",
    "Sink",
    "run",
    "run_batch",
    "run_system",
    "seed_rngs",
    "sensor_rngs",
    "trial_rngs",
]


#: Why a trial stopped counting (defined in robustrack.loop.closed_loop, where the loop records it).
Failure = closed_loop.Failure

Sink = driver.Sink


@dataclass
class RunResult:
    """What the loop returns besides the chunks it streamed."""

    n_records: int
    trials: int
    true_params: np.ndarray  # (T, n_model) the model parameters (the paper: [a, b, d, L1, L2])
    failure: np.ndarray  # (T,) Failure codes
    failure_step: np.ndarray  # (T,) step of the failure, -1 if none
    wall_time_s: float
    extras: dict[str, Any] = field(default_factory=dict)
    #: Records simulated: n_records, or fewer when the run stopped because every trial had failed.
    records_run: int = -1

    def __post_init__(self) -> None:
        if self.records_run < 0:
            self.records_run = self.n_records

    @property
    def stopped_early(self) -> bool:
        return self.records_run < self.n_records

    def status(self, dt: float) -> list[str]:
        """Per-trial status text: 'ok' or 'reason at step k (t = ... s)'."""
        out = []
        for code, step in zip(self.failure, self.failure_step, strict=True):
            if code == Failure.OK:
                out.append("ok")
            else:
                out.append(f"{Failure(int(code)).label} at step {int(step)} (t = {step * dt:.2f} s)")
        return out


def sensor_rngs(seeds: Sequence[int], names: Sequence[str]) -> dict[str, list[np.random.Generator]]:
    """Each sensor's noise generators, one per trial seed (:func:`robustrack.model.sensors.noise_seed`)."""
    return {n: [np.random.default_rng(sensors.noise_seed(s, n)) for s in seeds] for n in names}


def _draw_noise(
    rngs: dict[str, list[np.random.Generator]],
    dims: dict[str, int],
    steps: int,
    trials: slice = slice(None),
    out: dict[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Standard normals (steps, T_slice, dim) of each sensor for the trials ``trials``, from their own streams.

    Each trial has its own generator, so a slice of trials is drawn alone
    and gives the numbers a draw of all would give them: the JAX driver
    draws a block at a time, the numpy one a worker's slice at a time.

    ``out``: per sensor a C-contiguous buffer (T_slice, S, dim), trials first, ``S >= steps``; each trial's
    numbers go straight into its rows ``[k, :steps]`` (the same numbers: a generator fills ``out=`` as it
    fills a new array) and ``out`` is returned. The JAX driver's block buffers take them so, without the
    stacked copy (host time per trial-step 0.085 -> 0.060 us, docs/performance.md).
    """
    if out is not None:
        if out.keys() != rngs.keys():
            raise ValueError(f"noise buffers for {sorted(out)}, sensors {sorted(rngs)}")
        for n, rs in rngs.items():
            buf = out[n]
            # A generator fills an F-ordered out= in memory order: right numbers, wrong places.
            if not buf.flags.c_contiguous or buf.ndim != 3 or buf.shape[1] < steps or buf.shape[2] != dims[n]:
                raise ValueError(f"{n}: noise buffer {buf.shape} (C order: {buf.flags.c_contiguous}) for {steps} steps")
            for rng, rows in zip(rs[trials], buf, strict=True):
                rng.standard_normal(out=rows[:steps])
        return out
    drawn = {}
    for n, rs in rngs.items():
        draws = [rng.standard_normal((steps, dims[n])) for rng in rs[trials]]
        drawn[n] = np.stack(draws, axis=1) if draws else np.zeros((steps, 0, dims[n]))
    return drawn


def noise_draw(system: System) -> driver.NoiseDraw:
    """The noise of ``system``'s trials, chunk after chunk: each sensor's streams (:func:`sensor_rngs`) drawn by
    :func:`_draw_noise`."""
    dims = {s.name: s.dim for s in system.params.sensors}
    rngs = sensor_rngs(system.seeds, list(dims))

    def noise(S: int, trials: slice = slice(None), out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        return _draw_noise(rngs, dims, S, trials, out)

    return noise


def _slice_noise(noise: dict[str, np.ndarray], sl: slice) -> dict[str, np.ndarray]:
    return {n: v[:, sl] for n, v in noise.items()}


def run(
    scenario: Scenario,
    sinks: Sequence[Sink] = (),
    progress: Callable[[int], None] | None = None,
    chunk_steps: int = CHUNK_STEPS,
    force_covariance_failure: dict[int, int] | None = None,
    block_trials: int = 512,
    backend: str = "numpy",
    workers: int | None = None,
    truth: np.ndarray | None = None,
) -> RunResult:
    """Simulate ``scenario``; stream chunks of records to ``sinks``; return the run's result.

    ``backend`` 'numpy' (the reference) or 'jax' (robustrack.sim.backend_jax): the
    same step function, the same noise. On numpy, trials are processed in
    blocks of ``block_trials``, split over ``workers`` processes of a
    :func:`robustrack.sim.executor.process_pool` (default: one per core for runs
    large enough to repay their start-up, else 1: this process;
    docs/performance.md); the results do not depend on either.
    ``progress(records_done)`` is called after every chunk. The run stops
    early, after the chunk in which the last trial failed
    (``RunResult.records_run``). ``force_covariance_failure`` {trial: step}
    corrupts that trial's covariance at that step (fault injection for
    tests). ``truth`` (T, n_model) is :func:`sample_truth` of the scenario when the
    caller already drew it. Interruptible: :func:`robustrack.core.interrupt.checkpoint`
    every step.
    """
    return run_batch(
        [scenario],
        sinks,
        progress,
        chunk_steps,
        force_covariance_failure,
        block_trials,
        backend,
        workers,
        None if truth is None else [truth],
    )


def run_batch(
    members: Sequence[Scenario],
    sinks: Sequence[Sink] = (),
    progress: Callable[[int], None] | None = None,
    chunk_steps: int = CHUNK_STEPS,
    force_covariance_failure: dict[int, int] | None = None,
    block_trials: int = 512,
    backend: str = "numpy",
    workers: int | None = None,
    truths: Sequence[np.ndarray] | None = None,
) -> RunResult:
    """Simulate the trials of several scenarios with one :func:`robustrack.sim.system.batch_key` as one batch
    (see :func:`run`).

    Trial ``j`` of member ``m`` is trial ``offset_m + j`` of the batch and
    equals trial ``j`` of ``run(members[m])``: the same seed, truth, prior,
    noise and sensor rates. ``truths`` are the members' true parameters
    when the caller drew them; ``force_covariance_failure`` indexes the batch.
    """
    return run_system(
        compose(members, truths),
        sinks,
        progress,
        chunk_steps,
        force_covariance_failure,
        block_trials,
        backend,
        workers,
    )


def run_system(
    system: System,
    sinks: Sequence[Sink] = (),
    progress: Callable[[int], None] | None = None,
    chunk_steps: int = CHUNK_STEPS,
    force_covariance_failure: dict[int, int] | None = None,
    block_trials: int = 512,
    backend: str = "numpy",
    workers: int | None = None,
) -> RunResult:
    """Simulate the composed ``system`` (:func:`robustrack.sim.system.compose`); see :func:`run`."""
    params, trial, n_steps = system.params, system.trial, system.n_steps
    corrupt_at: dict[int, np.ndarray] = {}
    for index, at in (force_covariance_failure or {}).items():
        corrupt_at.setdefault(at, np.zeros(trial.trials, dtype=bool))[index] = True
    noise = noise_draw(system)

    if backend == "jax":
        return _run_jax(params, n_steps, trial, noise, sinks, progress, chunk_steps, corrupt_at)
    if backend != "numpy":
        raise ValueError(f"unknown backend {backend!r}: use numpy or jax")
    return _run_numpy(params, n_steps, trial, noise, sinks, progress, chunk_steps, corrupt_at, block_trials, workers)


def _run_jax(
    params: closed_loop.LoopParams,
    n_steps: int,
    trial: closed_loop.TrialParams,
    noise: driver.NoiseDraw,
    sinks: Sequence[Sink],
    progress: Callable[[int], None] | None,
    chunk_steps: int,
    corrupt_at: dict[int, np.ndarray],
) -> RunResult:
    """The batch on JAX (robustrack.sim.backend_jax)."""
    from robustrack.sim.backend_jax import run_jax

    n_records, t_start = n_steps + 1, time.perf_counter()
    failure, failure_step, extras = run_jax(params, n_steps, trial, noise, sinks, progress, chunk_steps, corrupt_at)
    return RunResult(
        n_records,
        trial.trials,
        trial.truth,
        failure,
        failure_step,
        time.perf_counter() - t_start,
        {"backend": "jax", **extras},
        records_run=extras.pop("records_run", n_records),
    )


def _run_numpy(
    params: closed_loop.LoopParams,
    n_steps: int,
    trial: closed_loop.TrialParams,
    noise: driver.NoiseDraw,
    sinks: Sequence[Sink],
    progress: Callable[[int], None] | None,
    chunk_steps: int,
    corrupt_at: dict[int, np.ndarray],
    block_trials: int,
    workers: int | None,
) -> RunResult:
    """The batch on numpy: contiguous slices of the trials on ``workers`` processes (None: :func:`auto_workers`)."""
    T, N, n_records, t_start = trial.trials, n_steps, n_steps + 1, time.perf_counter()
    workers = auto_workers(T, n_records) if workers is None else max(1, min(workers, T))
    # Contiguous slices of trials, one per worker (one in all when in-process).
    bounds = np.linspace(0, T, workers + 1).round().astype(int)
    slices = [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds)]
    groups = [
        _Trials(params, N, trial.select(sl), {k: v[sl] for k, v in corrupt_at.items()}, block_trials) for sl in slices
    ]
    with contextlib.ExitStack() as stack:
        pool = stack.enter_context(executor.process_pool(workers)) if workers > 1 else None
        chunks = _Chunks(groups, slices, pool, noise)
        # Shorter chunks for many trials: a chunk's records stay bounded (config.scenario.CHUNK_TRIAL_STEPS).
        steps = chunk_steps_for(T, chunk_steps)
        records_run = driver.drive(chunks, n_records, steps, params.dt, sinks, progress)
    failure, failure_step = chunks.finish()
    return RunResult(
        n_records=n_records,
        trials=T,
        true_params=trial.truth,
        failure=failure,
        failure_step=failure_step,
        wall_time_s=time.perf_counter() - t_start,
        extras={
            "backend": "numpy",
            "compile_s": 0.0,
            "device": f"cpu x {workers} process{'es' * (workers > 1)}",
            "primitives": primitives.forms()["numpy"],
        },
        records_run=records_run,
    )


#: Parallel numpy runs: at least this many trials per worker and trial-steps in all
#: (a worker process costs about 0.5 s to start; below this, one process is faster).
MIN_TRIALS_PER_WORKER = 64
MIN_PARALLEL_TRIAL_STEPS = 200_000


def auto_workers(trials: int, n_records: int) -> int:
    """Worker processes for a numpy run of ``trials`` x ``n_records``: one per core when that repays start-up."""
    if trials * n_records < MIN_PARALLEL_TRIAL_STEPS:
        return 1
    return max(1, min(os.cpu_count() or 1, trials // MIN_TRIALS_PER_WORKER))


def _advance(
    params: closed_loop.LoopParams,
    N: int,
    trial: closed_loop.TrialParams,
    carry: dict[str, np.ndarray],
    corrupt_at: dict[int, np.ndarray],
    c0: int,
    noise: dict[str, np.ndarray],
    steps: int,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Run one block of trials over records c0 .. c0 + steps - 1 (each sensor's noise (steps, T, dim));
    return (carry, records)."""
    no_corrupt = np.zeros(trial.trials, dtype=bool)
    buf: dict[str, list[np.ndarray]] = {}
    for j in range(steps):
        interrupt.checkpoint()
        k = c0 + j
        inp = {
            "k": k,
            **{closed_loop.noise_key(n): v[j] for n, v in noise.items()},
            **closed_loop.schedule(k, N),
            **({"corrupt": corrupt_at.get(k, no_corrupt)} if corrupt_at else {}),
        }
        carry, rec = closed_loop.step(params, trial, carry, inp)
        for name, value in rec.items():
            buf.setdefault(name, []).append(value)
    return carry, {name: np.stack(vals) for name, vals in buf.items()}


def advance_blocks(
    params: closed_loop.LoopParams,
    N: int,
    trial: closed_loop.TrialParams,
    carries: list[dict[str, np.ndarray]],
    corrupt_at: dict[int, np.ndarray],
    blocks: list[slice],
    c0: int,
    noise: dict[str, np.ndarray],
    steps: int,
) -> tuple[list[dict[str, np.ndarray]], dict[str, np.ndarray]]:
    """One chunk of a slice of trials, block by block: the task a worker process runs (pure: carries in and out)."""
    parts, new = [], []
    for blk, carry in zip(blocks, carries, strict=True):
        corrupt = {k: v[blk] for k, v in corrupt_at.items()}
        carry, rec = _advance(params, N, trial.select(blk), carry, corrupt, c0, _slice_noise(noise, blk), steps)
        new.append(carry)
        parts.append(rec)
    return new, _join(parts)


def _join(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Records of consecutive trial blocks as one chunk (the shared ones taken once)."""
    if len(parts) == 1:
        return parts[0]
    return {
        name: parts[0][name] if name in closed_loop.SHARED_RECORDS else np.concatenate([p[name] for p in parts], axis=1)
        for name in parts[0]
    }


class _Trials:
    """A slice of trials in blocks of ``block_trials``: their carries, advanced here or by an executor's worker."""

    def __init__(
        self,
        params: closed_loop.LoopParams,
        N: int,
        trial: closed_loop.TrialParams,
        corrupt_at: dict[int, np.ndarray],
        block_trials: int,
    ) -> None:
        T = trial.trials
        self.args = (params, N, trial)
        self.blocks = [slice(b, min(b + block_trials, T)) for b in range(0, T, block_trials)]
        self.corrupt_at = corrupt_at
        self.carries = [closed_loop.init_carry(params, trial.select(b)) for b in self.blocks]

    def submit(self, pool: Executor | None, c0: int, noise: dict[str, np.ndarray], steps: int) -> Any:
        """Start the chunk of ``steps`` records from c0 (noise (steps, T_slice, dim) per sensor): on ``pool``,
        or now in this process."""
        args = (*self.args, self.carries, self.corrupt_at, self.blocks, c0, noise, steps)
        if pool is None:
            return advance_blocks(*args)
        return executor.submit(pool, advance_blocks, *args)

    def collect(self, pending: Any) -> dict[str, np.ndarray]:
        """The chunk's records; keeps the carries for the next chunk."""
        if isinstance(pending, Future):
            try:
                pending = executor.result(pending)
            except BrokenProcessPool:
                raise RuntimeError(
                    "a simulation worker process died (killed from outside, or out of memory); no log was written"
                ) from None
        self.carries, records = pending
        return records

    def all_failed(self) -> bool:
        return all(bool(np.all(c["failure"] != 0)) for c in self.carries)

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.concatenate([c["failure"] for c in self.carries]),
            np.concatenate([c["failure_step"] for c in self.carries]),
        )


class _Chunks:
    """The numpy backend of :func:`robustrack.sim.driver.drive`: slices of trials (one per worker) advanced chunk by
    chunk, each with its slice of every chunk's noise."""

    #: A chunk is launched with the carries after the one before it, which the workers hand back when waited for.
    ahead = 1

    def __init__(
        self,
        groups: list[_Trials],
        slices: list[slice],
        pool: Executor | None,
        draw_noise: driver.NoiseDraw,
    ) -> None:
        self.groups, self.slices, self.pool, self.draw_noise = groups, slices, pool, draw_noise

    def launch(self, c0: int, steps: int) -> list[Any]:
        # Each slice's noise (steps, T_slice, dim) per sensor, drawn chunk after chunk.
        pairs = zip(self.groups, self.slices, strict=True)
        return [g.submit(self.pool, c0, self.draw_noise(steps, sl), steps) for g, sl in pairs]

    def wait(self, pending: list[Any]) -> list[dict[str, np.ndarray]]:
        return [g.collect(p) for g, p in zip(self.groups, pending, strict=True)]

    def all_failed(self) -> bool:
        return all(g.all_failed() for g in self.groups)

    def records(self, parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        return _join(parts)

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        ends = [g.finish() for g in self.groups]
        return np.concatenate([e[0] for e in ends]), np.concatenate([e[1] for e in ends])
