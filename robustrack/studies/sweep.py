"""Studies over many scenarios: sweep files, designs, per-point seeds and scenarios, tasks, and their run.

A sweep file (YAML, validated like a scenario; docs/sweeps.md) names a base
scenario, the trials per point, a seed, a design and axes. An axis sets one
scenario field (``path``, a dotted path such as ``sensors.position.std_m``)
or several together (``paths``), to listed ``values`` or over a ``range``.
Designs: ``grid`` (every combination), ``zip`` (the i-th value of every
axis), and ``sobol``, ``lhs`` and ``random`` (``points`` samples of the
range axes from ``scipy.stats.qmc``, crossed with the values axes).

Every point's scenario is built and validated before anything runs. Point
``i`` gets the seed ``SeedSequence(seed).spawn(n)[i]`` (as a 62-bit integer,
recorded in the store), so it re-runs alone with ``robustrack run`` and the
same numbers (:func:`point_scenario`; ``robustrack sweep FILE --point i``).

Points whose scenarios differ only in per-trial numbers
(:func:`robustrack.sim.system.batch_key`) are packed into the same tasks, each
at most ``task_trial_steps`` trial-steps, so a sweep runs as large batches
as one big run would. Tasks go to any ``concurrent.futures`` executor
(:mod:`robustrack.sim.executor`: Dask by default); workers return numbers, and
only this process writes the store (:mod:`robustrack.io.store`).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, ValidationError, model_validator

from robustrack.config import build
from robustrack.config.scenario import (
    MAX_TRIALS,
    SEED_LIMIT,
    Scenario,
    ScenarioError,
    did_you_mean,
    load_scenario,
    merge_overrides,
    name_problem,
    parse_yaml,
    read_text,
    resolve_path,
    validate_scenario,
    wrong_kind,
)
from robustrack.core import interrupt

__all__ = [
    "SWEEP_FORMAT",
    "Axis",
    "Point",
    "Range",
    "ResolvedSweep",
    "SweepSpec",
    "Task",
    "load_sweep",
    "make_tasks",
    "open_for_run",
    "open_store",
    "point_scenario",
    "point_yaml",
    "run_sweep",
    "run_task",
]

SWEEP_FORMAT = 1
Scalar = StrictBool | StrictInt | StrictFloat | str
Value = Scalar | list[Scalar]
#: spawn_key of the design's own random stream (the points' seeds use spawn keys 0 .. n - 1).
DESIGN_STREAM = 1 << 31
SAMPLED = ("sobol", "lhs", "random")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Range(_Model):
    """``num`` values from ``start`` to ``stop`` (both included), evenly spaced or log-spaced."""

    start: float = Field(description="first value")
    stop: float = Field(description="last value")
    num: Annotated[int, Field(ge=2, le=100_000)] = Field(5, description="number of values (grid and zip designs)")
    scale: Literal["linear", "log"] = Field("linear", description="'log': evenly spaced in log(value)")

    @model_validator(mode="after")
    def _positive_for_log(self) -> Range:
        if self.scale == "log" and (self.start <= 0 or self.stop <= 0):
            raise ValueError("a log range needs start > 0 and stop > 0")
        return self

    def values(self) -> list[float]:
        if self.scale == "log":
            return [float(v) for v in np.geomspace(self.start, self.stop, self.num)]
        return [float(v) for v in np.linspace(self.start, self.stop, self.num)]

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """Values for samples ``u`` in [0, 1)."""
        if self.scale == "log":
            return np.exp(math.log(self.start) + u * (math.log(self.stop) - math.log(self.start)))
        return self.start + u * (self.stop - self.start)


class Axis(_Model):
    """One swept quantity: a coordinate of the results, and the scenario field(s) it sets."""

    name: str | None = Field(None, description="the coordinate's name (default: path)")
    path: str | None = Field(
        None, description="dotted scenario path set to the axis value, e.g. sensors.position.std_m"
    )
    paths: dict[str, list[Value] | float] | None = Field(
        None,
        description="several fields set together: per field a list (one entry per value) or a number (the "
        "field is that number times the axis value)",
    )
    values: list[Value] | None = Field(None, description="the axis values")
    range: Range | None = Field(None, description="the axis values as a range (sampled by sobol, lhs, random)")

    @model_validator(mode="after")
    def _one_source(self) -> Axis:
        if (self.values is None) == (self.range is None):
            raise ValueError("give exactly one of 'values' or 'range'")
        if (self.path is None) == (self.paths is None):
            raise ValueError("give exactly one of 'path' (one field) or 'paths' (several fields set together)")
        if self.paths is not None and self.name is None:
            raise ValueError("an axis with 'paths' needs a 'name'")
        if self.values is not None and len(self.values) == 0:
            raise ValueError("'values' is empty")
        for p, setting in (self.paths or {}).items():
            if isinstance(setting, list) and self.values is None:
                raise ValueError(f"paths.{p}: a range axis sets its fields by a multiplier, not a list")
            if isinstance(setting, list) and len(setting) != len(self.values or []):
                raise ValueError(f"paths.{p}: {len(setting)} entries for {len(self.values or [])} values")
            numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.values or [])
            if not isinstance(setting, list) and self.values is not None and not numeric:
                raise ValueError(f"paths.{p}: a multiplier needs numeric axis values")
        return self

    @property
    def label(self) -> str:
        return self.name or str(self.path)

    def targets(self) -> list[str]:
        return [self.path] if self.path is not None else list(self.paths or {})

    def settings(self, value: Any, index: int | None) -> dict[str, Any]:
        """The scenario fields this axis sets at ``value`` (``index`` into ``values``; None for sampled values)."""
        if self.path is not None:
            return {self.path: value}
        out = {}
        for p, setting in (self.paths or {}).items():
            out[p] = setting[index] if isinstance(setting, list) else setting * value
        return out


class SweepSpec(_Model):
    """A sweep file."""

    base: str | None = Field(None, description="base scenario file (relative to the sweep file); none: the paper's")
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="changes to the base: dotted paths (sensors.joint.enabled: false) or nested sections",
    )
    trials: Annotated[int, Field(ge=1, le=MAX_TRIALS)] = Field(20, description="Monte Carlo trials per point")
    seed: Annotated[int, Field(ge=0, lt=SEED_LIMIT)] = Field(0, description="seed of the point seeds and the design")
    seeds: Literal["per_point", "common"] = Field(
        "per_point",
        description="'per_point': each point its own seed, from SeedSequence(seed).spawn; 'common': every point "
        "the trial seeds seed .. seed + trials - 1 (common random numbers, as worst-case and sensitivity use: the "
        "points differ by their settings only, not by their noise)",
    )
    design: Literal["grid", "zip", "sobol", "lhs", "random"] = Field("grid", description="how axes combine")
    points: Annotated[int, Field(ge=1, le=1_000_000)] | None = Field(
        None, description="samples of the range axes (sobol, lhs, random; sobol wants a power of two)"
    )
    axes: list[Axis] = Field(min_length=1, max_length=32, description="the swept quantities")
    task_trial_steps: Annotated[int, Field(ge=1000, le=10**10)] = Field(
        2_000_000, description="largest task, in trials x steps (a task is one batched run on one worker)"
    )
    task_trials: Annotated[int, Field(ge=1, le=100_000)] = Field(
        1024, description="most trials in one task (bounds a worker's memory)"
    )

    @model_validator(mode="after")
    def _design(self) -> SweepSpec:
        names = [a.label for a in self.axes]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"axes: the names {sorted(dup)} are given twice")
        if self.design in SAMPLED:
            if self.points is None:
                raise ValueError(f"design '{self.design}' needs 'points', the number of samples")
            if not any(a.range is not None for a in self.axes):
                raise ValueError(f"design '{self.design}' samples range axes: give at least one axis a 'range'")
        elif self.points is not None:
            raise ValueError(f"'points' is for the sampled designs (sobol, lhs, random), not '{self.design}'")
        if self.design == "zip":
            lengths = {a.label: len(_axis_values(a)) for a in self.axes}
            if len(set(lengths.values())) > 1:
                raise ValueError(f"design 'zip' needs axes of equal length, got {lengths}")
        return self


def _axis_values(axis: Axis) -> list[Any]:
    return list(axis.values) if axis.values is not None else axis.range.values()  # type: ignore[union-attr]


@dataclass(frozen=True)
class Point:
    """One point of a sweep: its coordinates, the fields they set, its seed and its validated scenario."""

    index: int
    coords: dict[str, Any]
    settings: dict[str, Any]
    seed: int
    scenario: Scenario


@dataclass(frozen=True)
class ResolvedSweep:
    """A loaded sweep: the spec, the base scenario, every point, and a fingerprint of all of it."""

    spec: SweepSpec
    source: str
    text: str
    base: Scenario
    points: list[Point]
    fingerprint: str

    @property
    def axis_names(self) -> list[str]:
        return [a.label for a in self.spec.axes]

    @property
    def trial_steps(self) -> int:
        return sum(p.scenario.simulation.trials * p.scenario.simulation.n_steps for p in self.points)


# --- paths into a scenario ------------------------------------------------------------------------------------


def check_path(path: str) -> str | None:
    """None when ``path`` names a scenario field (tuple elements by index, 'plant.q0_rad.1'), else why not."""
    return resolve_path(path)[1]


# --- loading ----------------------------------------------------------------------------------------------


def load_sweep(path: str | Path) -> ResolvedSweep:
    """Load, validate and expand a sweep file into its points, or raise ScenarioError (naming axis or point)."""
    path = Path(path)
    source = str(path)
    text = read_text(path)
    data = parse_yaml(text, source)
    if not isinstance(data, dict):
        raise ScenarioError(source, [("", "the top level must be a mapping (base, trials, seed, design, axes)")])
    other = wrong_kind(data, source, "sweep")
    if other is not None:
        raise ScenarioError(source, [("", other)])
    try:
        spec = SweepSpec.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(source, _problems(exc)) from None
    return resolve(spec, source, text, path.parent)


def _problems(exc: ValidationError) -> list[tuple[str, str]]:
    out = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"] if not str(p).startswith("function-"))
        msg = name_problem(SweepSpec, err, "docs/sweeps.md") or err["msg"].removeprefix("Value error, ")
        out.append((loc, msg))
    return out


def resolve(spec: SweepSpec, source: str, text: str, base_dir: Path) -> ResolvedSweep:
    """The points of ``spec`` (every scenario validated), their seeds and the sweep's fingerprint."""
    problems = []
    for i, axis in enumerate(spec.axes):
        for p in axis.targets():
            why = check_path(p)
            if why is not None:
                problems.append((f"axes.{i}.{'path' if axis.path else 'paths'}", f"'{p}': {why}"))
    for key in spec.overrides:
        sections = Scenario.model_fields
        why = (
            check_path(key)
            if "." in key
            else (None if key in sections else f"no section '{key}'{did_you_mean(key, sections)}")
        )
        if why is not None:
            problems.append((f"overrides.{key}", why))
    if problems:
        raise ScenarioError(source, problems)
    base_path = None if spec.base is None else (base_dir / spec.base)
    base = load_scenario(base_path)
    base_data = merge_overrides(base.model_dump(mode="json"), spec.overrides, f"{source}: overrides")
    base = _validated(base_data, source, "overrides", base_dir)
    combos = list(_design(spec))
    seeds = point_seeds(spec.seed, len(combos), spec.trials) if spec.seeds == "per_point" else [spec.seed] * len(combos)
    points = []
    for i, (coords, settings) in enumerate(combos):
        data = merge_overrides(base_data, settings, f"{source}: point {i}")
        data["simulation"] = {**data.get("simulation", {}), "trials": spec.trials, "seed": seeds[i]}
        label = ", ".join(f"{k} = {_show(v)}" for k, v in coords.items())
        points.append(Point(i, coords, settings, seeds[i], _validated(data, source, f"point {i} ({label})", base_dir)))
    resolved_json = json.dumps(
        {
            "format": SWEEP_FORMAT,
            # A per-point sweep's fingerprint as before 'seeds' existed: its stores resume.
            "spec": spec.model_dump(mode="json", exclude={"seeds"} if spec.seeds == "per_point" else None),
            "base": base.stable_dump(),  # the fields added since at their defaults left out: stores resume
        },
        sort_keys=True,
    )
    fingerprint = hashlib.sha256(resolved_json.encode()).hexdigest()
    return ResolvedSweep(spec, source, text, base, points, fingerprint)


