"""Closed-loop studies over a scenario's uncertainty box: batched evaluation of designs, sensitivity indices.

:func:`evaluate` runs a design of N box points (robustrack.config.uncertainty) with the UKF in the loop, each
point with the same K noise seeds (common random numbers: ``simulation.seed + j``, j < K, for every point,
so two points differ by their parameters only), as batched runs of the sweep engine
(robustrack.studies.sweep.run_task, robustrack.sim.runner.metrics_batch): in this process, or on a Dask executor. A
point's metric is the mean over its K seeds; a point with a failed trial has no value (NaN).

:func:`sensitivity` computes Sobol or Morris indices (robustrack.studies.sensitivity) of closed-loop metrics to the
uncertain parameters, on the unit cube mapped through each parameter's inverse CDF, so the indices are
with respect to the section's distributions.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Executor, wait
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robustrack.config import build, uncertainty
from robustrack.config.scenario import Scenario, did_you_mean
from robustrack.core import interrupt
from robustrack.loop.metrics import METRICS, PARAM_METRICS, POSE_ONLY
from robustrack.sim.eta import ScheduleEta
from robustrack.studies import sensitivity

__all__ = [
    "DEFAULT_METRIC",
    "Evaluation",
    "SensitivityResult",
    "evaluate",
    "metric_names",
    "sensitivity_study",
]

DEFAULT_METRIC = "tracking_error_max_after_10s_m"
FILTER_ONLY = (
    "position_estimate_error_max_m",
    "position_estimate_error_final_m",
    "within_3sigma_fraction",
    "nees_mean",
)
#: Largest batch of one task [trials]: the memory of a batch grows with its trials (about 0.2 MB each).
TASK_TRIALS = 2048
#: Tasks are not cut below this many trials to give every worker two (numpy's cost per trial-step rises below).
MIN_TASK_TRIALS = 64
#: Largest task in this process [trials]: a write to the store and a progress step every minute or so at the
#: default 100 s (numpy: 28 us per trial-step at 256 trials, 23 us at 1024, 49 us at 64, on this machine).
PROGRESS_TASK_TRIALS = 256


def metric_names(sc: Scenario) -> list[str]:
    """The per-trial metrics a study of ``sc`` can use (those of ``robustrack run --json``, flattened)."""
    names = [
        n for n in METRICS if (sc.mode == "filter" or n not in FILTER_ONLY) and (sc.n_joints == 3 or n not in POSE_ONLY)
    ]
    if sc.mode == "filter":
        names += [f"{m}_{p}" for m in PARAM_METRICS for p in sc.model_param_names()]
    return names


def check_metric(sc: Scenario, metric: str) -> str | None:
    """Why ``metric`` cannot be studied on ``sc``, or None."""
    names = metric_names(sc)
    if metric not in names:
        extra = " (mode 'perfect' has no filter)" if metric in FILTER_ONLY or metric.startswith("param_") else ""
        return f"'{metric}' is not a per-trial metric of this scenario{extra}" + did_you_mean(metric, names)
    if metric == DEFAULT_METRIC and sc.simulation.duration_s <= 10.0:
        return f"'{metric}' needs a run longer than 10 s (simulation.duration_s is {sc.simulation.duration_s:g} s)"
    return None


def _value(metric: str, v: np.ndarray) -> np.ndarray:
    # A parameter's final error is signed; its size is what a worst case or an index is about.
    return np.abs(v) if metric.startswith("param_error_final_") else v


@dataclass
class Evaluation:
    """A design's closed-loop results: per point (N), seed (K) and metric (m)."""

    X: np.ndarray  # (N, k) box points
    metrics: tuple[str, ...]
    seeds: np.ndarray  # (K,)
    values: np.ndarray  # (N, K, m), NaN where a trial failed or the metric is not defined
    failure: np.ndarray  # (N, K) int8 codes (robustrack.sim.simulate.Failure)
    wall_time_s: float
    tasks: list[tuple[str, float, float, int]] = field(default_factory=list)  # worker, wall, compile, trials

    @property
    def mean(self) -> np.ndarray:
        """Each point's metrics averaged over its seeds (N, m); NaN for a point with a failed trial."""
        return self.values.mean(axis=1)

    @property
    def failed_points(self) -> np.ndarray:
        """Points with at least one failed trial (N,) bool."""
        return np.any(self.failure != 0, axis=1)


def members(sc: Scenario, X: np.ndarray, seeds: int) -> list[Scenario]:
    """One scenario per box point, truth fixed there, trials ``seeds`` from ``simulation.seed`` (CRN)."""
    return [uncertainty.at_scenario(sc, x, trials=seeds, seed=sc.simulation.seed) for x in np.atleast_2d(X)]


