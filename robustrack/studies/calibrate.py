"""The parameters' random walk that makes the filter's NEES consistent over sampled truths (docs/filter.md).

One knob: a common factor ``scale`` on the scenario's random-walk variances per step (with none, 1e-12 per
step each is the unit). The NEES of the trials' states, with each trial's truth drawn from the filter's prior
(or the scenario's uncertainty box), falls as the walk grows: a larger walk keeps the covariance wider. The
search brackets the factor at which the run's NEES mean crosses its expectation ``n`` (the estimated states)
by decades, then bisects it in log scale until the mean is within a quarter of the band's half-width of ``n``
(well inside its 95 % band, not on its edge) or the budget is spent.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from robustrack.config import build
from robustrack.config.scenario import Scenario
from robustrack.sim import runner

#: The walk each parameter gets per unit of ``scale`` when the scenario has none [unit^2 per step].
UNIT_VAR = 1e-12
#: The factors the bracket may reach, below and above the scenario's own walk.
SCALE_MIN, SCALE_MAX = 1e-4, 1e6


@dataclass(frozen=True)
class Point:
    """One closed-loop run at a walk ``scale``: its NEES mean, the fraction of its steps whose trial-averaged
    NEES is in the band, the median final tracking error over the trials that did not fail [m], and failures."""

    scale: float
    nees: float
    in_band: float
    tracking_m: float
    failed: int


@dataclass(frozen=True)
class Calibration:
    """The search: the scenario's own walk (``given``), the best one found, every run, and the NEES band."""

    target: float
    band: tuple[float, float]
    unit: np.ndarray  # the walk variances per unit of scale (n_model,)
    given: Point
    best: Point
    points: list[Point] = field(default_factory=list)

    @property
    def consistent(self) -> bool:
        return self.band[0] <= self.best.nees <= self.band[1]


def unit_walk(sc: Scenario) -> np.ndarray:
    """The variances per step that ``scale`` multiplies: the scenario's, or :data:`UNIT_VAR` each (n_model,)."""
    v = sc.param_noise_var()
    return v if np.any(v > 0) else np.full_like(v, UNIT_VAR)


def sampled(sc: Scenario) -> Scenario:
    """The scenario whose trials draw their truths from the prior (or its uncertainty box)."""
    return sc.with_overrides(simulation={"truth": "sampled"})


def evaluate(sc: Scenario, scale: float, backend: str = "numpy") -> tuple[Point, tuple[float, float]]:
    """The run of ``sc`` with its walk times ``scale``, and its NEES band."""
    rep = runner.execute(sc.with_param_noise(unit_walk(sc) * scale), None, backend=backend)
    run = rep["run"]
    track = [m["tracking_error_final_m"] for m in rep["per_trial"] if m["tracking_error_final_m"] is not None]
    nees = run["nees_mean"] if run["nees_mean"] is not None else math.nan
    point = Point(
        scale,
        nees,
        run["nees_in_band_fraction"] or 0.0,
        float(np.median(track)) if track else math.nan,
        int(run["trials_failed"]),
    )
    return point, tuple(run["nees_band_95"])


def calibrate(
    sc: Scenario, budget: int = 12, backend: str = "numpy", progress: Callable[[Point], None] | None = None
) -> Calibration:
    """Search the walk's factor for ``sc`` with sampled truths; at most ``budget`` runs (at least 2)."""
    sc = sampled(sc)
    target = float(build.layout(sc).n_state)
    points: list[Point] = []

    def run(scale: float) -> Point:
        point, band[:] = evaluate(sc, scale, backend)
        points.append(point)
        if progress is not None:
            progress(point)
        return point

    band = [0.0, 0.0]
    given = run(1.0 if np.any(sc.param_noise_var() > 0) else 0.0)
    low, high = _bracket(given, target, run, budget - 1)
    while (
        len(points) < budget
        and low.nees >= target >= high.nees
        and low.scale < high.scale
        and not _close(_best(points, target), target, band)
    ):
        mid = run(math.sqrt(low.scale * high.scale) if low.scale > 0 else high.scale / 10.0)
        low, high = (mid, high) if mid.nees > target else (low, mid)
    return Calibration(target, (band[0], band[1]), unit_walk(sc), given, _best(points, target), points)


def _bracket(given: Point, target: float, run: Callable[[float], Point], budget: int) -> tuple[Point, Point]:
    """Two runs, decades apart, whose NEES means lie either side of ``target`` (as far as the budget and the
    factors' range allow): NEES(low) >= target >= NEES(high); a walk of 0 is the lowest there is."""
    low = high = given
    for _ in range(budget):
        if high.nees > target and high.scale < SCALE_MAX:  # overconfident: more walk
            low, high = high, run(high.scale * 10.0 if high.scale > 0 else 1.0)
        elif low.nees < target and low.scale > SCALE_MIN:  # conservative: less walk
            low, high = run(low.scale / 10.0), low
        else:
            break
    return low, high


def _close(p: Point, target: float, band: list[float]) -> bool:
    """Within a quarter of the band's half-width of the target: well inside it, not on its edge."""
    return abs(p.nees - target) <= (band[1] - band[0]) / 8.0


def _best(points: list[Point], target: float) -> Point:
    """The run whose NEES mean is nearest the target (in ratio; a run without a NEES is never the best)."""
    finite = [p for p in points if math.isfinite(p.nees) and p.nees > 0]
    return min(finite, key=lambda p: abs(math.log(p.nees / target))) if finite else points[0]
