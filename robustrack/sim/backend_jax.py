"""JAX driver for the same closed-loop step: ``jit``, a compiled loop over time, trials sharded over devices.

The maths is :func:`robustrack.loop.closed_loop.step`, unchanged. This driver:

* hands it the trials stored last (``robustrack.core.trials_last.TrialsLast``),
  so every XLA loop runs contiguously across trials; ``vmap`` does not give
  that layout (its batching rules move the trial axis to the front), and
  the primitives take the forms of the platform (on the CPU the elementwise
  ones: ``robustrack.core.primitives.PLATFORM_FORMS``);
* runs it in a ``lax.while_loop`` over a chunk of steps inside one ``jit``
  (the step count is traced: one compiled program for every chunk and every
  run length); :func:`robustrack.sim.driver.drive` keeps two chunks in
  flight, so the devices run chunk n + 1 while the host reads chunk n's
  failures, draws chunk n + 2's noise and writes the log;
* splits the trials over every device: on a CPU, over one XLA host device per
  core (``--xla_force_host_platform_device_count``, set before JAX starts);
  on a GPU, over the GPUs, with no code change;
* uses float64 and the persistent compilation cache (a repeated run does not
  recompile; ``ROBUSTRACK_JAX_CACHE`` overrides its folder).

Noise is drawn on the host by the same per-trial generators as the numpy
driver, so both backends see identical measurements.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robustrack.config.scenario import jax_chunk_steps
from robustrack.core import primitives
from robustrack.core.trials_last import TrialsLast, unwrap
from robustrack.estimation import ukf
from robustrack.loop import closed_loop, metrics
from robustrack.model import reference
from robustrack.sim import backend_costs, driver

__all__ = ["device_description", "run_jax", "setup"]

BLOCK_PER_DEVICE = backend_costs.BLOCK_PER_DEVICE
log = logging.getLogger(__name__)


#: The XLA flags :func:`setup` adds to ``XLA_FLAGS`` (name: value, computed when it runs), each only where the
#: installed jaxlib knows it (:mod:`robustrack.sim.xla_flags`; an unknown flag makes XLA abort the process) and
#: only when ``XLA_FLAGS`` does not set it already.
XLA_FLAG_VALUES: dict[str, Callable[[], str]] = {
    # One host device per core (or ROBUSTRACK_JAX_HOST_DEVICES): splitting the trials over them uses every
    # core (XLA's own threading does not help this loop).
    "xla_force_host_platform_device_count": lambda: str(host_devices()),
    # YNNPACK's reduce fusions run the step's small sums (covariances, matrix products) about 3x slower than
    # XLA's own loops (docs/performance.md).
    "xla_cpu_experimental_ynn_fusion_type": lambda: "-reduce",
}

#: What the first :func:`setup` of this process did with :data:`XLA_FLAG_VALUES`: flags set, flags skipped
#: (each with the reason); a run reports the skipped ones (``run.xla_flags_skipped`` of ``run --json``).
FLAG_REPORT: dict[str, list[str]] = {"set": [], "skipped": []}
_configured = False


def host_devices() -> int:
    """XLA CPU devices to create: ``ROBUSTRACK_JAX_HOST_DEVICES`` if set (a sweep's workers share the cores), else
    one per core."""
    value = os.environ.get("ROBUSTRACK_JAX_HOST_DEVICES", "")
    if value.strip().isdigit() and int(value) >= 1:
        return int(value)
    return os.cpu_count() or 1


def cache_dir() -> Path:
    """The persistent compilation cache's folder (``ROBUSTRACK_JAX_CACHE`` overrides it)."""
    return Path(os.environ.get("ROBUSTRACK_JAX_CACHE", str(Path.home() / ".cache" / "robustrack" / "jax")))


def _cache_files() -> set[str]:
    """The chunk programs in the persistent compilation cache (JAX names each file after the jitted function)."""
    try:
        return {n for n in os.listdir(cache_dir()) if n.startswith("jit_run_chunk")}
    except OSError:
        return set()


def _backend_started() -> bool:
    """Whether JAX has created its backends (XLA has then read XLA_FLAGS: changing it does nothing)."""
    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge  # importing jax (cvxpy does) does not start XLA; jax.devices() does

    return bool(xla_bridge.backends_are_initialized())


def _set_flags() -> None:
    """Add :data:`XLA_FLAG_VALUES` to ``XLA_FLAGS``, each where jaxlib knows it; record what was done."""
    from robustrack.sim import xla_flags

    flags = os.environ.get("XLA_FLAGS", "")
    wanted = {name: value() for name, value in XLA_FLAG_VALUES.items() if name not in flags}
    if not wanted:
        return
    if _backend_started():
        FLAG_REPORT["skipped"] += [f"{n} (JAX's backend had already started)" for n in wanted]
        return
    for name, ok in xla_flags.known(wanted, cache_dir() / "robustrack_xla_flags.json").items():
        if ok:
            flags += f" --{name}={wanted[name]}"
            FLAG_REPORT["set"].append(f"{name}={wanted[name]}")
        else:
            FLAG_REPORT["skipped"].append(f"{name} (unknown to the installed jaxlib)")
    for line in FLAG_REPORT["skipped"]:
        log.debug("XLA flag not set: %s", line)
    os.environ["XLA_FLAGS"] = flags.strip()


def setup() -> Any:
    """Import and configure JAX (XLA flags, x64, compilation cache); return the module.

    The only place robustrack changes process-wide JAX state: importing any
    robustrack module leaves it alone (tests/test_backend_policy.py). The
    first call sets the XLA flags (before XLA starts), later calls only
    return the module.
    """
    global _configured
    if _configured:
        return sys.modules["jax"]
    if importlib.util.find_spec("jax") is None:
        raise RuntimeError("the JAX backend needs JAX: pip install 'robustrack[jax]'")
    _set_flags()
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", str(cache_dir()))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if hasattr(jax.config, "jax_persistent_cache_enable_xla_caches"):
        # By default JAX points XLA's GPU autotuning cache into the cache folder and so hashes the folder's path
        # into every program's key: a cache copied or moved (CI, a cluster's node) then never hit. No CPU use.
        jax.config.update("jax_persistent_cache_enable_xla_caches", "none")
    _register_parameters(jax)
    _configured = True
    return jax


#: LoopParams fields that shape the program (branches, loop counts); every other field is a number or
#: an array passed in at run time, so scenarios that differ only in numbers share one compilation.
STATIC_FIELDS = {
    closed_loop.LoopParams: (
        "substeps",
        "filter",
        "kind",
        "controller_kind",
        "layout",
        "arm",
        "sensors",
        "reuse_sigma",
        "full_cov",
    ),
    closed_loop.TrialParams: (),
    reference.PathParams: (),
    ukf.UKFWeights: ("n", "wc0_negative"),
}
_registered = False


def _register_parameters(jax: Any) -> None:
    """Make the parameter dataclasses JAX pytrees (once per process): numbers traced, the rest static."""
    global _registered
    if _registered:
        return
    for cls, static in STATIC_FIELDS.items():
        names = [f.name for f in dataclasses.fields(cls)]
        jax.tree_util.register_dataclass(
            cls, data_fields=[n for n in names if n not in static], meta_fields=list(static)
        )
    _registered = True


#: Compiled chunk programs of this process: a later run of the same structure (a sweep's next point on a
#: worker, a worst-case search's next generation) reuses them instead of compiling or loading from the cache.
_COMPILED: dict[Any, Any] = {}


def program_cost(compiled: Any) -> dict[str, float]:
    """XLA's own count of a compiled program's work: flops, transcendentals and bytes accessed (its while loop's
    body counted once, so a chunk program's figures are per step). Deterministic, unlike a timing."""
    costs = compiled.cost_analysis()
    costs = costs[0] if isinstance(costs, list) else costs  # a list of one per program in older jaxlibs
    return {k: float(costs.get(k, 0.0)) for k in ("flops", "transcendentals", "bytes accessed")}


def compiled_programs() -> list[Any]:
    """The chunk programs this process compiled or loaded, oldest first (for benchmarks: their XLA costs)."""
    return list(_COMPILED.values())


def _avals(jax: Any, args: Any) -> tuple[Any, ...]:
    return tuple((np.shape(a), str(getattr(a, "dtype", type(a).__name__))) for a in jax.tree.leaves(args))


def _warm_up(jax: Any) -> None:
    """Start every device's runtime with a trivial computation.

    The first execution in a process otherwise carries about 0.9 s of XLA
    runtime start-up (measured: docs/performance.md), which is a one-off cost
    like compilation, not a cost of the simulated steps.
    """
    import jax.numpy as jnp

    for dev in jax.devices():
        jax.jit(lambda x: jnp.sin(x) @ x.T)(jax.device_put(np.ones((4, 4)), dev)).block_until_ready()


def device_description() -> str:
    """E.g. 'cpu x 2' or 'gpu x 1 (NVIDIA ...)'."""
    jax = setup()
    devs = jax.devices()
    kind = devs[0].platform
    name = getattr(devs[0], "device_kind", "")
    return f"{kind} x {len(devs)}" + (f" ({name})" if kind != "cpu" and name else "")


def run_jax(
    params: closed_loop.LoopParams,
    n_steps: int,
    trial: closed_loop.TrialParams,
    noise_chunks: driver.NoiseDraw,
    sinks: Sequence[driver.Sink],
    progress: Callable[[int], None] | None,
    chunk_steps: int,
    corrupt_at: dict[int, np.ndarray],
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Run the loop of ``params`` (the system built once from the scenario) for ``n_steps`` steps of its trials
    on JAX; return (failure, failure_step, extras with compile time and device)."""
    t_start = time.perf_counter()
    first_setup = not _configured  # this process's start-up of JAX is in startup_s (later runs: the warm-up only)
    jax = setup()  # the first call imports JAX: a one-off start-up cost
    _warm_up(jax)
    startup_s = time.perf_counter() - t_start
    # The metrics fold on the device, every step; records leave it only for the other sinks (a log).
    acc = next((s for s in sinks if isinstance(s, metrics.MetricsAccumulator)), None)
    others = [s for s in sinks if s is not acc]
    # A log at stride 10: only every 10th record leaves the devices.
    stride = driver.stride(others)
    run = _JaxRun(jax, params, n_steps, trial, noise_chunks, chunk_steps, corrupt_at, acc, bool(others), stride)
    # Two chunks in flight: the devices run chunk n + 1 while the host reads chunk n's failures (driver.Backend).
    chunks = driver.Chunks(run.launch, run.wait, run.all_failed, run.records, run.finish, ahead=2)
    records_run = driver.drive(chunks, run.N + 1, run.S, params.dt, others, progress)
    failure, failure_step = run.finish()
    if acc is not None:
        acc.absorb(run.metrics_state())
    # compile_s: JAX's one-off costs, kept out of the per-step figure: runtime start-up and compilation.
    return (
        failure,
        failure_step,
        {
            "compile_s": startup_s + run.compile_s,
            "startup_s": startup_s,
            "first_setup": first_setup,
            "program_s": run.compile_s,
            "program_source": run.program["source"],
            "program_cache_file": run.program["cache_file"],
            "device": device_description(),
            "records_run": records_run,
            # What left the devices every step: the records a sink other than the metrics wanted (a log).
            "records_to_host": sorted(run.sent),
            "xla_flags_skipped": list(FLAG_REPORT["skipped"]),
            "primitives": primitives.forms()[primitives.platform(run.jnp)],
        },
    )


@dataclasses.dataclass(frozen=True)
class _Chunk:
    """A launched chunk: records ``c0 .. c0 + steps - 1``, each block's (records, NEES sums), and the blocks'
    carries and metrics after it (JAX arrays, computed or not yet)."""

    c0: int
    steps: int
    parts: list[tuple[Any, Any]]
    carries: list[dict[str, Any]]
    metrics: list[Any]


class _JaxRun:
    """One run's trials on the devices: blocks of ``B`` trials (padded to ``Tp``), their carries, and the
    driver's launch / all_failed / records / finish (:class:`robustrack.sim.driver.Chunks`)."""

    def __init__(
        self,
        jax: Any,
        params: closed_loop.LoopParams,
        n_steps: int,
        trial: closed_loop.TrialParams,
        noise_chunks: driver.NoiseDraw,
        chunk_steps: int,
        corrupt_at: dict[int, np.ndarray],
        acc: metrics.MetricsAccumulator | None = None,
        want_records: bool = True,
        stride: int = 1,
    ) -> None:
        """``acc``: the metrics to fold on the device (None: none); ``want_records``: whether any sink needs the
        records on the host (else none is kept); ``stride``: records leave the devices at its multiples only."""
        import jax.numpy as jnp
        from jax.sharding import Mesh

        self.jax, self.jnp, self.noise_chunks, self.corrupt_at = jax, jnp, noise_chunks, corrupt_at
        self.T, self.N, self.params = trial.trials, n_steps, params
        self.devs = jax.devices()
        # Trials run in blocks of at most BLOCK_PER_DEVICE per device (docs/performance.md); blocks also keep
        # one compiled shape for any larger trial count.
        per_device = BLOCK_PER_DEVICE if self.devs[0].platform == "cpu" else 1 << 20  # a GPU takes them all at once
        # Trials per device rounded up to few shapes, none a multiple of 512 (backend_costs.per_device): a new
        # trial count seldom means a new shape, so the persistent cache serves it instead of a compilation.
        self.B = backend_costs.block_size(self.T, len(self.devs), per_device)
        self.n_blocks = -(-self.T // self.B)
        self.Tp = self.n_blocks * self.B
        self.mesh = Mesh(np.asarray(self.devs), ("t",))
        self.acc, self.want_records = acc, want_records
        self.stride = stride
        self._blocks(trial)
        self.per_trial_inputs = ("corrupt", *(closed_loop.noise_key(s.name) for s in self.params.sensors))
        # Few trials: longer chunks (the memory estimate uses the same rule). S does not depend on the run's
        # length (the loop runs only the real steps): no recompilation.
        self.S = jax_chunk_steps(self.Tp, chunk_steps)
        self.compiled: Any = None
        #: The chunk last waited for (:meth:`wait`): its failures and metrics are the run's if it stops there.
        self.last: _Chunk | None = None
        self.sent: set[str] = set()
        self.compile_s = 0.0
        # Where the program came from: compiled (a new file in the persistent cache), the cache, or this process.
        self.program: dict[str, Any] = {"source": "process", "cache_file": None}
        # The primitives' forms are chosen when the step is traced (robustrack.core.primitives.PLATFORM_FORMS).
        self.forms = repr(primitives.forms()[primitives.platform(jnp)])

    def _blocks(self, trial: closed_loop.TrialParams) -> None:
        """The trials in blocks on the devices, and each block's carry."""
        B, T, Tp = self.B, self.T, self.Tp
        # Padding trials copy trial 0 (their noise is zero); they are dropped from every result.
        trial_p = trial.map(lambda a: np.concatenate([a, np.broadcast_to(a[:1], (Tp - T, *a.shape[1:]))]))
        blocks = [trial_p.select(slice(i * B, (i + 1) * B)) for i in range(self.n_blocks)]
        # Everything per trial is stored trials-last (robustrack.core.trials_last): carries (..., B); shared numbers
        # are replicated on every device.
        self.carries = [
            {k: self.shard(np.moveaxis(v, 0, -1)) for k, v in closed_loop.init_carry(self.params, blk).items()}
            for blk in blocks
        ]
        self.trial_blocks = [blk.map(lambda a: self.shard(np.moveaxis(a, 0, -1)), self.replicate) for blk in blocks]
        real = np.arange(Tp) < T
        self.real = [self.shard(real[i * B : (i + 1) * B]) for i in range(self.n_blocks)]
        self.metrics: list[Any] = [{} for _ in blocks]
        self.consts: dict[str, Any] = {}
        if self.acc is not None:
            a, p = self.acc, self.params
            state = metrics.initial_state(B, p.layout.n_state, a.pose, a.filter_mode)
            # Trials last, as every carry: the last record's vectors (n_state, B).
            phys = {k: np.moveaxis(v, 0, -1) for k, v in state.items()}
            self.metrics = [{k: self.shard(v) for k, v in phys.items()} for _ in blocks]
            # Run-time numbers, not constants of the program: a new duration needs no new compilation.
            self.consts = {"after": self.replicate(a.after_start), "final": self.replicate(a.final_start)}

    def shard(self, a: np.ndarray) -> Any:
        """Put ``a`` (..., trials) on the devices, split along its last (trial) axis."""
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as Spec

        return self.jax.device_put(a, NamedSharding(self.mesh, Spec(*([None] * (a.ndim - 1)), "t")))

    def replicate(self, a: np.ndarray) -> Any:
        """Put ``a`` (no trial axis) on every device."""
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as Spec

        return self.jax.device_put(np.asarray(a), NamedSharding(self.mesh, Spec()))

    def step_once(
        self, p: closed_loop.LoopParams, trial_b: Any, c: Any, x: Any, m: Any, consts: Any, real: Any
    ) -> tuple[Any, Any, Any, Any]:
        """One step of a block, its carry, metrics and inputs trials-last; return (carry, metrics, records
        trials-last but the shared ones ({} when no sink wants them), the NEES summed per device)."""
        B, jnp = self.B, self.jnp
        inp = {k: TrialsLast(v) if k in self.per_trial_inputs else v for k, v in x.items()}
        wrapped = trial_b.map(TrialsLast)
        new, rec = closed_loop.step(p, wrapped, {k: TrialsLast(v) for k, v in c.items()}, inp)
        new = {k: unwrap(v, B, jnp) for k, v in new.items()}
        sums: Any = ()
        if self.acc is not None:
            m, sums = self._fold(p, wrapped.truth, rec, m, x["k"], consts, real)
        if not self.want_records:
            rec = {}
        rec = {k: v if k in closed_loop.SHARED_RECORDS else unwrap(v, B, jnp) for k, v in rec.items()}
        return new, m, rec, sums

    def _fold(self, p: Any, truth: Any, rec: Any, m: Any, k: Any, consts: Any, real: Any) -> tuple[Any, Any]:
        """The step's records folded into the block's metrics (:func:`robustrack.loop.metrics.fold`, S = 1), and
        the NEES summed over each device's trials (n_devices,) for the batch's in-band count."""
        B, jnp, acc = self.B, self.jnp, self.acc
        v = metrics.record_values(rec, truth, p.layout, acc.pose, acc.filter_mode)
        v = {name: unwrap(val, B, jnp)[None] for name, val in v.items()}
        m = metrics.fold(m, v, k[None], consts["after"], consts["final"])
        if not acc.filter_mode:
            return m, ()
        # Per device (its own trials): a sum over the whole block would synchronise the devices every step.
        per_dev = (len(self.devs), B // len(self.devs))
        return m, metrics.trial_sums(jnp.reshape(v["nees"][0], per_dev), jnp.reshape(real, per_dev))

    def run_chunk(
        self, p: closed_loop.LoopParams, c: Any, m: Any, trial_b: Any, xs: Any, consts: Any, real: Any, n: Any
    ) -> tuple[Any, Any, Any, Any]:
        """Run the first ``n`` of the chunk's S steps; records fill buffers of length S (jitted by :meth:`launch`).

        ``n`` is traced, so one compiled program serves every chunk (the
        shorter last one included) and any run length: a new duration needs
        no new compilation, and no step is computed only to be thrown away.
        """
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as Spec

        jax, jnp, S = self.jax, self.jnp, self.S
        # The step traced once: eval_shape traces it for the buffers' shapes, and the loop's body calls the same
        # jitted function with the same avals, which reuses that trace (inline: no call left in the program).
        step = jax.jit(self.step_once, inline=True)
        x0 = jax.tree.map(lambda a: a[0], xs)
        _, _, rec_shapes, sum_shapes = jax.eval_shape(step, p, trial_b, c, x0, m, consts, real)

        def buffer(name: str, v: Any, rows: int = S) -> Any:
            buf = jnp.zeros((rows, *v.shape), v.dtype)
            if name in closed_loop.SHARED_RECORDS:
                return buf
            return jax.lax.with_sharding_constraint(buf, NamedSharding(self.mesh, Spec(*([None] * v.ndim), "t")))

        k0 = xs["k"][0]

        def loop(state: tuple[Any, ...]) -> tuple[Any, ...]:
            i, cc, mm, bufs, sums = state
            x = {q: jax.lax.dynamic_index_in_dim(a, i, keepdims=False) for q, a in xs.items() if q != "k"}
            # The record number from the loop's counter: a slice of xs["k"] would be repeated in every kernel
            # that reads it (XLA copies cheap slices into their consumers), splitting fusions.
            x["k"] = k0 + i
            new, mm, rec, s = step(p, trial_b, cc, x, mm, consts, real)
            bufs = self._keep(bufs, rec, x["k"], k0)
            sums = tuple(jax.lax.dynamic_update_index_in_dim(b, v, i, 0) for b, v in zip(sums, s, strict=True))
            return i + 1, new, mm, bufs, sums

        bufs = {k: buffer(k, v, self.rows) for k, v in rec_shapes.items()}
        sums = tuple(buffer("sums", v) for v in sum_shapes)
        _, c, m, bufs, sums = jax.lax.while_loop(lambda st: st[0] < n, loop, (jnp.asarray(0), c, m, bufs, sums))
        return c, m, bufs, sums

    @property
    def rows(self) -> int:
        """Record rows a chunk of S steps keeps: the most multiples of the stride S steps hold (stride 1: S)."""
        return -(-self.S // self.stride)

    def _keep(self, bufs: Any, rec: Any, k: Any, k0: Any) -> Any:
        """``bufs`` with the step's records ``rec`` (record ``k`` of a chunk from record ``k0``) in their row,
        k / stride less the chunk's first multiple of the stride; at a stride, only on its multiples (a branch
        taken at run time: nothing is copied on the other steps)."""
        jax, st = self.jax, self.stride

        def write(b: Any) -> Any:
            row = k // st - (-(-k0 // st))
            return {name: jax.lax.dynamic_update_index_in_dim(b[name], rec[name], row, 0) for name in b}

        return write(bufs) if st == 1 else jax.lax.cond(k % st == 0, write, lambda b: b, bufs)

    def _inputs(self, c0: int, S_real: int) -> list[dict[str, Any]]:
        """Each block's inputs of the chunk from record c0: the schedule, its sensors' noise and corruptions.

        The noise is drawn block by block (each trial has its own generator): the host's transient copies
        are one block's. Every block's device buffers (host memory on a CPU) are built before the chunk is
        launched: S x trials x dim floats per chunk, two chunks in flight.
        """
        k = np.arange(c0, c0 + self.S)
        shared = {
            "k": self.jnp.asarray(k),
            **{name: self.jnp.asarray(v) for name, v in closed_loop.schedule(k, self.N).items()},
        }
        # All transfers first: a transfer queued behind a running block would wait for it.
        return [{**shared, **self._block_inputs(i, c0, S_real)} for i in range(self.n_blocks)]

    def _block_inputs(self, i: int, c0: int, S_real: int) -> dict[str, Any]:
        """Block ``i``'s noise (S, dim, B) per sensor, padding zero, and its corruptions (S, B), on the devices."""
        S, B = self.S, self.B
        real = slice(i * B, min((i + 1) * B, self.T))
        n_real = real.stop - real.start
        out = {}
        # Drawn into (B, S, dim) rows, trial by trial (padding trials and steps zero), then sent trials-last:
        # device_put makes the one transposing copy a stacked draw would have needed besides its own.
        bufs = {s.name: np.zeros((B, S, s.dim)) for s in self.params.sensors}
        self.noise_chunks(S_real, real, out={name: buf[:n_real] for name, buf in bufs.items()})
        for name, buf in bufs.items():
            out[closed_loop.noise_key(name)] = self.shard(np.moveaxis(buf, 0, -1))  # (S, dim, B)
        if self.corrupt_at:  # only a run with injected faults has the input (and its program the branch)
            corrupt = np.zeros((S, B), dtype=bool)
            for j in range(S_real):
                if c0 + j in self.corrupt_at:
                    corrupt[j, :n_real] = self.corrupt_at[c0 + j][real]
            out["corrupt"] = self.shard(corrupt)
        return out

    def _compile(self, args: tuple[Any, ...]) -> Any:
        """The chunk's program for ``args``: from this process's table, else compiled (or the cache's)."""
        jax = self.jax
        # Everything the program depends on: chunk length, block size, which records it returns (none, or
        # those at the stride), the metrics it folds, devices, argument structure.
        acc = self.acc
        key = (
            self.S,
            self.B,
            self.stride,
            self.want_records,
            None if acc is None else (acc.pose, acc.filter_mode),
            tuple(str(d) for d in self.devs),
            jax.tree.structure(args),
            _avals(jax, args),
            self.forms,
        )
        t0 = time.perf_counter()
        compiled = _COMPILED.get(key)
        if compiled is None:
            before = _cache_files()
            compiled = _COMPILED.setdefault(key, jax.jit(self.run_chunk).lower(*args).compile())
            new = sorted(_cache_files() - before)
            self.program.update(source="compiled" if new else "cache", cache_file=new[0] if new else None)
        self.compile_s = time.perf_counter() - t0
        return compiled

    def launch(self, c0: int, S_real: int) -> _Chunk:
        """Start every block's loop over the chunk of ``S_real`` records from c0; JAX returns before they finish
        (its inputs are drawn and sent while the devices run the chunk before)."""
        n_steps = self.jnp.asarray(S_real)
        parts = []
        for i, xs in enumerate(self._inputs(c0, S_real)):
            args = self.chunk_args(i, xs)
            if self.compiled is None:
                self.compiled = self._compile((*args, n_steps))
            self.carries[i], self.metrics[i], recs, sums = self.compiled(*args, n_steps)
            parts.append((recs, sums))
        # The carries and metrics after this chunk (immutable arrays: a later chunk does not change them).
        return _Chunk(c0, S_real, parts, list(self.carries), list(self.metrics))

    def chunk_args(self, i: int, xs: dict[str, Any]) -> tuple[Any, ...]:
        """Block ``i``'s arguments of :meth:`run_chunk` with the chunk's inputs ``xs`` (:meth:`_inputs`), all but
        the step count."""
        return (self.params, self.carries[i], self.metrics[i], self.trial_blocks[i], xs, self.consts, self.real[i])

    def wait(self, pending: _Chunk) -> _Chunk:
        """Nothing to wait for yet (:meth:`all_failed` and :meth:`records` block on what they read)."""
        self.last = pending
        return pending

    def all_failed(self) -> bool:
        """Whether every real trial has failed by the end of the chunk last waited for (waits for its failures)."""
        assert self.last is not None
        failed = np.concatenate([np.asarray(c["failure"]) for c in self.last.carries])[: self.T] != 0
        return bool(np.all(failed))

    def records(self, done: _Chunk) -> dict[str, np.ndarray]:
        """The chunk's records from every block, trials first again, padding dropped."""
        c0, S_real, parts = done.c0, done.steps, done.parts
        if self.acc is not None and self.acc.filter_mode:
            # (S, devices) per block: summed over devices and blocks, the batch's (S,).
            nees_sum, good = (sum(np.asarray(p[1][j])[:S_real].sum(axis=-1) for p in parts) for j in (0, 1))
            self.acc.add_trial_sums(nees_sum, good)
        recs = [p[0] for p in parts]
        self.sent.update(recs[0])
        chunk: dict[str, np.ndarray] = {}
        rows = S_real
        if self.stride > 1:  # the multiples of the stride among records c0 .. c0 + S_real - 1, named
            chunk["k"] = np.arange(-(-c0 // self.stride) * self.stride, c0 + S_real, self.stride)
            rows = len(chunk["k"])
        for name in recs[0]:
            if name in closed_loop.SHARED_RECORDS:
                chunk[name] = np.asarray(recs[0][name])[:rows]
            else:
                arr = np.concatenate([np.asarray(p[name]) for p in recs], axis=-1)[:rows, ..., : self.T]
                chunk[name] = np.moveaxis(arr, -1, 1)
        return chunk

    def metrics_state(self) -> dict[str, np.ndarray]:
        """The metrics folded on the device up to the chunk last waited for, on the host with the trials first,
        padding dropped."""
        assert self.last is not None
        state = {}
        for k in self.last.metrics[0]:
            arr = np.concatenate([np.asarray(m[k]) for m in self.last.metrics], axis=-1)[..., : self.T]
            state[k] = np.moveaxis(arr, -1, 0)
        return state

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        """Each trial's failure code and step (T,) after the chunk last waited for."""
        assert self.last is not None
        carry = {
            k: np.concatenate([np.asarray(c[k]) for c in self.last.carries], axis=-1)
            for k in ("failure", "failure_step")
        }
        return np.asarray(carry["failure"])[: self.T], np.asarray(carry["failure_step"])[: self.T]
