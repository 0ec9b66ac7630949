"""The generic n-link model (robustrack.model.chain) against two_link.py's 2-link closed forms: microseconds per call.

    python scripts/bench_chain.py                       # numpy and JAX, 1, 100, 10000 trials
    python scripts/bench_chain.py --trials 1,10 --no-jax --min-time 0.05
    python scripts/bench_chain.py --filter-step --links 2,3,4,6 --trials 1000   # the filter's step per link count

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
from robustrack.core.primitives import rk4
from robustrack.estimation import ukf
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


def filter_step(n: int, trials: int, xp: Any, rng: np.random.Generator) -> tuple[Callable[..., Any], tuple]:
    """The estimator's step of an ``n``-link chain with the position sensor, and its arguments for ``trials``.

    The loop's UKF as ``robustrack run`` has it for 2 and 3 links (the scenario's arm stops at 3; the
    feedback linearisation needs a square Jacobian): the state [q, w, beta, lengths] (5n - 1), one RK4
    step of dt = 0.01 s of the chain's forward dynamics per sigma point, then the unscented update with the
    end effector's (x, y) on sigma points drawn afresh (the default). Random states of links 0.5 m long,
    each trial its own parameters.
    """
    ns, dt = 5 * n - 1, 0.01
    w = ukf.ukf_weights(ns, 1.0, 2.0, 0.0)
    beta = np.asarray(chain.base_parameters(np.ones(n), np.full(n, 0.5), np.full(n, 0.25), np.full(n, 0.02)))
    x = np.concatenate(
        [
            rng.uniform(-2, 2, (trials, 2 * n)),
            beta * rng.uniform(0.9, 1.1, (trials, 2 * n - 1)),
            np.full((trials, n), 0.5),
        ],
        axis=-1,
    )
    P = np.broadcast_to(np.diag(np.full(ns, 1e-4)), (trials, ns, ns)).copy()
    Q, R = np.diag(np.full(ns, 1e-10)), np.diag([1e-6, 1e-6])
    u, y = rng.normal(0, 1, (trials, n)), rng.uniform(-0.5, 0.5, (trials, 2))

    def step(x: Any, P: Any, u: Any, y: Any, Q: Any, R: Any) -> tuple[Any, Any]:
        def f(sig: Any) -> Any:
            b, L = sig[..., 2 * n : 4 * n - 1], sig[..., 4 * n - 1 :]

            def deriv(s: Any) -> Any:
                q, v = s[..., :n], s[..., n:]
                return xp.concat([v, chain.forward_dynamics(q, v, u[..., None, :], b, L)], axis=-1)

            return xp.concat([rk4(deriv, sig[..., : 2 * n], dt), sig[..., 2 * n :]], axis=-1)

        def h(sig: Any) -> Any:
            return chain.forward_kinematics(sig[..., :n], sig[..., 4 * n - 1 :], "position")

        mean, P_pred, _, _ = ukf.predict(x, P, f, Q, w)
        # The default (``filter.update_sigma_points: redraw``): the update draws its own sigma points.
        x_new, P_new, _ = ukf.unscented_update(mean, P_pred, h, y, R, w)
        return x_new, P_new

    return step, (x, P, u, y, Q, R)


def main_filter_step(links: list[int], sizes: list[int], backends: list, min_time: float, repeats: int) -> None:
    head = ("backend", "links", "states", "trials", "first call [s]", "us per trial-step")
    print(f"{head[0]:8s} {head[1]:>5s} {head[2]:>6s} {head[3]:>7s} {head[4]:>14s} {head[5]:>18s}")
    rng = np.random.default_rng(0)
    for name, to_array, compile_, sync in backends:
        xp = np if name == "numpy" else __import__("jax").numpy
        for n in links:
            for trials in sizes:
                step, args = filter_step(n, trials, xp, rng)
                arrays, f = tuple(to_array(a) for a in args), compile_(step)
                t0 = time.perf_counter()
                sync(f(*arrays))  # JAX: the compilation (the unrolled primitives grow with the states)
                first = time.perf_counter() - t0
                (us,) = best_us((f,), arrays, min_time, repeats, sync)
                print(f"{name:8s} {n:5d} {5 * n - 1:6d} {trials:7d} {first:14.2f} {us / trials:18.2f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", default="1,100,10000", help="comma-separated batch sizes")
    ap.add_argument("--min-time", type=float, default=0.2, help="seconds per timing run")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-jax", action="store_true")
    ap.add_argument("--filter-step", action="store_true", help="time the estimator's step per link count instead")
    ap.add_argument("--links", default="2,3,4,6", help="--filter-step: comma-separated link counts")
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

    if args.filter_step:
        main_filter_step([int(n) for n in args.links.split(",")], sizes, backends, args.min_time, args.repeats)
        return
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
