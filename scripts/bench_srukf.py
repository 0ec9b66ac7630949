"""Cost of the square-root UKF against the covariance-form UKF, per step, side by side.

    python scripts/bench_srukf.py                          # 1, 100, 1000 trials on numpy
    python scripts/bench_srukf.py --trials 1,1000 --steps 300 --backend jax

Two tables. First the whole closed-loop step (the paper's both-sensor
scenario, one process, no log): time per step of the batch and per
trial-step, best of ``--repeat`` runs alternating the two filters (this shared
machine's speed drifts; JAX's compilation excluded). Then the filter's
pieces alone on the same batch sizes (numpy): the time update, the
position (unscented) update and the joint (linear) update, best of five.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from robustrack.config.scenario import Scenario
from robustrack.estimation import srukf, ukf
from robustrack.loop import closed_loop
from robustrack.sim import simulate, system


def loop_us_per_step(kind: str, trials: int, steps: int, backend: str) -> float:
    """Microseconds per step of the whole batch (compilation excluded)."""
    sc = Scenario().with_overrides(
        simulation={"trials": trials, "duration_s": steps * Scenario().simulation.dt_s}, filter={"kind": kind}
    )
    r = simulate.run(sc, backend=backend, workers=1)
    return 1e6 * (r.wall_time_s - r.extras.get("compile_s", 0.0)) / r.n_records


def best_us(f: Callable[[], object], calls: int = 20) -> float:
    f()
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(calls):
            f()
        times.append((time.perf_counter() - t0) / calls)
    return 1e6 * min(times)


def pieces(trials: int) -> dict[str, tuple[float, float]]:
    """(ukf, srukf) microseconds per call of each filter piece for ``trials`` trials (numpy)."""
    sc = Scenario()
    params = system.loop_params(sc)
    w = params.weights
    rng = np.random.default_rng(0)
    x = np.broadcast_to(sc.prior_mean(), (trials, 9)).copy()
    P = np.broadcast_to(np.diag(sc.prior_std() ** 2), (trials, 9, 9)).copy()
    S = np.linalg.cholesky(P)
    u = 0.1 * rng.normal(size=(trials, 2))
    y = rng.normal(size=(trials, 2)) * 0.01 + x[:, :2]
    R, R_root = 1e-4 * np.eye(2), 1e-2 * np.eye(2)

    def f(sig: np.ndarray) -> np.ndarray:
        from robustrack.model import two_link as arm

        return np.concatenate([arm.rk4_step(sig[..., :4], u[:, None], sig[..., 4:7], 0.01, 1), sig[..., 4:]], -1)

    h = closed_loop.measurement_model(next(s for s in params.sensors if s.name == "position"), params)
    return {
        "time update": (
            best_us(lambda: ukf.predict(x, P, f, params.Q, w)),
            best_us(lambda: srukf.predict(x, S, f, params.Q_root, w)),
        ),
        "position update": (
            best_us(lambda: ukf.unscented_update(x, P, h, y, R, w)),
            best_us(lambda: srukf.unscented_update(x, S, h, y, R_root, w)),
        ),
        "joint update": (
            best_us(lambda: ukf.leading_update(x, P, y, R)),
            best_us(lambda: srukf.leading_update(x, S, y, R_root)),
        ),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", default="1,100,1000", help="comma-separated trial counts")
    ap.add_argument("--steps", type=int, default=200, help="closed-loop steps per run")
    ap.add_argument("--repeat", type=int, default=3, help="runs per filter, alternated; the best is shown")
    ap.add_argument("--backend", default="numpy", choices=["numpy", "jax"])
    args = ap.parse_args()
    counts = [int(t) for t in args.trials.split(",")]

    print(f"closed-loop step, both sensors, {args.backend}, one process, best of {args.repeat}")
    print(
        f"{'trials':>7} | {'ukf us/step':>12} | {'srukf us/step':>14} | {'ukf us/tr-step':>15} | "
        f"{'srukf us/tr-step':>17} | {'srukf/ukf':>9}"
    )
    for T in counts:
        best = {"ukf": np.inf, "srukf": np.inf}
        for _ in range(args.repeat):
            for kind in best:
                best[kind] = min(best[kind], loop_us_per_step(kind, T, args.steps, args.backend))
        a, b = best["ukf"], best["srukf"]
        print(f"{T:>7} | {a:>12.1f} | {b:>14.1f} | {a / T:>15.2f} | {b / T:>17.2f} | {b / a:>9.2f}")

    print("\nfilter pieces alone, numpy, us per call (best of 5 x 20 calls)")
    print(f"{'trials':>7} | {'piece':<16} | {'ukf':>10} | {'srukf':>10} | {'srukf/ukf':>9}")
    for T in counts:
        for name, (a, b) in pieces(T).items():
            print(f"{T:>7} | {name:<16} | {a:>10.1f} | {b:>10.1f} | {b / a:>9.2f}")


if __name__ == "__main__":
    main()
