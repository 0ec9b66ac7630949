"""How fast can the numpy backend run one closed-loop step? Counts its array operations and prices each.

    python scripts/numpy_step_floor.py              # one trial, the paper's both-sensor case
    python scripts/numpy_step_floor.py --trials 16

numpy pays a fixed cost per call (argument parsing, dispatch, allocating the
result) that does not shrink with the array, so for few trials the step's
time is set by how many array operations it makes. This script

1. counts every array operation of :func:`robustrack.loop.closed_loop.step`
   (ufuncs and operators, numpy functions, indexing) by running a few steps
   on an ndarray subclass that records them;
2. times the cheapest instance of each kind on this machine (a binary ufunc,
   ``np.sin``, ``x[..., 0]``, ... on arrays of ``trials`` elements, the
   smallest the step uses);
3. prints the sum of count x cost, a lower bound for any step that makes
   the same operations with no Python between them, next to the step's
   measured time, and both as seconds per 100 s simulated (the speed
   target for one trial: under 1 s).

It prints figures; it asserts nothing (docs/performance.md quotes it).
"""

from __future__ import annotations

import argparse
import collections
import importlib
import time
import timeit
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from robustrack.config.scenario import Scenario
from robustrack.loop import closed_loop
from robustrack.sim import simulate, system

MATHS_MODULES = (
    "model.two_link",
    "model.control_law",
    "estimation.ukf",
    "core.primitives",
    "loop.closed_loop",
    "model.reference",
)


class _Counted(np.ndarray):
    """An ndarray whose operations are tallied in ``_Counted.tally`` (results stay counted)."""

    tally: ClassVar[collections.Counter[str]] = collections.Counter()

    def __array_ufunc__(self, ufunc: Any, method: str, *inputs: Any, **kwargs: Any) -> Any:
        _Counted.tally["ufunc " + ufunc.__name__ + ("" if method == "__call__" else "." + method)] += 1
        return _wrap(getattr(ufunc, method)(*_plain(inputs), **{k: _plain(v) for k, v in kwargs.items()}))

    def __array_function__(self, func: Any, types: Any, args: Any, kwargs: Any) -> Any:
        _Counted.tally["function " + func.__name__] += 1
        return _wrap(func(*_plain(args), **{k: _plain(v) for k, v in kwargs.items()}))

    def __getitem__(self, index: Any) -> Any:
        _Counted.tally["indexing"] += 1
        return _wrap(np.ndarray.__getitem__(self.view(np.ndarray), index))


def _wrap(r: Any) -> Any:
    if type(r) is np.ndarray:
        return r.view(_Counted)
    if isinstance(r, tuple):
        return tuple(_wrap(x) for x in r)
    return r


def _plain(x: Any) -> Any:
    if isinstance(x, _Counted):
        return x.view(np.ndarray)
    if isinstance(x, (list, tuple)):
        return type(x)(_plain(i) for i in x)
    return x


def count_operations(params: Any, trial: Any, steps: int) -> dict[str, float]:
    """Array operations per step, by kind, averaged over ``steps`` steps."""
    modules = [importlib.import_module(f"robustrack.{m}") for m in MATHS_MODULES]
    saved = {m: m.namespace for m in modules if hasattr(m, "namespace")}
    real = next(iter(saved.values()))

    def namespace(*arrays: Any) -> Any:
        # The subclass must get numpy itself, as plain arrays do, not array_api_compat's wrapper.
        return np if any(isinstance(a, _Counted) for a in arrays) else real(*arrays)

    carry = {k: v.view(_Counted) for k, v in closed_loop.init_carry(params, trial).items()}
    T = trial.trials
    rng = np.random.default_rng(0)
    noise = {closed_loop.noise_key(s.name): rng.standard_normal((steps, T, s.dim)) for s in params.sensors}
    counted = trial.map(lambda a: a.view(_Counted))
    _Counted.tally.clear()
    try:
        for m in saved:
            m.namespace = namespace
        for k in range(steps):
            inp = {
                "k": k,
                **{name: v[k].view(_Counted) for name, v in noise.items()},
                **closed_loop.schedule(k, 10**9),
                "corrupt": np.zeros(T, dtype=bool).view(_Counted),
            }
            carry, _ = closed_loop.step(params, counted, carry, inp)
    finally:
        for m, f in saved.items():
            m.namespace = f
    return {kind: n / steps for kind, n in _Counted.tally.most_common()}