def _groups(n: int, seeds: int, workers: int, task_trials: int = TASK_TRIALS) -> list[range]:
    """Points 0 .. n - 1 in consecutive groups: at most ``task_trials`` trials each, two per worker if possible."""
    if n == 0:
        return []
    per = max(1, task_trials // seeds)
    count = math.ceil(n / per)
    while count < 2 * workers and math.ceil(n / (count + 1)) * seeds >= MIN_TASK_TRIALS and count < n:
        count += 1
    size = math.ceil(n / count)
    return [range(a, min(n, a + size)) for a in range(0, n, size)]


def _task_trials(executor: Executor | None) -> int:
    return TASK_TRIALS if executor is not None else PROGRESS_TASK_TRIALS


@dataclass
class Book:
    """A study's record: its store (points done are read back, each finished task written), progress, time left.

    ``on_progress(book)`` after each task; ``worst`` is the largest seed-averaged first metric so far
    (:data:`FAILED_VALUE` for a point with a failed trial); ``plan`` maps a batch to its tasks in ``eta``.
    """

    store: Any = None  # robustrack.studies.study_store.StudyStore
    on_progress: Callable[[Book], None] | None = None
    points_total: int = 0
    points_done: int = 0
    #: Points simulated by this process (the others were read back from the store).
    points_simulated: int = 0
    generation: int = 0
    generations: int = 0
    worst: float | None = None
    eta: ScheduleEta | None = None
    plan: dict[int, list[int]] = field(default_factory=dict)

    def start(self, batches: list[tuple[int, np.ndarray]], seeds: int, executor: Executor | None, workers: int) -> None:
        """Plan the time left: ``batches`` (batch, global point indices) in order, the points not done cut into
        tasks as :func:`evaluate` will cut them."""
        w = workers if executor is not None else 1
        tasks: list[tuple[int, float]] = []
        for b, index in batches:
            todo = int(np.sum(~self._done(index)))
            ids = []
            for g in _groups(todo, seeds, w, _task_trials(executor)):
                ids.append(len(tasks))
                tasks.append((b, len(g) * seeds))
            self.plan[b] = ids
        self.points_done = int(sum(np.sum(self._done(index)) for _, index in batches))
        self.eta = ScheduleEta(tasks, w)
        self.eta.begin()
        self.report()

    def _done(self, index: np.ndarray) -> np.ndarray:
        return self.store.done(index) if self.store is not None else np.zeros(len(index), bool)

    def seen(self, values: np.ndarray) -> None:
        """Points' values (n, K, m): the worst so far."""
        if len(values):
            v = np.where(np.isfinite(m := values[:, :, 0].mean(axis=1)), m, FAILED_VALUE)
            self.worst = max(float(v.max()), self.worst if self.worst is not None else -np.inf)

    def report(self) -> None:
        if self.on_progress is not None:
            self.on_progress(self)

    def record(
        self,
        index: np.ndarray,
        X: np.ndarray,
        values: np.ndarray,
        failure: np.ndarray,
        true_params: np.ndarray | None,
        eta_ids: list[int],
        n_groups: int,
        k: int,
        res: Any,
    ) -> None:
        """A finished task's points (the study's ``index``) into the store and the counts; its time to the ETA
        (when the plan's task ``k`` of ``n_groups`` is the one the ETA laid out); then report."""
        if self.store is not None:
            self.store.write(index, X, values, failure, true_params)
        self.points_done += len(index)
        self.points_simulated += len(index)
        self.seen(values)
        if self.eta is not None and len(eta_ids) == n_groups:
            self.eta.finished(eta_ids[k], res.wall_time_s - res.compile_s)
        self.report()


def evaluate(
    sc: Scenario,
    X: np.ndarray,
    metrics: tuple[str, ...],
    seeds: int,
    backend: str = "numpy",
    executor: Executor | None = None,
    workers: int = 1,
    stop_event: str | None = None,
    book: Book | None = None,
    offset: int = 0,
    batch: int = 0,
) -> Evaluation:
    """Run the box points ``X`` (N, k) with ``seeds`` common seeds each; see the module docstring.

    ``executor`` (robustrack.sim.executor.dask_executor's): tasks run there, ``workers`` of them at once;
    None: one task after another in this process (tasks of at most PROGRESS_TASK_TRIALS trials, so that
    progress and the store move every few percent). ``book``: the points are the study's points
    ``offset .. offset + N - 1``, batch ``batch`` of its plan; those done in its store are read back, the
    others are written there as their tasks finish.
    """
    from robustrack.studies import sweep

    X = np.atleast_2d(np.asarray(X, dtype=float))
    mem = members(sc, X, seeds)
    index = offset + np.arange(len(mem))
    values = np.full((len(mem), seeds, len(metrics)), np.nan)
    failure = np.zeros((len(mem), seeds), np.int8)
    cached = book.store.done(index) if book is not None and book.store is not None else np.zeros(len(mem), bool)
    if cached.any():
        values[cached], failure[cached] = book.store.read(index[cached], X[cached])  # type: ignore[union-attr]
        book.seen(values[cached])  # type: ignore[union-attr]
    todo = np.flatnonzero(~cached)
    groups = [
        todo[g] for g in _groups(len(todo), seeds, workers if executor is not None else 1, _task_trials(executor))
    ]
    tasks = [sweep.Task(tuple((int(i), 0, seeds) for i in g), tuple(mem[i] for i in g)) for g in groups]
    eta_ids = book.plan.get(batch, []) if book is not None else []
    ev = Evaluation(X, tuple(metrics), sc.simulation.seed + np.arange(seeds), values, failure, 0.0)
    t0 = time.perf_counter()

    def collect(k: int, res: Any) -> None:
        for (i, _, _), r in zip(res.blocks, res.results, strict=True):
            for j, m in enumerate(metrics):
                values[i, :, j] = _value(m, r.metrics[m])
            failure[i] = r.failure
        ev.tasks.append((res.worker, res.wall_time_s, res.compile_s, sum(b - a for _, a, b in res.blocks)))
        if book is not None:
            g = groups[k]
            true_params = uncertainty.true_params_at(sc, X[g]) if book.store is not None else None
            book.record(index[g], X[g], values[g], failure[g], true_params, eta_ids, len(groups), k, res)

    _run_tasks(tasks, backend, executor, stop_event, collect)
    ev.wall_time_s = time.perf_counter() - t0
    return ev


def _run_tasks(
    tasks: list[Any],
    backend: str,
    executor: Executor | None,
    stop_event: str | None,
    collect: Callable[[int, Any], None],
) -> None:
    """Run the tasks (``sweep.run_task``) in this process, or on ``executor`` all at once; ``collect(k, result)``
    each as it finishes."""
    from robustrack.studies import sweep

    if executor is None:
        for k, task in enumerate(tasks):
            interrupt.checkpoint()
            collect(k, sweep.run_task(task, backend))
        return
    pending = {executor.submit(sweep.run_task, t, backend, None, None, stop_event): k for k, t in enumerate(tasks)}
    try:
        while pending:
            finished, _ = wait(list(pending), timeout=0.1, return_when=FIRST_COMPLETED)
            interrupt.checkpoint()
            for fut in finished:
                collect(pending.pop(fut), fut.result())
    finally:
        for fut in pending:
            fut.cancel()


@dataclass
class SensitivityResult:
    """Indices of each metric (m) to each uncertain parameter (k), with the evaluation behind them."""

    method: str  # 'sobol' or 'morris'
    names: tuple[str, ...]
    indices: dict[str, np.ndarray]  # name -> (m, k): S1, S1_conf, ST, ST_conf, or mu, mu_star, mu_star_conf, sigma
    conf_level: float
    evaluation: Evaluation
    U: np.ndarray  # (N, k) the design on the unit cube
    filled: np.ndarray  # (m,) points whose failed trials were given the metric's largest value


def sensitivity_design(sc: Scenario, method: str, n: int, levels: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The design on the unit cube ``U`` (N, k) and in the box ``X`` (N, k), seeded by ``simulation.seed``."""
    names = uncertainty.names(sc)
    unit = sensitivity.Problem(names, np.tile([0.0, 1.0], (len(names), 1)))
    if method == "sobol":
        U = sensitivity.sobol_design(unit, n, seed=sc.simulation.seed)
    elif method == "morris":
        U = sensitivity.morris_design(unit, n, levels=levels, seed=sc.simulation.seed)
    else:
        raise ValueError(f"unknown method {method!r}: use sobol or morris")
    return U, uncertainty.from_unit(sc, U)


def sensitivity_study(
    sc: Scenario,
    metrics: tuple[str, ...],
    method: str = "sobol",
    n: int = 64,
    seeds: int = 4,
    levels: int = 4,
    num_resamples: int = 1000,
    conf_level: float = 0.95,
    book: Book | None = None,
    **run: Any,
) -> SensitivityResult:
    """Sobol (``n`` a power of two: n (k + 2) points) or Morris (``n`` trajectories: n (k + 1) points) indices.

    A point with a failed trial counts as the metric's largest value over the design (a broken loop is
    at least as bad as the worst one that ran); how many were so filled is reported. ``book``: the
    design's points are the store's points 0 .. N - 1 (:func:`evaluate`).
    """
    names = uncertainty.names(sc)
    unit = sensitivity.Problem(names, np.tile([0.0, 1.0], (len(names), 1)))
    U, X = sensitivity_design(sc, method, n, levels)
    if book is not None:
        book.points_total = len(X)
        book.start([(0, np.arange(len(X)))], seeds, run.get("executor"), run.get("workers", 1))
    ev = evaluate(sc, X, metrics, seeds, book=book, **run)
    Y = ev.mean.copy()
    bad = ~np.isfinite(Y)
    filled = bad.sum(axis=0)
    if np.any(np.all(bad, axis=0)):
        raise RuntimeError("every point of the design failed: no index can be computed")
    Y = np.where(bad, np.nanmax(np.where(bad, np.nan, Y), axis=0), Y)
    if method == "sobol":
        res = sensitivity.sobol_analyse(unit, Y, sc.simulation.seed, num_resamples, conf_level)
        idx = {k: getattr(res, k) for k in ("S1", "S1_conf", "ST", "ST_conf")}
    else:
        mres = sensitivity.morris_analyse(unit, U, Y, levels, sc.simulation.seed, num_resamples, conf_level)
        idx = {k: getattr(mres, k) for k in ("mu", "mu_star", "mu_star_conf", "sigma")}
    return SensitivityResult(method, names, idx, conf_level, ev, U, filled)


# --- results as datasets -------------------------------------------------------------------------------------


def _units(metric: str) -> tuple[str, str]:
    if metric in METRICS:
        return METRICS[metric]
    base, p = metric.rsplit("_", 1)
    from robustrack.loop.metrics import PARAM_UNITS

    return PARAM_UNITS[p], f"{PARAM_METRICS[base]} {p}" + (" (absolute value)" if "error" in base else "")


def evaluation_vars(sc: Scenario, ev: Evaluation) -> tuple[dict[str, Any], dict[str, Any]]:
    """The design's variables (point, seed) and coordinates, as in a sweep store."""
    from robustrack.io.store import FAILURE_FLAGS

    names, param_units = uncertainty.names(sc), sc.uncertain_units()
    data: dict[str, Any] = {
        "X": (("point", "param"), ev.X, {"long_name": "the point's true value of each uncertain parameter"}),
        "failure": (
            ("point", "seed_index"),
            ev.failure,
            {"flag_values": list(FAILURE_FLAGS), "flag_meanings": " ".join(FAILURE_FLAGS.values())},
        ),
        "true_params": (
            ("point", "abdL"),
            uncertainty.true_params_at(sc, ev.X),
            {
                "long_name": "the point's true model parameters (coordinate abdL: the paper's a, b, d [kg m^2], L1, L2 "
                "[m]; an arm's base parameters [kg m^2] and lengths [m])"
            },
        ),
    }
    for j, m in enumerate(ev.metrics):
        units, long_name = _units(m)
        data[m] = (("point", "seed_index"), ev.values[:, :, j], {"units": units, "long_name": long_name})
    coords = {
        "point": np.arange(len(ev.X)),
        "seed_index": np.arange(len(ev.seeds)),
        "seed": (("seed_index",), ev.seeds, {"long_name": "noise seed, the same for every point (CRN)"}),
        "param": list(names),
        "param_units": (("param",), [param_units[n] for n in names]),
        "abdL": list(sc.model_param_names()),
        "lower": (("param",), sc.uncertain_bounds()[:, 0]),
        "upper": (("param",), sc.uncertain_bounds()[:, 1]),
    }
    return data, coords


SENSITIVITY_LONG_NAMES = {
    "S1": "Sobol first-order index",
    "ST": "Sobol total index",
    "mu": "Morris mean elementary effect over the whole range",
    "mu_star": "Morris mean absolute elementary effect over the whole range",
    "sigma": "Morris std of the elementary effects",
}
SENSITIVITY_INDICES = {
    "sobol": ("S1", "S1_conf", "ST", "ST_conf"),
    "morris": ("mu", "mu_star", "mu_star_conf", "sigma"),
}
POINT_FLAGS = {0: "pending", 1: "done"}


def _empty_evaluation(X: np.ndarray, metrics: tuple[str, ...], seeds: np.ndarray) -> Evaluation:
    N, K = len(X), len(seeds)
    return Evaluation(X, metrics, seeds, np.full((N, K, len(metrics)), np.nan), np.full((N, K), -1, np.int8), 0.0)


def _status_var(n: int) -> tuple[tuple[str], np.ndarray, dict[str, Any]]:
    return (
        ("point",),
        np.zeros(n, np.int8),
        {"long_name": "whether the point was run", "flag_values": list(POINT_FLAGS), "flag_meanings": "pending done"},
    )


def sensitivity_empty(
    sc: Scenario, metrics: tuple[str, ...], method: str, n: int, seeds: int, levels: int, conf: float, attrs: Any
) -> Any:
    """The study's store before any point has run: the design ``U``, ``X``, results NaN, indices NaN."""
    import xarray as xr

    U, X = sensitivity_design(sc, method, n, levels)
    ev = _empty_evaluation(X, metrics, sc.simulation.seed + np.arange(seeds))
    data, coords = evaluation_vars(sc, ev)
    data["true_params"][1][:] = np.nan
    data["U"] = (("point", "param"), U, {"long_name": "the design on the unit cube (CDF of each parameter)"})
    data["point_status"] = _status_var(len(X))
    k = len(uncertainty.names(sc))
    for key in SENSITIVITY_INDICES[method]:
        name = SENSITIVITY_LONG_NAMES.get(key) or (
            f"{SENSITIVITY_LONG_NAMES[key.removesuffix('_conf')]}: bootstrap half-width at {conf:g}"
        )
        data[key] = (("metric", "param"), np.full((len(metrics), k), np.nan), {"long_name": name})
    data["failed_points_filled"] = (
        ("metric",),
        np.full(len(metrics), -1, np.int64),
        {"long_name": "points with a failed trial, given the metric's largest value over the design"},
    )
    coords["metric"] = list(metrics)
    return xr.Dataset(data, coords=coords, attrs={**attrs, "method": method, "conf_level": conf, "complete": False})


def sensitivity_finish(st: Any, res: SensitivityResult) -> None:
    """Write the indices into the study's store and mark it complete."""
    for key, v in res.indices.items():
        st.put(key, v)
    st.put("failed_points_filled", res.filled)
    st.finish()


def sensitivity_report(res: SensitivityResult) -> dict[str, Any]:
    """The indices as JSON: per metric, per parameter."""
    ev = res.evaluation
    return {
        "method": res.method,
        "parameters": list(res.names),
        "conf_level": res.conf_level,
        "points": len(ev.X),
        "seeds": ev.seeds.tolist(),
        "closed_loop_trials": int(ev.values.shape[0] * ev.values.shape[1]),
        "wall_time_s": ev.wall_time_s,
        "indices": {
            m: {
                "failed_points_filled": int(res.filled[i]),
                **{p: {k: float(v[i, j]) for k, v in res.indices.items()} for j, p in enumerate(res.names)},
            }
            for i, m in enumerate(ev.metrics)
        },
    }


# --- worst case ----------------------------------------------------------------------------------------------

#: What a search maximises at a point whose loop failed (a broken loop is worse than any number it gives).
FAILED_VALUE = 1e9


@dataclass
class SearchResult:
    """A population search's result: the best point and value, and one history row per generation."""

    x: np.ndarray  # (k,)
    value: float
    evaluations: int
    history: dict[str, list[Any]]  # generation, evaluations, best, best_x, population_max
    popsize: int
    generations: int


def population_size(k: int, budget: int) -> int:
    """Points per generation: about twenty generations in the budget, 2 k to 15 k (scipy's popsize, times k).

    A larger population is a larger batch (cheaper per point) and explores more; more generations refine.
    """
    return max(2, min(15, round(budget / (20 * k)))) * k


def de_search(
    objective: Callable[[np.ndarray], np.ndarray], bounds: np.ndarray, budget: int, seed: int = 0
) -> SearchResult:
    """Maximise ``objective(X (N, k)) -> (N,)`` over the box ``bounds`` (k, 2) with at most ``budget`` calls' points.

    scipy's ``differential_evolution`` with ``vectorized=True`` and ``updating='deferred'``: each generation
    is one call of the objective on the whole population (one batched closed-loop run), the trial
    population is judged only after it is complete, and no polishing step (a gradient method would spend
    single evaluations, each a whole closed-loop run, on a noisy function). ``tol=0``: the whole budget is
    used, so a random sample of the same size is a fair comparison.
    """
    from scipy.optimize import differential_evolution

    bounds = np.asarray(bounds, dtype=float)
    k = bounds.shape[0]
    pop = population_size(k, budget)
    if budget < 2 * pop:
        raise ValueError(f"a budget of {budget} points is less than two generations of {pop}; give at least {2 * pop}")
    generations = budget // pop - 1
    history: dict[str, list[Any]] = {k_: [] for k_ in ("generation", "evaluations", "best", "best_x", "population_max")}
    best = {"value": -np.inf, "x": bounds.mean(axis=1)}

    def func(xT: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(xT.T)
        v = np.asarray(objective(X), dtype=float)
        v = np.where(np.isfinite(v), v, FAILED_VALUE)
        i = int(np.argmax(v))
        if v[i] > best["value"]:
            best.update(value=float(v[i]), x=X[i].copy())
        history["generation"].append(len(history["generation"]))
        history["evaluations"].append((history["evaluations"] or [0])[-1] + len(X))
        history["best"].append(best["value"])
        history["best_x"].append(best["x"].tolist())
        history["population_max"].append(float(v[i]))
        return -v

    differential_evolution(
        func,
        bounds,
        maxiter=generations,
        popsize=pop // k,
        tol=0.0,
        atol=0.0,
        polish=False,
        init="latinhypercube",
        vectorized=True,
        updating="deferred",
        rng=np.random.default_rng(seed),
    )
    return SearchResult(best["x"], best["value"], history["evaluations"][-1], history, pop, generations)


def corners(bounds: np.ndarray, limit: int = 1024) -> np.ndarray:
    """The box's 2^k corners (2^k, k); none, (0, k), when there are more than ``limit``."""
    k = bounds.shape[0]
    if 2**k > limit:
        return np.zeros((0, k))
    return np.stack(np.meshgrid(*bounds, indexing="ij"), axis=-1).reshape(-1, k)


@dataclass(frozen=True)
class WorstCasePlan:
    """The points of a worst-case study, in the store's order: ``runs`` generations of ``pop`` search points,
    then the reference points (nominal, the box's corners, a uniform random sample of the search's size)."""

    pop: int
    runs: int
    reference: np.ndarray  # (1 + corners + random, k)
    n_corners: int

    @property
    def search_points(self) -> int:
        return self.pop * self.runs

    @property
    def n_random(self) -> int:
        return self.search_points

    @property
    def points(self) -> int:
        return self.search_points + len(self.reference)

    def sources(self) -> list[str]:
        """What evaluates each point: 'generation g', 'nominal', 'corner' or 'random'."""
        out = [f"generation {g}" for g in range(self.runs) for _ in range(self.pop)]
        return out + ["nominal"] + ["corner"] * self.n_corners + ["random"] * self.n_random


def worst_case_plan(sc: Scenario, budget: int) -> WorstCasePlan:
    """The study's points (:class:`WorstCasePlan`); the reference points are fixed by ``simulation.seed``."""
    bounds = sc.uncertain_bounds()
    k = bounds.shape[0]
    # de_search: the initial population and budget // pop - 1 generations, each of scipy's population size,
    # which is at least 5 (differential_evolution's num_population_members = max(5, popsize k)).
    pop = population_size(k, budget)
    runs = budget // pop
    pop = max(5, (pop // k) * k)
    rng = np.random.default_rng([sc.simulation.seed, 14])
    random = bounds[:, 0] + rng.random((pop * runs, k)) * (bounds[:, 1] - bounds[:, 0])
    corner = corners(bounds)
    reference = np.concatenate([sc.uncertain_nominal()[None, :], corner, random])
    return WorstCasePlan(pop, runs, reference, len(corner))


@dataclass
class WorstCase:
    """The worst-case search on a scenario and what it is compared with."""

    metric: str
    names: tuple[str, ...]
    bounds: np.ndarray
    search: SearchResult
    searched: list[Evaluation]  # one per generation
    reference: Evaluation  # nominal, corners, random sample, in that order
    n_corners: int
    seeds: int
    n_random: int = 0

    def _slice(self, what: str) -> slice:
        return {"nominal": slice(0, 1), "corners": slice(1, 1 + self.n_corners)}.get(
            what, slice(1 + self.n_corners, 1 + self.n_corners + self.n_random)
        )

    def values(self, what: str) -> np.ndarray:
        """Seed-averaged metric of the reference points 'nominal', 'corners' or 'random' (n,); failed: inf."""
        v = self.reference.mean[self._slice(what), 0]
        return np.where(np.isfinite(v), v, np.inf)

    def points(self, what: str) -> np.ndarray:
        return self.reference.X[self._slice(what)]


def worst_case_search(
    sc: Scenario, metric: str, seeds: int = 4, budget: int = 200, book: Book | None = None, **run: Any
) -> WorstCase:
    """The box point that maximises ``metric`` (seed-averaged, common seeds), by :func:`de_search`.

    Then evaluates the nominal point, the box's corners (up to 2^10) and a uniform random sample of the
    box with as many points as the search's budget (the same closed-loop budget). ``book``: the points are
    the store's, in :class:`WorstCasePlan`'s order; a generation found in the store is read back, so that
    the search replays to where it stopped (every generation is a function of the seed and the values
    before it) and goes on from there.
    """
    names = uncertainty.names(sc)
    bounds = sc.uncertain_bounds()
    plan = worst_case_plan(sc, budget)
    searched: list[Evaluation] = []
    S = plan.search_points
    if book is not None:
        book.points_total, book.generations = plan.points, plan.runs
        batches = [(g, g * plan.pop + np.arange(plan.pop)) for g in range(plan.runs)]
        book.start(
            [*batches, (plan.runs, S + np.arange(len(plan.reference)))],
            seeds,
            run.get("executor"),
            run.get("workers", 1),
        )

    def objective(X: np.ndarray) -> np.ndarray:
        g = len(searched)
        if len(X) != plan.pop or g >= plan.runs:
            raise RuntimeError(
                f"the search asked for {len(X)} points in call {g + 1}; the plan is {plan.runs} x {plan.pop}"
            )
        ev = evaluate(sc, X, (metric,), seeds, book=book, offset=g * plan.pop, batch=g, **run)
        searched.append(ev)
        if book is not None:
            book.generation = g + 1
            book.report()
        return ev.mean[:, 0]

    search = de_search(objective, bounds, budget, seed=sc.simulation.seed)
    reference = evaluate(sc, plan.reference, (metric,), seeds, book=book, offset=S, batch=plan.runs, **run)
    return WorstCase(metric, names, bounds, search, searched, reference, plan.n_corners, seeds, plan.n_random)


def certificate_at(sc: Scenario, x: np.ndarray, n: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Whether synth-gain's LMI certificate of the scenario's K covers the truth at box point ``x``.

    The cover is fitted as synth-gain fits it (``I~`` samples with the truth at the nominal plant, the
    estimate uniform in the prior's ranges); at ``x`` the same estimates give other ``I~``. The certificate
    covers ``x`` when every one of them is inside the cover (max ``||F||`` <= 1) and LMI (15) certifies K
    over the cover. Beside it, the poles of ``A + B(I~) K`` at ``x`` (the linearised error dynamics).
    """
    from robustrack.control import gain

    if sc.spec().form != "paper":  # as synth-gain: an arm section's K is designed and certified as a chain's
        return _chain_certificate_at(sc, x, n, seed)
    K = np.asarray(sc.controller.K, dtype=float)
    nominal = uncertainty.at_scenario(sc, sc.uncertain_nominal())
    cover = gain.fit_cover(gain.sample_uncertainty(nominal, n, seed).I_tilde, check=False)
    cert = gain.certify(K, cover, bisect=False)
    at_x = gain.sample_uncertainty(uncertainty.at_scenario(sc, x), n, seed)
    bound, _ = gain._cover_stats(at_x.I_tilde, cover.B0, cover.D, cover.E)
    poles = gain.pole_stats(gain.pole_cloud(K, at_x.I_tilde), K)
    inside = bound <= 1.0 + 1e-9
    return {
        "cover_method": cover.method,
        "cover_bound_at_worst": bound,
        "inside_cover": bool(inside),
        "lmi_feasible": bool(cert["feasible"]),
        "lmi_margin": cert["margin"],
        "covered": bool(inside and cert["feasible"]),
        "poles_at_worst": {k: poles[k] for k in ("max_real", "fastest", "min_damping", "stable_fraction")},
        "samples": n,
    }


def _chain_certificate_at(sc: Scenario, x: np.ndarray, n: int, seed: int) -> dict[str, Any]:
    """An arm section's certificate at box point ``x``: synth-gain's polytopic LMI for an arm
    (:func:`robustrack.control.gain.certify_polytopic`) over ``I~`` samples with the truth at ``x``, the estimates in
    the prior's box, joints 2..n over the path's ranges; and the poles of ``A + B(I~) K`` there."""
    from robustrack.control import gain

    K = np.asarray(sc.controller.K, dtype=float)
    center, half = gain.estimate_box(sc)
    truth = uncertainty.true_params_at(sc, np.atleast_2d(x))[0]
    ranges = gain.path_joint_ranges(sc)
    task = build.arm_model(sc).task
    s = gain.sample_chain_uncertainty(
        sc.spec().chain(), task, ranges, n, seed, hat_center=center, hat_half=half, true_params=truth
    )
    cert = gain.certify_polytopic(K, s.I_tilde, bisect=False)
    poles = gain.pole_stats(gain.pole_cloud(K, s.I_tilde), K)
    return {
        "method": "polytopic LMI over the samples at the worst case (synth-gain's certificate for an arm)",
        "lmi_feasible": bool(cert["feasible"]),
        "lmi_margin": cert["margin"],
        "covered": bool(cert["feasible"]),
        "poles_at_worst": {k: poles[k] for k in ("max_real", "fastest", "min_damping", "stable_fraction")},
        "samples": n,
    }


def worst_case_report(wc: WorstCase) -> dict[str, Any]:
    """The search and its comparisons as JSON (values seed-averaged; a failed point's value is null, 'failed')."""

    def point(x: np.ndarray, v: float) -> dict[str, Any]:
        failed = not np.isfinite(v) or v >= FAILED_VALUE
        return {
            "parameters": {n: float(val) for n, val in zip(wc.names, x, strict=True)},
            "metric": None if failed else float(v),
            "failed": bool(failed),
        }

    rand = wc.values("random")
    corner = wc.values("corners")
    h = wc.search.history
    found = {
        "search": (wc.search.x, wc.search.value),
        "nominal": (wc.points("nominal")[0], float(wc.values("nominal")[0])),
        "random": (wc.points("random")[int(np.argmax(rand))], float(rand.max())),
    }
    if corner.size:
        found["corners"] = (wc.points("corners")[int(np.argmax(corner))], float(corner.max()))
    source = max(found, key=lambda k: min(found[k][1], FAILED_VALUE))
    out: dict[str, Any] = {
        "metric": wc.metric,
        "parameters": list(wc.names),
        "bounds": wc.bounds.tolist(),
        "seeds": wc.searched[0].seeds.tolist(),
        "worst": {**point(*found[source]), "found_by": source},
        "search": {
            **point(*found["search"]),
            "method": "scipy.optimize.differential_evolution (best1bin, vectorized, updating='deferred')",
            "population": wc.search.popsize,
            "generations": len(h["generation"]),
            "points": wc.search.evaluations,
            "closed_loop_trials": wc.search.evaluations * wc.seeds,
            "wall_time_s": float(sum(e.wall_time_s for e in wc.searched)),
        },
        "random": {
            **point(*found["random"]),
            "points": int(rand.size),
            "running_max": np.maximum.accumulate(np.where(np.isfinite(rand), rand, FAILED_VALUE)).tolist(),
        },
        "corners": {**point(*found["corners"]), "points": int(corner.size)} if corner.size else None,
        "nominal": point(*found["nominal"]),
        "history": dict(h),
    }
    out["search_beats_random"] = bool(wc.search.value > rand.max())
    return out


def worst_case_empty(sc: Scenario, plan: WorstCasePlan, metric: str, seeds: int, attrs: dict[str, Any]) -> Any:
    """The study's store before any point has run: every point's place and source, results NaN."""
    import xarray as xr

    k = len(uncertainty.names(sc))
    X = np.full((plan.points, k), np.nan)
    data, coords = evaluation_vars(sc, _empty_evaluation(X, (metric,), sc.simulation.seed + np.arange(seeds)))
    data["true_params"][1][:] = np.nan
    data["point_status"] = _status_var(plan.points)
    sources = np.asarray(plan.sources(), dtype=object)
    coords["source"] = (("point",), sources, {"long_name": "what evaluated the point"})
    G = plan.runs
    data["history_best"] = (("generation",), np.full(G, np.nan), {"long_name": f"best {metric} so far"})
    data["history_best_x"] = (("generation", "param"), np.full((G, k), np.nan), {"long_name": "best point so far"})
    data["history_evaluations"] = (("generation",), np.zeros(G, np.int64), {"long_name": "points so far"})
    data["worst_x"] = (("param",), np.full(k, np.nan), {"long_name": f"the point that maximises {metric}"})
    coords["generation"] = np.arange(G)
    return xr.Dataset(data, coords=coords, attrs={**attrs, "metric": metric, "complete": False})


def worst_case_finish(st: Any, wc: WorstCase, report_json: str) -> None:
    """Write the search's history and result into the study's store and mark it complete."""
    h = wc.search.history
    n = len(h["best"])
    G = st.arrays["history_best"].shape[0]
    best = np.full(G, np.nan)
    best[:n] = h["best"]
    best_x = np.full((G, len(wc.names)), np.nan)
    best_x[:n] = np.asarray(h["best_x"])
    evals = np.zeros(G, np.int64)
    evals[:n] = h["evaluations"]
    st.put("history_best", best)
    st.put("history_best_x", best_x)
    st.put("history_evaluations", evals)
    st.put("worst_x", wc.search.x)
    st.finish(search_best_value=wc.search.value, report_json=report_json)
