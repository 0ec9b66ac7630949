"""The reference JAX loop robustrack's JAX backend is measured against: the same maths, the plainest driver.

    python scripts/jax_plain_loop.py --trials 1000 --duration 20         # one timing, printed
    python scripts/jax_plain_loop.py --trials 1000 --duration 20 --json  # for scripts/bench.py

The same step (:func:`robustrack.loop.closed_loop.step`) and the same metrics
(:func:`robustrack.loop.metrics.record_values` and :func:`~robustrack.loop.metrics.fold`),
driven as a plain JAX program would be: every trial in one array stored
trials last (``TrialsLast``), split over the XLA host devices (one per core);
one jitted ``lax.fori_loop`` per chunk of steps with the metrics reduced
inside it; nothing per step leaves the devices (not even the batch's NEES
average, so this loop does not report the in-band fraction); the next
chunk's noise is transferred while the devices compute; no blocks, no
padding to a power of two, no sinks, no failure checks between chunks.

The noise is drawn on the host by the same per-trial generators as
robustrack (``SeedSequence(seed + k)`` per trial and sensor): that is the
price of identical measurements on numpy and JAX, and the reference pays it
too. Its metrics are checked against robustrack's run (``--check``).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import numpy as np

from robustrack.config.scenario import Scenario, load_scenario
from robustrack.core.trials_last import TrialsLast, unwrap
from robustrack.loop import closed_loop, metrics
from robustrack.sim import backend_jax, simulate, system


class PlainLoop:
    """The reference loop of ``sc``'s trials on JAX: :meth:`chunk` runs the next chunk of steps."""

    def __init__(self, sc: Scenario, chunk: int = 250, pad_to: int | None = None) -> None:
        """``pad_to``: trials computed (padding trials copy trial 0; default: a multiple of the devices)."""
        t0 = time.perf_counter()
        self.jax = jax = backend_jax.setup()
        import jax.numpy as jnp
        from jax.sharding import Mesh, NamedSharding
        from jax.sharding import PartitionSpec as Spec

        backend_jax._warm_up(jax)
        self.jnp, self.S = jnp, chunk
        sysm = system.compose([sc])
        p, trial, N = sysm.params, sysm.trial, sysm.n_steps
        # The per-trial generators and the metrics' constants: made before the clock starts.
        self.draw, acc = simulate.noise_draw(sysm), sysm.accumulator()
        # As robustrack's run is timed: from after JAX's start-up and the system's composition (runner's work)
        # to the end, less the compilation; the carries, the trials' transfer and the first noise are counted.
        t_run = time.perf_counter()
        devs = jax.devices()
        T = self.T = trial.trials
        self.N = N
        self.Tp = Tp = pad_to or -(-T // len(devs)) * len(devs)
        mesh = Mesh(np.asarray(devs), ("t",))
        self.shard = lambda a: jax.device_put(a, NamedSharding(mesh, Spec(*([None] * (a.ndim - 1)), "t")))
        rep = lambda a: jax.device_put(np.asarray(a), NamedSharding(mesh, Spec()))  # noqa: E731
        pad = trial.map(lambda a: np.concatenate([a, np.broadcast_to(a[:1], (Tp - T, *a.shape[1:]))]))
        self.carry = {k: self.shard(np.moveaxis(v, 0, -1)) for k, v in closed_loop.init_carry(p, pad).items()}
        self.trial = pad.map(lambda a: self.shard(np.moveaxis(a, 0, -1)), rep)
        n, pose, filt = p.layout.n_state, sysm.pose, p.filter
        init = metrics.initial_state(Tp, n, pose, filt)
        self.m = {k: self.shard(np.moveaxis(v, 0, -1)) for k, v in init.items()}
        consts = (rep(acc.after_start), rep(acc.final_start))
        per_trial = {closed_loop.noise_key(s.name) for s in p.sensors} | {"corrupt"}

        def body(j: Any, state: Any, c0: Any, noise: Any, tr: Any) -> Any:
            c, m = state
            k = c0 + j
            x = {"k": k, "last": k >= N, "corrupt": jnp.zeros(Tp, bool), **{q: v[j] for q, v in noise.items()}}
            x = {q: TrialsLast(v) if q in per_trial else v for q, v in x.items()}
            wrapped = tr.map(TrialsLast)
            new, rec = closed_loop.step(p, wrapped, {q: TrialsLast(v) for q, v in c.items()}, x)
            v = metrics.record_values(rec, wrapped.truth, p.layout, pose, filt)
            m = metrics.fold(m, {q: unwrap(a, Tp, jnp)[None] for q, a in v.items()}, k[None], *consts)
            return {q: unwrap(a, Tp, jnp) for q, a in new.items()}, m

        def chunk_loop(c: Any, m: Any, tr: Any, noise: Any, c0: Any, steps: Any) -> Any:
            return jax.lax.fori_loop(0, steps, lambda j, st: body(j, st, c0, noise, tr), (c, m))

        self.noise = self.noise_at(min(chunk, N + 1))
        t1 = time.perf_counter()
        args = (self.carry, self.m, self.trial, self.noise, jnp.asarray(0), jnp.asarray(chunk))
        self.compiled = jax.jit(chunk_loop).lower(*args).compile()
        self.compile_s, self.startup_s = time.perf_counter() - t1, t_run - t0
        self.c0 = 0

    def noise_at(self, steps: int) -> dict[str, Any]:
        """The next ``steps`` steps' standard normals of every sensor, on the devices (chunk, dim, Tp)."""
        out = {}
        for name, v in self.draw(steps).items():  # (steps, T, dim): the stacked draw
            buf = np.zeros((self.S, v.shape[-1], self.Tp))
            buf[:steps, :, : self.T] = np.moveaxis(v, 1, -1)
            out[closed_loop.noise_key(name)] = self.shard(buf)
        return out

    def chunk(self) -> bool:
        """Launch the next chunk (JAX returns before it is computed); draw and send the one after; False at
        the end of the run."""
        jnp, steps = self.jnp, min(self.S, self.N + 1 - self.c0)
        args = (self.carry, self.m, self.trial, self.noise, jnp.asarray(self.c0), jnp.asarray(steps))
        self.carry, self.m = self.compiled(*args)
        self.c0 += steps
        if self.c0 >= self.N + 1:
            return False
        self.noise = self.noise_at(min(self.S, self.N + 1 - self.c0))  # while the devices run this chunk
        return True

    def state(self) -> dict[str, np.ndarray]:
        """The metrics state (trials first, padding dropped); waits for the devices."""
        return {k: np.moveaxis(np.asarray(v), -1, 0)[: self.T] for k, v in self.m.items()}


def run(sc: Scenario, chunk: int = 250) -> dict[str, Any]:
    """Run ``sc`` by the plain loop; return its timings and its metrics state (trials first)."""
    t0 = time.perf_counter()
    loop = PlainLoop(sc, chunk)
    while loop.chunk():
        pass
    state = loop.state()
    # As robustrack counts its runs: everything but JAX's start-up and the compilation (or cache load).
    wall = time.perf_counter() - t0 - loop.startup_s - loop.compile_s
    return {
        "trials": loop.T,
        "duration_s": sc.simulation.duration_s,
        "startup_s": loop.startup_s,
        "compile_s": loop.compile_s,
        "wall_s": wall,
        "us_per_trial_step": 1e6 * wall / (loop.T * (loop.N + 1)),
        "trials_computed": loop.Tp,  # padded to a multiple of the devices
        "xla_cost": backend_jax.program_cost(loop.compiled),  # per step of all trials: its loop body's
        "state": state,
    }


def check(sc: Scenario, state: dict[str, np.ndarray]) -> float:
    """Largest relative difference of the plain loop's metrics from robustrack's JAX run of ``sc``."""
    sysm = system.compose([sc])
    acc = sysm.accumulator()
    simulate.run_system(sysm, [acc], backend="jax")
    worst = 0.0
    for k, v in acc.state.items():
        ok = np.isfinite(v) & np.isfinite(state[k])
        d = np.abs(v[ok] - state[k][ok]) / np.maximum(1.0, np.abs(v[ok]))
        worst = max(worst, float(d.max()) if d.size else 0.0)
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--duration", type=float, default=20.0, help="simulated time [s]")
    ap.add_argument("--scenario", default=None, help="a scenario file (default: the paper's)")
    ap.add_argument("--check", action="store_true", help="also compare the metrics with robustrack's JAX run")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    base = Scenario() if args.scenario is None else load_scenario(args.scenario)
    sc = base.with_overrides(simulation={"trials": args.trials, "duration_s": args.duration})
    res = run(sc)
    state = res.pop("state")
    if args.check:
        res["max_rel_diff_vs_robustrack"] = check(sc, state)
    if args.json:
        print(json.dumps(res))
        return
    for k, v in res.items():
        print(f"{k:28s} {v:.6g}" if isinstance(v, float) and math.isfinite(v) else f"{k:28s} {v}")


if __name__ == "__main__":
    main()
