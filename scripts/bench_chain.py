"""The generic n-link model (robustrack.model.chain) against two_link.py's 2-link closed forms: microseconds per call.

    python scripts/bench_chain.py                       # numpy and JAX, 1, 100, 10000 trials
    python scripts/bench_chain.py --trials 1,10 --no-jax --min-time 0.05

Each function is called on a batch of ``trials`` random states of the paper's
arm (per-trial parameters, as the filter's sigma points have); the best of
``--repeats`` timing runs of at least ``--min-time`` seconds (the two sides'
runs interleaved) is printed, for two_link.py and chain.py side by side, and their ratio (above 1: the generic model
is slower). JAX: each function compiled with ``jax.jit`` on its own, batch
first, called on device arrays (dispatch included, as in a host loop).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from robustrack.config.scenario import Scenario
from robustrack.model import chain
from robustrack.model import two_link as arm


def cases(
    q: Any, w: Any, u: Any, abd: Any, lengths: Any
) -> dict[str, tuple[Callable[[], Any], Callable[[], Any], tuple[Any, ...]]]:
    """name -> (two_link.py function, chain.py function, arguments): the same maths, the same inputs."""
    return {
        "mass_matrix": (lambda q, p, L: arm.mass_matrix(q, p), chain.mass_matrix, (q, abd, lengths)),
        "coriolis": (lambda q, w, p, L: arm.coriolis(q, w, p), chain.coriolis, (q, w, abd, lengths)),
        "forward_dynamics": (
            lambda q, w, u, p, L: arm.forward_dynamics(q, w, u, p),
            chain.forward_dynamics,
            (q, w, u, abd, lengths),
        ),
        "forward_kinematics": (arm.forward_kinematics, chain.forward_kinematics, (q, lengths)),
        "jacobian": (arm.jacobian, chain.jacobian, (q, lengths)),
        "jdot_w": (arm.jdot_w, chain.jdot_w, (q, w, lengths)),
    }


def _calls(f: Callable[..., Any], args: tuple[Any, ...], min_time: float, sync: Callable) -> int:
    """Calls per timing run: enough for ``min_time`` seconds."""
    sync(f(*args))
    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            r = f(*args)
        sync(r)
        if time.perf_counter() - t0 >= min_time:
            return n
        n *= 4


def best_us(
    fs: tuple[Callable[..., Any], ...], args: tuple[Any, ...], min_time: float, repeats: int, sync: Callable
) -> list[float]:
    """Best time of one call [us] of each of ``fs``, their runs interleaved (a shared machine's load hits both)."""
    calls = [_calls(f, args, min_time, sync) for f in fs]
    best = [float("inf")] * len(fs)
    for _ in range(repeats):
        for k, (f, n) in enumerate(zip(fs, calls, strict=True)):
            t0 = time.perf_counter()
            for _ in range(n):
                r = f(*args)
            sync(r)
            best[k] = min(best[k], (time.perf_counter() - t0) / n)
    return [b * 1e6 for b in best]


def inputs(trials: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    paper = Scenario().spec().chain()
    abd = np.asarray(paper.base_parameters()) * rng.uniform(0.9, 1.1, (trials, 3))
    q, w, u = (rng.uniform(-3.0, 3.0, (trials, 2)) for _ in range(3))
    return q, w, u, abd, np.array([0.5, 0.5]) * rng.uniform(0.9, 1.1, (trials, 2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", default="1,100,10000", help="comma-separated batch sizes")
    ap.add_argument("--min-time", type=float, default=0.2, help="seconds per timing run")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-jax", action="store_true")
    args = ap.parse_args()
    sizes = [int(s) for s in args.trials.split(",")]

    backends: list[tuple[str, Callable[[np.ndarray], Any], Callable[[Callable], Callable], Callable]] = [
        ("numpy", lambda a: a, lambda f: f, lambda r: None)
    ]
    if not args.no_jax:
        try:
            from robustrack.sim.backend_jax import setup

            jax = setup()  # x64 and the driver's flags
            backends.append(("jax.jit", jax.numpy.asarray, jax.jit, jax.block_until_ready))
        except RuntimeError as e:
            print(f"skipping JAX: {e}")

    print(f"{'backend':8s} {'function':20s} {'trials':>7s} {'two_link us':>11s} {'chain.py us':>12s} {'ratio':>6s}")
    rng = np.random.default_rng(0)
    for name, to_array, compile_, sync in backends:
        for trials in sizes:
            arrays = [to_array(a) for a in inputs(trials, rng)]
            for fname, (f_arm, f_chain, fargs) in cases(*arrays).items():
                t_arm, t_chain = best_us((compile_(f_arm), compile_(f_chain)), fargs, args.min_time, args.repeats, sync)
                print(
                    f"{name:8s} {fname:20s} {trials:7d} {t_arm:10.2f} {t_chain:12.2f} {t_chain / t_arm:6.2f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