def _show(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _validated(data: dict[str, Any], source: str, what: str, base_dir: Path) -> Scenario:
    try:
        return validate_scenario(data, source=f"{source}: {what}", base_dir=base_dir)
    except ScenarioError as exc:
        raise ScenarioError(source, [(f"{what}: {f}" if f else what, r) for f, r in exc.problems]) from None


def point_seeds(seed: int, n: int, trials: int) -> list[int]:
    """Point i's base seed: ``SeedSequence(seed).spawn(n)[i]`` as a 62-bit integer (its trials add 0 .. T-1)."""
    del trials  # 62 bits leave room for any trial count below 2^62
    children = np.random.SeedSequence(seed).spawn(n)
    return [int(c.generate_state(1, dtype=np.uint64)[0] >> np.uint64(2)) for c in children]


def _design(spec: SweepSpec) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    """(coordinates, settings) of every point, in order."""
    listed = [a for a in spec.axes if spec.design not in SAMPLED or a.range is None]
    sampled = [a for a in spec.axes if spec.design in SAMPLED and a.range is not None]
    listed_values = [[(v, i) for i, v in enumerate(_axis_values(a))] for a in listed]
    pairing = zip(*listed_values, strict=True) if spec.design == "zip" else itertools.product(*listed_values)
    combos = list(pairing)
    samples = _samples(spec, sampled) if sampled else [()]
    for combo in combos:
        for sample in samples:
            coords, settings = {}, {}
            for axis, (value, index) in zip(listed, combo, strict=True):
                coords[axis.label] = value
                settings.update(axis.settings(value, index))
            for axis, value in zip(sampled, sample, strict=True):
                coords[axis.label] = value
                settings.update(axis.settings(value, None))
            yield {a.label: coords[a.label] for a in spec.axes}, settings


def _samples(spec: SweepSpec, axes: list[Axis]) -> list[tuple[float, ...]]:
    from scipy.stats import qmc

    n, d = int(spec.points or 1), len(axes)
    rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(DESIGN_STREAM,)))
    if spec.design == "sobol":
        sampler = qmc.Sobol(d, scramble=True, seed=rng)
        m = int(math.log2(n))
        u = sampler.random_base2(m) if 2**m == n else sampler.random(n)
    elif spec.design == "lhs":
        u = qmc.LatinHypercube(d, seed=rng).random(n)
    else:
        u = rng.random((n, d))
    cols = [a.range.from_unit(u[:, j]) for j, a in enumerate(axes)]  # type: ignore[union-attr]
    return [tuple(float(c[i]) for c in cols) for i in range(n)]


