"""One run of a scenario: simulation, metrics and HDF5 log wired together (no numerics here)."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from robustrack import __version__
from robustrack.config import build
from robustrack.config.scenario import Scenario, ScenarioError, available_memory_bytes
from robustrack.io.log import LogWriter
from robustrack.io.outpath import OutputError, free_bytes
from robustrack.loop import closed_loop
from robustrack.loop.metrics import MetricsAccumulator, summarise, to_arrays
from robustrack.model.layout import StateLayout
from robustrack.sim import backend_costs, simulate, system

__all__ = [
    "MemberResult",
    "choose_backend",
    "decide",
    "execute",
    "fmt_bytes",
    "large_log_warning",
    "log_size_estimate_bytes",
    "metrics_batch",
]

#: auto takes JAX only when numpy would need at least this long [s]: below it the difference is not worth a
#: second implementation's start-up.
AUTO_MIN_NUMPY_S = 5.0


def decide(numpy_s: float, jax_s: float) -> str:
    """'jax' when numpy would take at least :data:`AUTO_MIN_NUMPY_S` and JAX (one-offs included) less; pure."""
    return "jax" if numpy_s >= AUTO_MIN_NUMPY_S and jax_s < numpy_s else "numpy"


def _model_key(params: closed_loop.LoopParams) -> str:
    """The key of the loop's compiled program structure: robustrack.sim.backend_jax's static fields."""
    from robustrack.sim.backend_jax import STATIC_FIELDS

    return backend_costs.model_key(tuple(getattr(params, f) for f in STATIC_FIELDS[closed_loop.LoopParams]))


def choose_backend(
    scenario: Scenario, backend: str, workers: int | None = None, params: closed_loop.LoopParams | None = None
) -> tuple[str, str]:
    """``(backend, why)``: 'auto' resolved to numpy or jax from the run's size and its model's costs on this machine.

    The costs are :data:`robustrack.sim.backend_costs.DEFAULTS` scaled by what earlier runs of the same model measured
    here, and JAX's one-off cost is its compilation unless the persistent cache holds the program
    (:func:`robustrack.sim.backend_costs.predict`, pure; this function reads the record). ``params``: the
    scenario's loop when the caller composed it (:func:`robustrack.sim.system.loop_params`).
    """
    if backend != "auto":
        return backend, "as asked"
    if workers is not None:
        return "numpy", "auto: --workers is a numpy option"
    if importlib.util.find_spec("jax") is None:
        return "numpy", "auto: JAX is not installed (pip install 'robustrack[jax]')"
    from robustrack.sim.backend_jax import cache_dir, host_devices

    sim = scenario.simulation
    steps, T, D = sim.n_steps, sim.trials, host_devices()
    key, label = _model_key(params or system.loop_params(scenario)), scenario.spec().label
    data = backend_costs.read(cache_dir())
    cached = backend_costs.in_cache(data, cache_dir(), backend_costs.program_key(key, T, D))
    mine = backend_costs.measured(data, key)
    costs = backend_costs.DEFAULTS[scenario.spec().form]
    numpy_s, jax_s = backend_costs.predict(steps, T, D, costs, cached, mine)
    once = "loading its program from the compilation cache" if cached else "compiling its program"
    basis = "measured here before" if mine != backend_costs.Measured() else "this project's VM's figures"
    why = (
        f"auto: {steps * T:.3g} trial-steps of {label}, about {numpy_s:.2g} s on numpy, {jax_s:.2g} s on JAX "
        f"{once} ({basis})"
    )
    return decide(numpy_s, jax_s), why


#: A run is recorded for the backend choice only with at least this many steps and seconds of simulation.
RECORD_MIN_STEPS = 500
RECORD_MIN_S = 1.0


def _record_costs(composed: system.System, result: simulate.RunResult) -> None:
    """Add the run's per-step time and JAX's one-offs to the cost record beside JAX's cache
    (robustrack.sim.backend_costs).

    JAX's one-offs from every JAX run that compiled or loaded its program; the time per step only from runs that
    went to the end (one stopped early by failed trials measured a share of another kind) and long enough
    (:data:`RECORD_MIN_STEPS`, :data:`RECORD_MIN_S`) for it not to be their set-up's. The caller records only
    runs with numpy's own choice of workers, as auto's estimate assumes.
    """
    ex = result.extras
    if importlib.util.find_spec("jax") is None:
        return
    from robustrack.sim.backend_jax import cache_dir, host_devices

    steps = result.records_run - 1
    run_s = result.wall_time_s - ex.get("compile_s", 0.0)
    long_enough = not result.stopped_early and steps >= RECORD_MIN_STEPS and run_s >= RECORD_MIN_S
    backend = ex.get("backend", "numpy")
    trials = composed.trials
    once = None
    if not long_enough and not (backend == "jax" and ex.get("program_source") in ("compiled", "cache")):
        return
    key = _model_key(composed.params)
    if backend == "jax" and ex.get("program_source") in ("compiled", "cache"):
        once = {
            # A later JAX run of the same process had no import to pay: not a figure for a new process.
            "startup_s": ex["startup_s"] if ex.get("first_setup", True) else None,
            "compile_s": ex["program_s"],
            "cold": ex["program_source"] == "compiled",
            "cache_file": ex.get("program_cache_file"),
            "program": backend_costs.program_key(key, trials, host_devices()),
        }
    backend_costs.record(cache_dir(), key, backend, trials, run_s / steps if long_enough else None, once)


def log_size_estimate_bytes(scenario: Scenario) -> int:
    """Uncompressed size [bytes] of the run's HDF5 log (compression then takes it to 40-80 %)."""
    sim = scenario.simulation
    n = build.layout(scenario).n_state
    per_trial = 10 + (2 * n + 8 + (n * n if sim.log_full_covariance else 0)) * (scenario.mode == "filter")
    logged = (sim.n_steps + sim.log_every) // sim.log_every
    item = 4 if sim.log_float32 else 8
    return logged * (sim.trials * per_trial + 6) * item + logged * 8


