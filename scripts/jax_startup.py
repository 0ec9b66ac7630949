"""Where a JAX run's start-up goes, part by part, in a fresh process (run it twice: cold, then warm cache).

    python scripts/jax_startup.py                          # the paper's arm, 20 trials
    python scripts/jax_startup.py configs/three_link.yaml  # the 3-link arm

Prints the seconds spent importing robustrack, setting JAX up (import, XLA
flags, x64, the compilation cache), starting the devices, building the run's
blocks, tracing the chunk program, lowering it, compiling it (or loading it
from the persistent cache: which one is printed), and the first chunk, the
same calls robustrack's JAX driver makes (docs/performance.md).
"""

from __future__ import annotations

import time

T0 = time.perf_counter()

import sys  # noqa: E402

from robustrack.config.scenario import Scenario, load_scenario  # noqa: E402
from robustrack.sim import backend_jax, simulate, system  # noqa: E402


def main() -> None:
    t = {"import robustrack": time.perf_counter() - T0}
    mark = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal mark
        now = time.perf_counter()
        t[name], mark = now - mark, now

    jax = backend_jax.setup()
    import jax.numpy as jnp

    lap("setup (JAX import, flags, cache)")
    backend_jax._warm_up(jax)
    lap("device warm-up")
    base = Scenario() if len(sys.argv) < 2 else load_scenario(sys.argv[1])
    sc = base.with_overrides(simulation={"trials": 20, "duration_s": 20})
    sysm = system.compose([sc])
    noise = simulate.noise_draw(sysm)
    run = backend_jax._JaxRun(jax, sysm.params, sysm.n_steps, sysm.trial, noise, 250, {}, sysm.accumulator(), False)
    args = (*run.chunk_args(0, run._inputs(0, run.S)[0]), jnp.asarray(run.S))
    lap("build the blocks")
    traced = jax.jit(run.run_chunk).trace(*args)
    lap("trace")
    lowered = traced.lower()
    lap("lower")
    before = backend_jax._cache_files()
    compiled = lowered.compile()
    source = "compile" if backend_jax._cache_files() - before else "load from the cache"
    lap(source)
    jax.block_until_ready(compiled(*args))
    lap("first chunk")
    for name, s in t.items():
        print(f"{name:36s} {s:6.2f} s")
    print(f"{'to the first step':36s} {sum(v for k, v in t.items() if k != 'first chunk'):6.2f} s")


if __name__ == "__main__":
    main()