def point_yaml(resolved: ResolvedSweep, index: int) -> str:
    """Point ``index``'s scenario as YAML under a comment naming the sweep file, the point and its axis values."""
    p = resolved.points[index]
    coords = ", ".join(f"{k} = {_show(v)}" for k, v in p.coords.items())
    head = (
        f"# robustrack sweep {resolved.source}, point {index} (of {len(resolved.points)}, from 0): {coords}\n"
        f"# (seed {p.seed}, {p.scenario.simulation.trials} trials); robustrack run on this file gives the point's "
        "numbers in the sweep's store\n"
    )
    return head + p.scenario.to_yaml()


def point_scenario(source: str | Path, index: int) -> Scenario:
    """The scenario of point ``index`` of a sweep file or store (``robustrack run`` on it gives its numbers)."""
    path = Path(source)
    if path.is_dir():
        from robustrack.io import store

        text, sweep_source = store.sweep_text(path)
        resolved = resolve(
            SweepSpec.model_validate(yaml.safe_load(text)), sweep_source, text, Path(sweep_source).parent
        )
    else:
        resolved = load_sweep(path)
    if not 0 <= index < len(resolved.points):
        raise ScenarioError(str(source), [("", f"point {index} does not exist (0 .. {len(resolved.points) - 1})")])
    return resolved.points[index].scenario


