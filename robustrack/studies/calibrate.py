"""The parameters' random walk that makes the filter's NEES consistent over sampled truths (docs/filter.md).

One knob: a common factor ``scale`` on the scenario's random-walk variances per step of the estimated
parameters (with none, 1e-12 per step each is the unit). The NEES of the trials' states, with each trial's
truth drawn from the filter's prior (or the scenario's uncertainty box), falls as the walk grows: a larger walk
keeps the covariance wider. The search brackets the factor at which the run's NEES mean crosses its
expectation ``n`` (the estimated states) by decades, then bisects it in log scale until the mean is within an
eighth of the 95 % band's width of ``n`` or the budget is spent. A run in which every trial failed (no NEES)
counts as too much walk.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from robustrack.config import build
from robustrack.config.scenario import Scenario
from robustrack.loop.metrics import nees_band
from robustrack.sim import runner

#: The walk each parameter gets per unit of ``scale`` when the scenario has none [unit^2 per step].
UNIT_VAR = 1e-12
#: The factors the bracket may reach; a best run at either end is reported (``at_limit``).
SCALE_MIN, SCALE_MAX = 1e-4, 1e6


@dataclass(frozen=True)
class Point:
    """One closed-loop run at a walk ``scale`` [-]: its NEES mean [-] (NaN when every trial failed), the
    fraction of its steps whose trial-averaged NEES is in the band, the median final tracking error over the
    trials that did not fail [m], and the failed trials."""

    scale: float
    nees: float
    in_band: float
    tracking_m: float
    failed: int


@dataclass(frozen=True, eq=False)
class Calibration:
    """The search: the NEES's expectation and 95 % band, the walk variances per unit of scale (n_model,), the
    scenario's own walk's run (``given``), the best run found, and every run in order."""

    target: float
    band: tuple[float, float]
    unit: np.ndarray
    given: Point
    best: Point
    points: list[Point] = field(default_factory=list)

    @property
    def consistent(self) -> bool:
        """Whether the best run's NEES mean is inside the band."""
        return _inside(self.best, self.band)

    @property
    def at_limit(self) -> bool:
        """Whether the best run is at an end of the factors' range (the walk may want to go further)."""
        return self.best.scale >= SCALE_MAX or 0.0 < self.best.scale <= SCALE_MIN


def unit_walk(sc: Scenario) -> np.ndarray:
    """The variances per step [unit^2] that ``scale`` multiplies (n_model,): the scenario's, or
    :data:`UNIT_VAR` for each parameter when no estimated parameter has a walk."""
    v = sc.param_noise_var()
    estimated = build.layout(sc).select_params(v)
    return v if np.any(estimated > 0) else np.full_like(v, UNIT_VAR)


def sampled(sc: Scenario) -> Scenario:
    """The scenario whose trials draw their truths from the prior (or its uncertainty box)."""
    return sc.with_overrides(simulation={"truth": "sampled"})


def evaluate(sc: Scenario, scale: float, backend: str = "numpy") -> Point:
    """The run of ``sc`` with its walk times ``scale``."""
    rep = runner.execute(sc.with_param_noise(unit_walk(sc) * scale), None, backend=backend)
    run = rep["run"]
    track = [m["tracking_error_final_m"] for m in rep["per_trial"] if m["tracking_error_final_m"] is not None]
    return Point(
        scale,
        run["nees_mean"] if run["nees_mean"] is not None else math.nan,
        run["nees_in_band_fraction"] or 0.0,
        float(np.median(track)) if track else math.nan,
        int(run["trials_failed"]),
    )


def calibrate(
    sc: Scenario, budget: int = 12, backend: str = "numpy", progress: Callable[[Point], None] | None = None
) -> Calibration:
    """Search the walk's factor for ``sc`` with sampled truths; at most ``budget`` (>= 1) runs."""
    sc = sampled(sc)
    target = float(build.layout(sc).n_state)
    band = nees_band(int(target), sc.simulation.trials)
    points: list[Point] = []

    def run(scale: float) -> Point:
        point = evaluate(sc, scale, backend)
        points.append(point)
        if progress is not None:
            progress(point)
        return point

    given = run(1.0 if np.any(build.layout(sc).select_params(sc.param_noise_var()) > 0) else 0.0)
    low, high = _bracket(given, target, band, run, max(budget, 1) - 1)
    while (
        len(points) < budget and _straddle(low, high, target) and not _close(_best(points, target, band), target, band)
    ):
        mid = run(math.sqrt(low.scale * high.scale) if low.scale > 0 else high.scale / 10.0)
        low, high = (mid, high) if _too_little(mid, target) else (low, mid)
    return Calibration(target, band, unit_walk(sc), given, _best(points, target, band), points)


def _too_little(p: Point, target: float) -> bool:
    """Overconfident: the walk should grow (a run with no NEES, every trial failed, had too much)."""
    return math.isfinite(p.nees) and p.nees > target


def _straddle(low: Point, high: Point, target: float) -> bool:
    return low.scale < high.scale and _too_little(low, target) and not _too_little(high, target)


def _bracket(
    given: Point, target: float, band: tuple[float, float], run: Callable[[float], Point], budget: int
) -> tuple[Point, Point]:
    """Two runs, decades apart, either side of ``target`` (as far as the budget and the factors' range
    allow): ``low`` overconfident, ``high`` not; a walk of 0 is the lowest there is."""
    low = high = given
    for _ in range(budget):
        if _close(given, target, band):
            break
        if _too_little(high, target) and high.scale < SCALE_MAX:  # overconfident: more walk
            low, high = high, run(high.scale * 10.0 if high.scale > 0 else 1.0)
        elif not _too_little(low, target) and math.isfinite(low.nees) and low.scale > SCALE_MIN:
            low, high = run(low.scale / 10.0), low  # conservative: less walk
        else:
            break
    return low, high


def _inside(p: Point, band: tuple[float, float]) -> bool:
    return band[0] <= p.nees <= band[1]


def _close(p: Point, target: float, band: tuple[float, float]) -> bool:
    """Within an eighth of the band's width of the target: well inside it, not on its edge."""
    return abs(p.nees - target) <= (band[1] - band[0]) / 8.0


def _best(points: list[Point], target: float, band: tuple[float, float]) -> Point:
    """The run to write: inside the band before outside it, then the nearest the target; a run without a NEES
    is never the best unless every run is one."""
    finite = [p for p in points if math.isfinite(p.nees)]
    if not finite:
        return points[0]
    return min(finite, key=lambda p: (not _inside(p, band), abs(p.nees - target)))