#: A log is refused before the run only when even this compression ratio would not let it fit.
BEST_COMPRESSION = 0.25
#: Written size over :func:`log_size_estimate_bytes` as measured: 0.75 for the paper's both-sensor case
#: (1000 trials x 100 s at stride 1: 2.15 GB of 2.88), 0.87 for the 3-link arm (20 trials: 64.5 of 74.2 MB).
TYPICAL_COMPRESSION = 0.8
#: A run whose log would be larger than this [bytes] says so, with the options that shrink it, before it starts.
LARGE_LOG_BYTES = 1e9


def fmt_bytes(n: float) -> str:
    """A size for people: '2.3 GB', '210 MB', '35 kB' (powers of 1000, as disks are sold)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.2g} {unit}" if n < 10 * scale else f"{n / scale:.0f} {unit}"
    return f"{n:.0f} B"


def _stride_under(scenario: Scenario, limit: float) -> int:
    """The smallest stride of 1, 2, 5 x 10^k that takes the log below ``limit`` [bytes] (at least twice the current)."""
    sim = scenario.simulation
    for k in range(12):
        for m in (1, 2, 5):
            stride = m * 10**k
            if stride <= sim.log_every or stride > max(sim.n_steps, 1):
                continue
            smaller = scenario.with_overrides(simulation={"log_every": stride})
            if log_size_estimate_bytes(smaller) * TYPICAL_COMPRESSION <= limit:
                return stride
    return max(sim.n_steps, 1)


def large_log_warning(scenario: Scenario, out: Path | None, limit: float | None = None) -> str | None:
    """One line when the run's log would exceed ``limit`` [bytes] (:data:`LARGE_LOG_BYTES`): its predicted size and
    what shrinks it, else None.

    A warning, not a refusal: the run asked for this log (the disk check refuses one that cannot fit), and
    the line comes before any simulation, so Ctrl-C then costs nothing.
    """
    if out is None:
        return None
    sim = scenario.simulation
    limit = LARGE_LOG_BYTES if limit is None else limit
    size = log_size_estimate_bytes(scenario) * TYPICAL_COMPRESSION
    if size <= limit:
        return None
    stride = _stride_under(scenario, limit)
    smaller = log_size_estimate_bytes(scenario.with_overrides(simulation={"log_every": stride})) * TYPICAL_COMPRESSION
    ways = [f"--log-every {stride} makes it about {fmt_bytes(smaller)}", "--no-log writes none"]
    if not sim.log_float32:
        ways.append("simulation.log_float32: true halves it")
    if sim.log_full_covariance and scenario.mode == "filter":
        ways.append("simulation.log_full_covariance: false drops the covariances")
    return (
        f"warning: the log {out} will take about {fmt_bytes(size)} ({sim.trials} trials x "
        f"{(sim.n_steps + sim.log_every) // sim.log_every} records at stride {sim.log_every}); " + ", ".join(ways)
    )


def unreachable_note(scenario: Scenario) -> str | None:
    """One line when some trials' truths, drawn from the prior (``simulation.truth: sampled``, no uncertainty
    box, which is checked against the path when loaded), are arms that cannot follow the path; else None."""
    if scenario.simulation.truth != "sampled" or scenario.uncertainty is not None:
        return None
    truth = system.sample_truth(scenario)
    bad, r_min, r_max = scenario.unreachable(truth)
    if not bad.any():
        return None
    i, names = int(np.argmax(bad)), scenario.spec().names
    L1, L2 = truth[i, names.index("L1")], truth[i, names.index("L2")]
    where = "its wrist" if scenario.n_joints == 3 else "the path"
    return (
        f"note: {int(bad.sum())} of {len(bad)} trials draw arms that cannot follow the path (trial {i}: |L1 - L2| = "
        f"{abs(L1 - L2):.3g} m, L1 + L2 = {L1 + L2:.3g} m; {where} {r_min[i]:.3g} to {r_max[i]:.3g} m from the base); "
        "they fail where it leaves their reach. A narrower prior on the lengths, or an uncertainty: box (checked "
        "against the path), avoids them"
    )


def _check_disk(scenario: Scenario, out: Path) -> None:
    need = log_size_estimate_bytes(scenario)
    free = free_bytes(out.parent if out.parent != Path("") else Path("."))
    if need * BEST_COMPRESSION > free:
        raise OutputError(
            f"{out}: the log of this run would take about {need * 0.6 / 1e6:.4g} MB ({need / 1e6:.4g} MB "
            f"uncompressed) and its filesystem has {free / 1e6:.4g} MB free; shrink it with --log-every N, "
            "simulation.log_float32: true, or --no-log"
        )


def _check_memory(scenario: Scenario, backend: str, workers: int | None, source: str, log: bool = True) -> None:
    """The scenario's own check (numpy, one process) made for the backend, the worker processes chosen and
    whether a log is written."""
    sim = scenario.simulation
    n = workers if workers is not None else simulate.auto_workers(sim.trials, sim.n_steps + 1)
    need = scenario.memory_estimate_bytes(backend, n if backend == "numpy" else 1, log)
    have = available_memory_bytes()
    if have is not None and need > have:
        raise ScenarioError(
            source,
            [
                (
                    "simulation.trials",
                    f"{sim.trials} trials on {backend}{f' with {n} worker processes' * (n > 1)} need about "
                    f"{need / 2**30:.3g} GiB of memory, more than the {have / 2**30:.3g} GiB available; run fewer "
                    "trials at once (robustrack sweep splits a study into bounded tasks)",
                )
            ],
        )


def execute(
    scenario: Scenario,
    out: Path | None,
    progress: Callable[[int], None] | None = None,
    scenario_source: str = "<default>",
    backend: str = "numpy",
    **run_options: Any,
) -> dict[str, Any]:
    """Run ``scenario``, write its log to ``out`` (None: no log) and return the metrics report.

    The report holds ``per_trial`` metrics, their ``summary`` over trials,
    ``run``-level figures (NEES band, wall time, us per trial-step, the
    backend and why it was chosen) and the ``status`` of each trial. The
    output path is checked and locked before any simulation
    (:class:`~robustrack.io.outpath.OutputError`); ``backend`` 'auto' picks
    numpy or JAX (:func:`choose_backend`). Every number is finite or None,
    so the report is strict JSON.
    """
    composed = system.compose([scenario])  # the one build of the run's system
    backend, why = choose_backend(scenario, backend, run_options.get("workers"), composed.params)
    _check_memory(scenario, backend, run_options.get("workers"), scenario_source, out is not None)
    layout = composed.layout
    acc = composed.accumulator()
    writer = None
    if out is not None:
        _check_disk(scenario, Path(out))
        writer = log_writer(scenario, Path(out), layout, scenario_source, backend)

    sinks: list[simulate.Sink] = [acc]
    with contextlib.ExitStack() as stack:
        if writer is not None:
            # Claims and locks the path; leaving the block without finish() removes the partial file.
            sinks.append(stack.enter_context(writer))
        result = simulate.run_system(composed, sinks, progress=progress, backend=backend, **run_options)
        if "workers" not in run_options:  # numpy's own choice of processes, as auto's estimate assumes
            _record_costs(composed, result)
        report = _report(scenario, scenario_source, out, acc, result, why)
        if writer is not None:
            writer.finish(
                true_params=result.true_params,
                failure=result.failure,
                failure_step=result.failure_step,
                status=report["status"],
                metrics={k: v for k, v in report.items() if k != "status"},
            )
        report.pop("status")
        return report


def log_writer(scenario: Scenario, out: Path, layout: StateLayout, source: str, backend: str) -> LogWriter:
    """The HDF5 log writer of a run of ``scenario`` (docs/hdf5.md) at ``out``, with the attributes that make the
    log stand alone (``source``: where the scenario came from; ``backend``: what ran it)."""
    sim = scenario.simulation
    return LogWriter(
        out,
        n_records=sim.n_steps + 1,
        trials=sim.trials,
        dt=sim.dt_s,
        log_every=sim.log_every,
        float32=sim.log_float32,
        attrs={
            "scenario_yaml": scenario.to_yaml(),
            "state_names": json.dumps(layout.names),
            "model_params": json.dumps(layout.model_params),
            "scenario_source": source,
            "robustrack_version": __version__,
            "seed": sim.seed,
            "trials": sim.trials,
            "mode": scenario.mode,
            "backend": backend,
        },
    )


def _report(
    scenario: Scenario,
    source: str,
    out: Path | None,
    acc: MetricsAccumulator,
    result: simulate.RunResult,
    why: str,
) -> dict[str, Any]:
    sim = scenario.simulation
    status = result.status(sim.dt_s)
    per_trial = acc.per_trial(status, result.records_run)
    steps = (result.records_run - 1) * sim.trials
    run_level = {
        **acc.run_level(),
        "trials": sim.trials,
        "trials_failed": int(np.sum(result.failure != simulate.Failure.OK)),
        "stopped_early_at_s": (result.records_run - 1) * sim.dt_s if result.stopped_early else None,
        "wall_time_s": result.wall_time_s,
        # Excluding JAX's one-off compilation, which is reported beside it.
        "us_per_trial_step": 1e6 * (result.wall_time_s - result.extras.get("compile_s", 0.0)) / max(steps, 1),
        "backend": result.extras.get("backend", "numpy"),
        "backend_reason": why,
        "device": result.extras.get("device", "cpu") + f" ({platform.machine()})",
        "compile_s": result.extras.get("compile_s", 0.0),
        # Its parts: JAX's start-up, and the program compiled, loaded from the persistent cache, or reused in-process.
        "jax_startup_s": result.extras.get("startup_s"),
        "jax_program_s": result.extras.get("program_s"),
        "jax_program": result.extras.get("program_source"),
        # XLA flags the JAX backend wanted but did not set (unknown to the installed jaxlib, or XLA already up).
        "xla_flags_skipped": result.extras.get("xla_flags_skipped", []),
        # The form each primitive took (robustrack.core.primitives.PLATFORM_FORMS, ROBUSTRACK_PRIMITIVES).
        "primitives": result.extras.get("primitives", {}),
    }
    return {
        "scenario": source,
        "mode": scenario.mode,
        "log": str(out) if out is not None else None,
        "summary": summarise(per_trial),
        "run": run_level,
        "per_trial": per_trial,
        "status": status,
    }


@dataclasses.dataclass
class MemberResult:
    """Per-trial results of one member of a batch: metric arrays (T,), failures, true parameters."""

    metrics: dict[str, np.ndarray]
    failure: np.ndarray  # (T,) int8 codes, 0 ok
    failure_time_s: np.ndarray  # (T,) time of the failure [s], NaN if none
    true_params: np.ndarray  # (T, n_model)


def metrics_batch(
    members: list[Scenario], backend: str = "numpy", sinks: tuple[simulate.Sink, ...] = ()
) -> tuple[list[MemberResult], float, float]:
    """Run scenarios that share a :func:`robustrack.sim.system.batch_key` as one batch, in this process, no log.

    Returns each member's per-trial results (trial ``j`` of member ``m`` equals trial ``j`` of running ``m``
    alone), the wall time and JAX's start-up and compilation time within it [s]. The task a sweep's
    worker runs (robustrack.studies.sweep).
    """
    composed = system.compose(members)
    sim = members[0].simulation
    acc = composed.accumulator()
    t0 = time.perf_counter()
    result = simulate.run_system(composed, [acc, *sinks], backend=backend, workers=1)
    wall = time.perf_counter() - t0
    arrays = to_arrays(acc.per_trial(result.status(sim.dt_s), result.records_run))
    failure_time = np.where(result.failure_step >= 0, result.failure_step * sim.dt_s, np.nan)
    out, a = [], 0
    for m in members:
        b = a + m.simulation.trials
        out.append(
            MemberResult(
                metrics={k: v[a:b] for k, v in arrays.items()},
                failure=np.asarray(result.failure[a:b], dtype=np.int8),
                failure_time_s=failure_time[a:b],
                true_params=result.true_params[a:b],
            )
        )
        a = b
    return out, wall, float(result.extras.get("compile_s", 0.0))
