"""Excitation design: the path that teaches the filter fastest, within the limits of a real arm.

The paper's path plus harmonics (``reference.kind: fourier``, robustrack.model.reference.harmonics) of the
radius, the polar angle and, for the pose task, the orientation; their coefficients ``x`` minimise a criterion
of the estimated parameters' Cramer-Rao bound at the end of the excitation ``T`` (robustrack.studies.identify),
in relative units (each parameter over its nominal value):

- ``A``: the trace, the sum of the relative variances;
- ``D``: the log-determinant, the volume of the uncertainty ellipsoid;
- ``E``: the largest eigenvalue, the worst direction;

subject to the peak joint torque and rate of the loop's trajectory and the path staying in the reachable
annulus (the scenario's own check). scipy's COBYLA searches (derivative-free: every evaluation is a closed-loop
simulation with the bound beside it). The design scenario has the excitation for ``T`` and the paper's path
after it, so that the same file replays the whole two-phase run. docs/identify.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from robustrack.sim import simulate
from robustrack.sim.system import compose
from robustrack.studies.identify import BoundSink, save_records

if TYPE_CHECKING:
    from robustrack.config.scenario import Scenario

__all__ = ["CRITERIA", "Design", "Evaluation", "Limits", "criterion", "design", "evaluate", "with_harmonics"]

CRITERIA = ("A", "D", "E")


@dataclass(frozen=True)
class Limits:
    """What a real arm allows: peak joint torque [N m] and rate [rad/s], and the largest coefficients of the
    radius [m] and of the angles [rad] (the search's box)."""

    torque_Nm: float = 1.0
    rate_rad_s: float = 1.5
    r_max_m: float = 0.1
    angle_max_rad: float = 0.6


@dataclass(frozen=True)
class Design:
    """The search's settings: ``harmonics`` per coordinate, their base rate [rad/s] and the excitation's length
    ``duration_s`` (the criterion's time)."""

    criterion: str = "D"
    duration_s: float = 20.0
    harmonics: int = 3
    rate_rad_s: float | None = None  # default: two base periods in duration_s
    budget: int = 60  # evaluations (at least the coefficients' number + 2, COBYLA's first simplex)

    @property
    def rate(self) -> float:
        return self.rate_rad_s if self.rate_rad_s is not None else 4.0 * np.pi / self.duration_s


@dataclass
class Evaluation:
    """One candidate: its coefficients, criterion, peaks and bound (std per estimated parameter at T)."""

    x: np.ndarray
    value: float
    peak_torque: float
    peak_rate: float
    bound_std: np.ndarray
    feasible: bool
    why: str = ""
    extras: dict[str, Any] = field(default_factory=dict)


def coordinates(sc: Scenario) -> tuple[str, ...]:
    """The reference fields the design moves: the radius and the polar angle, and the pose task's orientation."""
    base = ("r_harmonics_m", "phi_harmonics_rad")
    return (*base, "theta_harmonics_rad") if sc.n_joints == 3 else base


def with_harmonics(sc: Scenario, x: np.ndarray, d: Design, duration_s: float | None = None) -> Scenario:
    """``sc`` with the coefficients ``x`` (len(coordinates) * harmonics), excitation until ``d.duration_s``;
    ``duration_s``: the run's length [default: the excitation's]. ``x = 0``: the paper's path."""
    sim = {"duration_s": d.duration_s if duration_s is None else duration_s}
    if not np.any(x):
        return sc.with_overrides(simulation=sim)
    coeffs = np.asarray(x, dtype=float).reshape(len(coordinates(sc)), d.harmonics)
    ref: dict[str, Any] = {"kind": "fourier", "harmonics_rate_rad_s": d.rate, "excite_s": d.duration_s}
    ref |= {name: [float(v) for v in c] for name, c in zip(coordinates(sc), coeffs, strict=True)}
    return sc.with_overrides(reference=ref, simulation=sim)


def criterion(B: np.ndarray, nominal: np.ndarray, kind: str) -> float:
    """The criterion ``kind`` of the parameters' bound ``B`` (k, k) in units of their ``nominal`` (k,) values."""
    S = B / np.outer(nominal, nominal)
    if kind == "A":
        return float(np.trace(S))
    if kind == "D":
        return float(np.linalg.slogdet(S)[1])
    return float(np.linalg.eigvalsh(S)[-1])


class _Peaks:
    """A sink keeping the largest |torque| and |joint rate| of every trial and joint."""

    def __init__(self) -> None:
        self.torque, self.rate = 0.0, 0.0

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        self.torque = max(self.torque, float(np.max(np.abs(chunk["u"]))))
        self.rate = max(self.rate, float(np.max(np.abs(chunk["w"]))))


def evaluate(sc: Scenario, x: np.ndarray, d: Design, limits: Limits) -> Evaluation:
    """The bound's criterion at ``d.duration_s`` of ``sc`` with the harmonics ``x``, and the trajectory's peaks."""
    from robustrack.config.scenario import ScenarioError

    try:
        cand = with_harmonics(sc, x, d)
    except ScenarioError as exc:  # the path leaves the reachable annulus: infeasible, by how much is unknown
        return Evaluation(x, np.inf, np.inf, np.inf, np.full(0, np.nan), False, str(exc).splitlines()[-1])
    system = compose([cand])
    lay = system.layout
    sink, peaks = BoundSink(system, save_records(system.n_steps, (), system.params.dt, points=2)), _Peaks()
    result = simulate.run_system(system, [sink, peaks])
    failed = int(np.sum(np.asarray(result.failure) != 0))
    if failed:  # a path that makes a filter fail is no design, whatever the survivors learn
        return Evaluation(x, np.inf, np.inf, np.inf, np.full(0, np.nan), False, f"{failed} trial(s) failed")
    B = sink.B_last.mean(axis=0)[lay.p, lay.p]
    nominal = np.abs(lay.select_params(np.asarray(cand.spec().nominal, dtype=float)))
    value = criterion(B, nominal, d.criterion)
    fits = peaks.torque <= limits.torque_Nm and peaks.rate <= limits.rate_rad_s
    why = "" if fits else f"peak torque {peaks.torque:.3g} N m, peak rate {peaks.rate:.3g} rad/s"
    return Evaluation(x, value, peaks.torque, peaks.rate, np.sqrt(np.diag(B)), fits, why)


def design(
    sc: Scenario, d: Design, limits: Limits, progress: Callable[[int, Evaluation, Evaluation], None] | None = None
) -> tuple[Evaluation, Evaluation, list[Evaluation]]:
    """Search the coefficients: ``(the paper's path, the best feasible design, every evaluation)``.

    ``progress(evaluations, latest, best)`` after each evaluation."""
    from scipy.optimize import minimize

    n = len(coordinates(sc)) * d.harmonics
    scale = np.array([limits.r_max_m if name.startswith("r_") else limits.angle_max_rad for name in coordinates(sc)])
    box = np.repeat(scale, d.harmonics)  # |x_i| <= box_i
    seen: dict[bytes, Evaluation] = {}
    paper = evaluate(sc, np.zeros(n), d, limits)
    seen[np.zeros(n).tobytes()] = paper
    best = [paper]  # replaced by the first feasible candidate when the paper's path is not

    def one(u: np.ndarray) -> Evaluation:  # u: the coefficients over their box, in [-1, 1]
        key = np.round(u, 12).tobytes()
        if key not in seen:
            e = evaluate(sc, u * box, d, limits)
            if np.any(np.abs(u) > 1.0 + 1e-9):  # COBYLA may step outside the box it is constrained to
                e.feasible, e.why = False, "a coefficient outside its box"
            seen[key] = e
            if e.feasible and (not best[0].feasible or e.value < best[0].value):
                best[0] = e
            if progress is not None:
                progress(len(seen), e, best[0])
        return seen[key]

    def margin(u: np.ndarray) -> np.ndarray:
        e = one(u)
        if not np.isfinite(e.peak_torque):
            return np.array([-1.0, -1.0])
        return np.array([1.0 - e.peak_torque / limits.torque_Nm, 1.0 - e.peak_rate / limits.rate_rad_s])

    value = lambda u: one(u).value if np.isfinite(one(u).value) else paper.value + 1e3  # noqa: E731
    cons = [{"type": "ineq", "fun": margin}, {"type": "ineq", "fun": lambda u: 1.0 - np.abs(u)}]
    # COBYLA needs n + 2 evaluations for its first simplex.
    budget = max(d.budget, n + 2)
    minimize(value, np.zeros(n), method="COBYLA", constraints=cons, options={"maxiter": budget, "rhobeg": 0.3})
    return paper, best[0], list(seen.values())