def cheapest_costs(trials: int) -> dict[str, float]:
    """Seconds per call of the cheapest instance of each kind of operation, on ``trials``-element arrays."""
    a = np.linspace(0.1, 0.9, trials)
    b = a + 1.0
    m = np.broadcast_to(np.eye(2), (trials, 2, 2)).copy()
    v = np.ones((trials, 2, 1))
    P = np.broadcast_to(np.eye(9), (trials, 9, 9)).copy()
    x = np.ones((trials, 4))
    mask = a > 0.5
    cases: dict[str, Callable[[], Any]] = {
        "binary ufunc": lambda: a * b,
        "unary ufunc": lambda: np.sin(a),
        "indexing": lambda: x[..., 0],
        "concatenate": lambda: np.concatenate([x, x], axis=-1),
        "where": lambda: np.where(mask, a, b),
        "matmul": lambda: np.matmul(m, v),
        "reduction": lambda: np.sum(x, axis=-1),
        "matrix_transpose": lambda: np.matrix_transpose(m),
        "cholesky": lambda: np.linalg.cholesky(P),
    }
    costs = {}
    for name, f in cases.items():
        n = 2000 if name == "cholesky" else 20000
        f()
        costs[name] = min(timeit.repeat(f, number=n, repeat=5)) / n
    return costs


def _kind(op: str) -> str:
    if op == "indexing":
        return "indexing"
    name = op.split(" ", 1)[1]
    if op.startswith("ufunc "):
        if name.endswith(".reduce"):
            return "reduction"
        if name == "matmul":
            return "matmul"
        unary = {"sin", "cos", "negative", "invert", "isfinite", "absolute", "sqrt"}
        return "unary ufunc" if name in unary else "binary ufunc"
    if name in ("concatenate", "where", "matrix_transpose", "cholesky"):
        return name
    if name in ("sum", "all", "any"):
        return "reduction"
    # Other numpy functions (swapaxes, diagonal): priced as the cheapest call there is.
    return "indexing"


def measured_step(params: Any, trial: Any, steps: int) -> float:
    """Seconds per step of the numpy driver's loop (best of three)."""
    carry = closed_loop.init_carry(params, trial)
    rng = np.random.default_rng(0)
    noise = {s.name: rng.standard_normal((steps, trial.trials, s.dim)) for s in params.sensors}
    simulate._advance(params, 10**9, trial, carry, {}, 0, noise, 5)
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        simulate._advance(params, 10**9, trial, carry, {}, 0, noise, steps)
        best = min(best, time.perf_counter() - t0)
    return best / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=1)
    ap.add_argument("--steps", type=int, default=1000, help="steps timed (the count uses 10)")
    args = ap.parse_args()

    sc = Scenario().with_overrides(simulation={"trials": args.trials})
    params = system.loop_params(sc)
    trial = system.trial_params(sc, system.sample_truth(sc))
    ops = count_operations(params, trial, 10)
    costs = cheapest_costs(args.trials)
    step_s = measured_step(params, trial, args.steps)

    per_kind: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0])
    for op, n in ops.items():
        kind = _kind(op)
        per_kind[kind][0] += n
        per_kind[kind][1] += n * costs[kind]
    floor = sum(t for _, t in per_kind.values())
    steps_per_100s = round(100.0 / sc.simulation.dt_s)

    print(f"numpy {np.__version__}, {args.trials} trial(s), paper scenario (both sensors, dt {sc.simulation.dt_s} s)")
    print(f"{'operation':18s} {'per step':>9s} {'cheapest [us]':>14s} {'floor [us]':>11s}")
    for kind, (n, t) in sorted(per_kind.items(), key=lambda kv: -kv[1][1]):
        print(f"{kind:18s} {n:9.1f} {costs[kind] * 1e6:14.3f} {t * 1e6:11.1f}")
    print(f"{'all':18s} {sum(n for n, _ in per_kind.values()):9.1f} {'':14s} {floor * 1e6:11.1f}")
    print(f"measured step: {step_s * 1e6:.1f} us ({floor / step_s:.0%} of it is the operations' own floor)")
    print(
        f"per 100 s simulated ({steps_per_100s} steps): floor {floor * steps_per_100s:.2f} s, "
        f"measured {step_s * steps_per_100s:.2f} s (the target for one trial: < 1 s, docs/performance.md)"
    )


if __name__ == "__main__":
    main()
