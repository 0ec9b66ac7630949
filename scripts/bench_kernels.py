"""Micro-benchmarks of the JAX backend's pieces, compiled the way the driver compiles them.

    python scripts/bench_kernels.py            # needs pip install 'robustrack[jax]'
    python scripts/bench_kernels.py --trials 512 --steps 250

Each piece runs inside a compiled loop of ``--steps`` iterations over
``--trials`` trials stored last and split over the host devices (one per
core), as in ``robustrack.sim.backend_jax``; the best of five runs is printed. It
prints what docs/performance.md quotes: float64 sin/cos against
``primitives.sincos_poly``, LAPACK against the unrolled Cholesky, a matrix
product against the unrolled weighted covariance and the unrolled product,
and the whole closed-loop step (both sensors, records kept) without the host
side, in the platform's forms and in the library forms
(``robustrack.core.primitives.PLATFORM_FORMS``).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=512)
    ap.add_argument("--steps", type=int, default=250)
    args = ap.parse_args()
    B, S = args.trials, args.steps

    from robustrack.sim.backend_jax import setup

    jax = setup()  # the driver's XLA flags and host devices
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as Spec

    from robustrack.config.scenario import Scenario
    from robustrack.core import primitives
    from robustrack.core.trials_last import TrialsLast, unwrap
    from robustrack.estimation import ukf
    from robustrack.loop import closed_loop
    from robustrack.sim import system

    devs = jax.devices()
    mesh = Mesh(np.asarray(devs), ("t",))

    def shard(a: np.ndarray) -> Any:
        return jax.device_put(a, NamedSharding(mesh, Spec(*([None] * (a.ndim - 1)), "t")))

    def best_of(f: Callable[[Any], Any], x: Any) -> float:
        g = jax.jit(f).lower(x).compile()
        jax.block_until_ready(g(x))
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            jax.block_until_ready(g(x))
            times.append(time.perf_counter() - t0)
        return min(times)

    def compile_s(f: Callable[[Any], Any], x: Any) -> float:
        t0 = time.perf_counter()
        jax.jit(f).lower(x).compile()
        return time.perf_counter() - t0

    def looped(f: Callable[[Any], Any]) -> Callable[[Any], Any]:
        return lambda c: jax.lax.fori_loop(0, S, lambda i, cc: f(cc), c)

    rows: list[tuple[str, float, str]] = []
    rng = np.random.default_rng(0)

    # Elementwise trigonometry on 76 x B values (the sigma points' q2 over the four RK4 stages).
    x = shard(rng.uniform(-3.0, 3.0, (76, B)))
    n_el = 76 * B * S / len(devs)  # per device, i.e. per core
    for name, f in [
        ("jnp.sin", lambda c: jnp.sin(c)),
        ("jnp.sin + jnp.cos", lambda c: jnp.sin(c) + 1e-3 * jnp.cos(c)),
        ("primitives.sincos_poly", lambda c: sum(primitives.sincos_poly(c)) * 0.5),
    ]:
        rows.append((name, best_of(looped(f), x) / n_el * 1e9, "ns per element per core"))

    # 9x9 factor, covariance of 19 sigma points, per trial.
    G = rng.normal(size=(9, 9)) * 0.1
    P = shard(np.repeat((G @ G.T + np.eye(9))[..., None], B, axis=-1))
    w = ukf.ukf_weights(9, 1.0, 2.0, 0.0)
    Y = shard(rng.normal(size=(19, 9, B)))
    wc = jnp.asarray(w.wc)
    per_trial = 1e6 / (S * B)
    rows += [
        (
            "Cholesky, jnp.linalg (LAPACK per matrix)",
            best_of(looped(lambda p: p + 1e-3 * jnp.moveaxis(jnp.linalg.cholesky(jnp.moveaxis(p, -1, 0)), 0, -1)), P)
            * per_trial,
            "us per trial",
        ),
        (
            "Cholesky, primitives.cholesky_columns",
            best_of(looped(lambda p: p + 1e-3 * primitives.cholesky_columns(TrialsLast(p)).data), P) * per_trial,
            "us per trial",
        ),
        (
            "covariance of 19 points, jnp.matmul",
            best_of(looped(lambda y: y + 1e-3 * jnp.einsum("itb,iub->tub", y * wc[:, None, None], y)[:1]), Y)
            * per_trial,
            "us per trial",
        ),
        (
            "covariance of 19 points, primitives.weighted_cov_unrolled",
            best_of(looped(lambda y: y + 1e-3 * primitives.weighted_cov_unrolled(TrialsLast(y), wc).data[:1]), Y)
            * per_trial,
            "us per trial",
        ),
    ]

    # The factor's two elementwise forms at the 2-link filter's 7 states and the 3-link's 14: compilation and run.
    for n in (7, 14):
        G = rng.normal(size=(n, n)) * 0.1
        Pn = shard(np.repeat((G @ G.T + np.eye(n))[..., None], B, axis=-1))
        for name, f in [
            ("written entry by entry", cholesky_entries),
            ("primitives.cholesky_columns", primitives.cholesky_columns),
        ]:
            g = looped(lambda p, f=f: p + 1e-3 * f(TrialsLast(p)).data)
            rows.append((f"Cholesky {n}x{n}, {name}: compilation", compile_s(g, Pn), "s"))
            rows.append((f"Cholesky {n}x{n}, {name}", best_of(g, Pn) * per_trial, "us per trial"))

    # The products of the measurement update, K (9x2) times K^T (2x9), per trial.
    K = shard(rng.normal(size=(9, 2, B)))

    def product(k: Any, f: Callable[[Any, Any], Any]) -> Any:
        kk = TrialsLast(k)
        return k + 1e-3 * f(kk, kk.__array_namespace__().matrix_transpose(kk)).data[:, :2]

    rows += [
        (
            "product (9x2)(2x9), jnp.matmul",
            best_of(looped(lambda k: product(k, lambda a, b: a.__array_namespace__().matmul(a, b))), K) * per_trial,
            "us per trial",
        ),
        (
            "product (9x2)(2x9), primitives.matmul_unrolled",
            best_of(looped(lambda k: product(k, primitives.matmul_unrolled)), K) * per_trial,
            "us per trial",
        ),
    ]

    # The whole step, compiled as the driver does, records kept, no host side.
    sc = Scenario().with_overrides(simulation={"trials": B})
    params = system.loop_params(sc)
    trial_np = system.trial_params(sc, system.sample_truth(sc))
    carry = {k: shard(np.moveaxis(v, 0, -1)) for k, v in closed_loop.init_carry(params, trial_np).items()}
    trial = trial_np.map(lambda a: shard(np.moveaxis(a, 0, -1)), jnp.asarray)
    xs = {
        "k": jnp.arange(S),
        "last": jnp.zeros(S, bool),
        **{closed_loop.noise_key(s.name): shard(rng.standard_normal((S, s.dim, B))) for s in params.sensors},
        "corrupt": shard(np.zeros((S, B), bool)),
    }

    def chunk(c: Any) -> Any:
        def body(cc: Any, x: Any) -> tuple[Any, Any]:
            def per_trial(k: str) -> bool:
                return k.startswith("noise_") or k == "corrupt"

            inp = {k: TrialsLast(v) if per_trial(k) else v for k, v in x.items()}
            new, rec = closed_loop.step(params, trial.map(TrialsLast), {k: TrialsLast(v) for k, v in cc.items()}, inp)
            keep = {k: v if k in closed_loop.SHARED_RECORDS else unwrap(v, B, jnp) for k, v in rec.items()}
            return {k: unwrap(v, B, jnp) for k, v in new.items()}, keep

        return jax.lax.scan(body, c, xs)

    rows.append(("closed-loop step (both sensors, records kept)", best_of(chunk, carry) * per_trial, "us per trial"))
    # The same step with the library forms (what robustrack.core.primitives.PLATFORM_FORMS gives an XLA GPU), traced
    # anew: the forms are read when the step is traced.
    primitives.configure("xla-cpu:library")
    library_s = best_of(lambda c: chunk(c), carry)
    primitives.configure()
    rows.append(("closed-loop step, library forms (the XLA GPU default)", library_s * per_trial, "us per trial"))

    print(f"JAX {jax.__version__}, {len(devs)} {devs[0].platform} devices, {B} trials stored last, {S} steps")
    print(f"primitives on {primitives.platform(jnp)}: {primitives.forms()[primitives.platform(jnp)]}")
    for name, value, unit in rows:
        print(f"  {name:58s} {value:8.3f} {unit}")


def cholesky_entries(P: Any) -> Any:
    """The Cholesky factor written out entry by entry (robustrack's elementwise form until 2026-12-24): n^3 / 6
    scalar operations, each an array over the batch, against the n column steps of ``primitives.cholesky_columns``."""
    from robustrack.core.primitives import stack
    from robustrack.core.xp import namespace

    n = P.shape[-1]
    L: list[list[Any]] = [[None] * n for _ in range(n)]
    for j in range(n):
        s = P[..., j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        L[j][j] = namespace(P).sqrt(s)
        inv = 1.0 / L[j][j]
        for i in range(j + 1, n):
            s = P[..., i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s * inv
    zero = 0.0 * P[..., 0, 0]
    return stack([stack([L[i][j] if j <= i else zero for j in range(n)], axis=-1) for i in range(n)], axis=-2)


if __name__ == "__main__":
    main()