# --- tasks ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    """One batched run on one worker: blocks (point, first trial, end trial) and their scenarios."""

    blocks: tuple[tuple[int, int, int], ...]
    scenarios: tuple[Scenario, ...]

    @property
    def trial_steps(self) -> int:
        return sum(s.simulation.trials * s.simulation.n_steps for s in self.scenarios)


#: Tasks are not split below this many trials to balance workers: numpy's cost per trial-step rises below it.
MIN_SPLIT_TRIALS = 64


def make_tasks(resolved: ResolvedSweep, todo: list[int], workers: int = 1, powers_of_two: bool = False) -> list[Task]:
    """Tasks for the points ``todo``: points of one batch key packed together, each task bounded in size.

    A group of points with one :func:`robustrack.sim.system.batch_key` is cut into tasks of equal size, at most
    ``task_trial_steps`` trial-steps and ``task_trials`` trials; then, while there are fewer than two tasks
    per worker, the largest are cut further (not below :data:`MIN_SPLIT_TRIALS` trials), so that the
    workers finish together. ``powers_of_two`` (the JAX backend, which pads a batch to a power of two):
    tasks of a power of two trials, so that none is computed only to be thrown away.
    """
    if not todo:
        return []
    if powers_of_two:
        return _power_of_two_tasks(resolved, todo, workers)
    from robustrack.sim.system import batch_key

    spec = resolved.spec
    groups: dict[str, list[Point]] = {}
    for i in todo:
        p = resolved.points[i]
        groups.setdefault(batch_key(p.scenario), []).append(p)
    cuts = {}
    for key, points in groups.items():
        steps = max(1, points[0].scenario.simulation.n_steps)
        per_task = max(1, min(spec.task_trials, spec.task_trial_steps // steps))
        cuts[key] = max(1, math.ceil(len(points) * spec.trials / per_task))
    while sum(cuts.values()) < 2 * workers:
        key = max(cuts, key=lambda k: len(groups[k]) * spec.trials / cuts[k])
        if len(groups[key]) * spec.trials / (cuts[key] + 1) < MIN_SPLIT_TRIALS:
            break
        cuts[key] += 1
    tasks = []
    for key, points in groups.items():
        tasks += _cut(points, spec.trials, math.ceil(len(points) * spec.trials / cuts[key]))
    return tasks


def _power_of_two_tasks(resolved: ResolvedSweep, todo: list[int], workers: int) -> list[Task]:
    from robustrack.sim.system import batch_key

    spec = resolved.spec
    groups: dict[str, list[Point]] = {}
    for i in todo:
        groups.setdefault(batch_key(resolved.points[i].scenario), []).append(resolved.points[i])
    per: dict[str, int] = {}
    for key, points in groups.items():
        bound = max(1, min(spec.task_trials, spec.task_trial_steps // max(1, points[0].scenario.simulation.n_steps)))
        per[key] = 1 << (bound.bit_length() - 1)

    def count() -> int:
        return sum(math.ceil(len(groups[k]) * spec.trials / per[k]) for k in groups)

    while count() < 2 * workers:
        key = max(per, key=lambda k: per[k])
        if per[key] // 2 < MIN_SPLIT_TRIALS:
            break
        per[key] //= 2
    return [t for key, points in groups.items() for t in _cut(points, spec.trials, per[key])]


def _cut(points: list[Point], trials: int, per_task: int) -> list[Task]:
    """The trials of ``points`` in order, ``per_task`` at a time (a point may straddle two tasks)."""
    tasks = []
    blocks: list[tuple[int, int, int]] = []
    scenarios: list[Scenario] = []
    room = per_task
    for p in points:
        a = 0
        while a < trials:
            b = min(trials, a + room)
            blocks.append((p.index, a, b))
            scenarios.append(p.scenario.with_overrides(simulation={"trials": b - a, "seed": p.seed + a}))
            room -= b - a
            a = b
            if room == 0:
                tasks.append(Task(tuple(blocks), tuple(scenarios)))
                blocks, scenarios, room = [], [], per_task
    if blocks:
        tasks.append(Task(tuple(blocks), tuple(scenarios)))
    return tasks


@dataclass
class TaskResult:
    """What a worker returns for a task: each block's per-trial results and the task's wall time."""

    blocks: tuple[tuple[int, int, int], ...]
    results: list[Any]
    wall_time_s: float
    worker: str = ""
    compile_s: float = 0.0  # JAX start-up and compilation within wall_time_s


class TaskStoppedError(RuntimeError):
    """A task stopped because its client was interrupted (raised on the worker, never stored)."""


def run_task(
    task: Task,
    backend: str = "numpy",
    log_dir: str | None = None,
    fault: dict[str, Any] | None = None,
    stop_event: str | None = None,
) -> TaskResult:
    """Run one task on a worker (no store access): the batch, then per-block results.

    ``log_dir``: also write each block's HDF5 log there (``point_00012_trials_0-31.h5``).
    ``stop_event``: the name of a ``distributed.Event`` whose setting stops the task at its next step.
    ``fault`` (tests): ``{"kill_worker_at_point": i}`` ends the worker process when the task holds point i.
    """
    from robustrack.sim import executor, runner

    if fault and fault.get("kill_worker_at_point") in {b[0] for b in task.blocks}:
        os._exit(3)  # a worker dying mid-task, as from the out-of-memory killer
    end_watch = executor.watch_stop_event(stop_event)
    try:
        with _block_logs(task, log_dir) as sinks:
            results, wall, compile_s = runner.metrics_batch(list(task.scenarios), backend=backend, sinks=sinks)
            for sink, (res, sc) in zip(sinks, zip(results, task.scenarios, strict=True), strict=False):
                sink.finish(res, sc)
    except interrupt.Interrupted:
        if stop_event is None:
            raise
        raise TaskStoppedError("stopped: the sweep was interrupted") from None  # an Exception, as Dask expects
    finally:
        end_watch()
        if stop_event is not None:
            interrupt.clear()
    return TaskResult(task.blocks, results, wall, f"{os.uname().nodename}:{os.getpid()}", compile_s)


class _BlockLog:
    """A sink that writes the columns of one block of a batch to that block's HDF5 log."""

    def __init__(self, writer: Any, trials: slice) -> None:
        self.writer, self.trials = writer, trials

    @property
    def stride(self) -> int:
        """The records it reads: every ``log_every``-th (:class:`robustrack.sim.driver.Sink`)."""
        return int(self.writer.stride)

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        from robustrack.loop.closed_loop import SHARED_RECORDS

        keep = ("t", "k", *SHARED_RECORDS)
        self.writer(start, {k: v if k in keep else v[:, self.trials] for k, v in chunk.items()})

    def finish(self, res: Any, sc: Scenario) -> None:
        status = [
            "ok" if f == 0 else f"failure code {int(f)} at t = {t:.2f} s"
            for f, t in zip(res.failure, res.failure_time_s, strict=True)
        ]
        metrics = {k: [None if not np.isfinite(x) else float(x) for x in v] for k, v in res.metrics.items()}
        self.writer.finish(
            true_params=res.true_params,
            failure=res.failure,
            failure_step=np.where(
                np.isfinite(res.failure_time_s), np.round(res.failure_time_s / sc.simulation.dt_s), -1
            ).astype(np.int64),
            status=status,
            metrics={"per_trial_arrays": metrics},
        )


class _block_logs:  # noqa: N801 - a context manager used like a function
    def __init__(self, task: Task, log_dir: str | None) -> None:
        self.task, self.log_dir = task, log_dir
        self.writers: list[Any] = []

    def __enter__(self) -> tuple[_BlockLog, ...]:
        if self.log_dir is None:
            return ()
        from robustrack.sim.runner import log_writer

        sinks, a = [], 0
        for (point, lo, hi), sc in zip(self.task.blocks, self.task.scenarios, strict=True):
            path = Path(self.log_dir) / f"point_{point:05d}_trials_{lo}-{hi - 1}.h5"
            w = log_writer(sc, path, build.layout(sc), f"sweep point {point}", "sweep")
            self.writers.append(w.__enter__())
            sinks.append(_BlockLog(w, slice(a, a + sc.simulation.trials)))
            a += sc.simulation.trials
        return tuple(sinks)

    def __exit__(self, *exc: Any) -> None:
        # An interrupted or failed task's logs are not complete: each writer removes its .partial.
        for w in self.writers:
            w.__exit__(*exc)


# --- the run ----------------------------------------------------------------------------------------------


@dataclass
class SweepProgress:
    """Counts for the progress display."""

    points_total: int
    points_done: int = 0
    trial_steps_total: int = 0
    trial_steps_done: int = 0
    trials_done: int = 0
    failed_points: list[int] = field(default_factory=list)
    #: Per finished task: (worker, wall time [s], JAX start-up and compilation [s], trials).
    tasks: list[tuple[str, float, float, int]] = field(default_factory=list)
    #: Trial-steps of each task of this run, in the order they were handed out (robustrack.sim.eta.ScheduleEta).
    task_steps: list[int] = field(default_factory=list)
    #: Per finished task, in the order they finished: (its index in task_steps, its worker's busy time [s]).
    finished: list[tuple[int, float]] = field(default_factory=list)


def open_for_run(
    resolved: ResolvedSweep, store_path: Path, force: bool = False, command: str = "", backend: str = "numpy"
) -> Any:
    """The store at ``store_path`` opened (created, or resumed) and locked for ``resolved``.

    A store of another sweep or robustrack version is refused unless ``force``; a path that is not a
    robustrack store is never replaced (:class:`robustrack.io.store.StoreError`).
    """
    from robustrack.io import store

    return store.open_for(store_path, resolved, force=force, command=command, backend=backend)


def discard_if_empty(st: Any) -> None:
    """Remove the store of :func:`open_for_run` if no point is done in it (its engine never started)."""
    import shutil

    if not st.done_points():
        shutil.rmtree(st.path, ignore_errors=True)


def run_sweep(
    resolved: ResolvedSweep,
    store_path: Path | Any,
    executor: Executor | None,
    *,
    force: bool = False,
    backend: str = "numpy",
    log_dir: Path | None = None,
    progress: Callable[[SweepProgress], None] | None = None,
    fault: dict[str, Any] | None = None,
    command: str = "",
    workers: int = 1,
    stop_event: str | None = None,
) -> SweepProgress:
    """Run every point of ``resolved`` not yet done in the store; write results as tasks finish.

    ``store_path``: a path, or a store from :func:`open_for_run`. Resumable: points already done are
    skipped (``executor`` may be None when none is left); ``workers`` sizes the tasks so that each worker
    gets at least two. A task that raises, or whose worker dies
    repeatedly (Dask's ``allowed-failures``), marks its points failed and the sweep goes on.
    Interruptible: the results of finished tasks are kept.
    """
    st = (
        store_path
        if hasattr(store_path, "done_points")
        else open_for_run(resolved, Path(store_path), force, command, backend)
    )
    with st:
        todo = [p.index for p in resolved.points if p.index not in st.done_points()]
        tasks = make_tasks(resolved, todo, workers, powers_of_two=backend == "jax")
        prog = SweepProgress(
            points_total=len(resolved.points),
            points_done=len(resolved.points) - len(todo),
            trial_steps_total=resolved.trial_steps,
            trial_steps_done=resolved.trial_steps - sum(t.trial_steps for t in tasks),
            task_steps=[t.trial_steps for t in tasks],
        )
        if progress is not None:
            progress(prog)
        if tasks and executor is None:
            raise ValueError("run_sweep: points are left to compute but no executor was given")
        remaining = {i: resolved.spec.trials for i in todo}
        args = (backend, None if log_dir is None else str(log_dir), fault, stop_event)
        _run_tasks(st, tasks, executor, args, remaining, prog, progress)
    return prog


def _run_tasks(
    st: Any,
    tasks: list[Task],
    executor: Executor | None,
    args: tuple[Any, ...],
    remaining: dict[int, int],
    prog: SweepProgress,
    progress: Callable[[SweepProgress], None] | None,
) -> None:
    """Submit every task (``run_task(task, *args)``), write each result to the store as it finishes."""
    errors: dict[int, str] = {}
    pending: dict[Future[Any], tuple[int, Task]] = {}
    try:
        for i, task in enumerate(tasks):
            interrupt.checkpoint()
            pending[executor.submit(run_task, task, *args)] = (i, task)  # type: ignore[union-attr]
        while pending:
            done, _ = wait(list(pending), timeout=0.1, return_when=FIRST_COMPLETED)
            interrupt.checkpoint()
            for fut in done:
                i, task = pending.pop(fut)
                prog.finished.append((i, _collect(st, fut, task, remaining, errors, prog)))
                if progress is not None:
                    progress(prog)
    finally:
        for fut in pending:
            fut.cancel()


def _collect(
    st: Any, fut: Future[Any], task: Task, remaining: dict[int, int], errors: dict[int, str], prog: SweepProgress
) -> float:
    """Write one finished task's results (or its failure), close the points it completes; its busy time [s].

    The busy time is the worker's wall time for the task less JAX's start-up and compilation (0 for a failed
    task): what the task's work costs, for the time-left estimate.
    """
    try:
        result: TaskResult = fut.result()
    except Exception as exc:  # the task raised, or its worker died too often (KilledWorker)
        reason = _failure_text(exc)
        for point, _, _ in task.blocks:
            errors[point] = reason
        result = None  # type: ignore[assignment]
    trials = sum(b - a for _, a, b in task.blocks)
    if result is not None:
        prog.tasks.append((result.worker, result.wall_time_s, result.compile_s, trials))
    for k, (point, a, b) in enumerate(task.blocks):
        if result is not None:
            st.write_block(point, a, b, result.results[k], result.wall_time_s * (b - a) / trials)
        remaining[point] -= b - a
        prog.trial_steps_done += (b - a) * task.scenarios[k].simulation.n_steps
        prog.trials_done += b - a
        if remaining[point] == 0:
            if point in errors:
                st.finish_point(point, failed=errors[point])
                prog.failed_points.append(point)
            else:
                st.finish_point(point)
            prog.points_done += 1
    return 0.0 if result is None else result.wall_time_s - result.compile_s


def _failure_text(exc: BaseException) -> str:
    name = type(exc).__name__
    if name == "KilledWorker":
        return "its task killed the worker process repeatedly (out of memory?); Dask gave up on it"
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{name}: {text}"[:500]


def open_store(path: str | Path, grid: bool = False) -> Any:
    """A sweep's results as an xarray Dataset (lazily, from its Zarr store).

    ``grid``: for a grid design, one dimension per axis instead of ``point`` (e.g. ``std_m x sensor_group x
    trial``). Any Zarr reader gets the same arrays: ``xarray.open_zarr(path)``.
    """
    from robustrack.io import store

    return store.open_dataset(Path(path), grid=grid)
