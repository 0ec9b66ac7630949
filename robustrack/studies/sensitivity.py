"""Global sensitivity analysis of a vectorised model, independent of the arm: Sobol indices and Morris screening.

The model is any function ``f(X) -> Y`` of a design ``X`` (N, k) that returns ``Y`` (N,) or (N, m) (m outputs,
e.g. several closed-loop metrics); inputs are independent and uniform on the box ``bounds`` (k, 2) (a
non-uniform input is mapped from a uniform one by its inverse CDF before ``f``, robustrack.config.uncertainty).

* :func:`sobol`: Saltelli's design of SALib (``SALib.sample.sobol``, a scrambled Sobol' sequence; N (k + 2)
  evaluations without second-order indices) and SALib's estimators (``SALib.analyze.sobol``): first-order
  ``S1`` and total ``ST`` indices with bootstrap confidence intervals (``conf`` is the half-width at
  ``conf_level``).
* :func:`morris`: Morris's elementary effects (``SALib.sample.morris``, ``SALib.analyze.morris``), r (k + 1)
  evaluations: ``mu_star`` (mean absolute effect, with a bootstrap half-width) and ``sigma`` (its spread:
  interactions or non-linearity). Effects are per unit of the *scaled* input (the whole range), so they
  compare across inputs of different units.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["MorrisResult", "Problem", "SobolResult", "morris", "morris_design", "sobol", "sobol_design"]

Model = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Problem:
    """Names (k,) and bounds (k, 2) [low, high] of independent uniform inputs."""

    names: tuple[str, ...]
    bounds: np.ndarray

    def __post_init__(self) -> None:
        b = np.asarray(self.bounds, dtype=float)
        if b.shape != (len(self.names), 2) or not np.all(b[:, 0] < b[:, 1]):
            raise ValueError(f"bounds must be ({len(self.names)}, 2) with low < high, got {b.tolist()}")
        object.__setattr__(self, "bounds", b)

    def salib(self) -> dict[str, Any]:
        """SALib's problem dictionary."""
        return {"num_vars": len(self.names), "names": list(self.names), "bounds": self.bounds.tolist()}


@dataclass(frozen=True)
class SobolResult:
    """Sobol indices per output (m) and input (k): ``S1``, ``ST`` and their confidence half-widths, (m, k)."""

    names: tuple[str, ...]
    S1: np.ndarray
    S1_conf: np.ndarray
    ST: np.ndarray
    ST_conf: np.ndarray
    conf_level: float
    evaluations: int


@dataclass(frozen=True)
class MorrisResult:
    """Morris statistics per output (m) and input (k), (m, k): ``mu``, ``mu_star``, its half-width, ``sigma``."""

    names: tuple[str, ...]
    mu: np.ndarray
    mu_star: np.ndarray
    mu_star_conf: np.ndarray
    sigma: np.ndarray
    conf_level: float
    evaluations: int


def _outputs(Y: np.ndarray, n: int) -> np.ndarray:
    """``Y`` as (m, N): one row per output; refuses non-finite values (SALib would return NaN indices)."""
    Y = np.asarray(Y, dtype=float)
    Y = Y[:, None] if Y.ndim == 1 else Y
    if Y.ndim != 2 or Y.shape[0] != n:
        raise ValueError(f"the model must return ({n},) or ({n}, m) values, got shape {Y.shape}")
    if not np.all(np.isfinite(Y)):
        raise ValueError(f"the model returned {int(np.sum(~np.isfinite(Y)))} non-finite values")
    return Y.T


def sobol_design(problem: Problem, n: int, seed: int = 0) -> np.ndarray:
    """Saltelli's design (n (k + 2), k) for first-order and total indices; ``n`` a power of two."""
    from SALib.sample import sobol as sobol_sample

    if n < 2 or n & (n - 1):
        raise ValueError(f"the Sobol base sample size must be a power of two (at least 2), got {n}")
    return sobol_sample.sample(problem.salib(), n, calc_second_order=False, seed=seed)


def sobol_analyse(
    problem: Problem, Y: np.ndarray, seed: int = 0, num_resamples: int = 1000, conf_level: float = 0.95
) -> SobolResult:
    """Indices from the model's values ``Y`` on :func:`sobol_design` (rows in the design's order)."""
    from SALib.analyze import sobol as sobol_analyze

    k = len(problem.names)
    rows = _outputs(Y, np.asarray(Y).shape[0])
    if rows.shape[1] % (k + 2):
        raise ValueError(f"a Saltelli design for {k} inputs has a multiple of {k + 2} rows, got {rows.shape[1]}")
    out = {key: [] for key in ("S1", "S1_conf", "ST", "ST_conf")}
    for y in rows:
        if np.ptp(y) == 0.0:  # a constant output: no variance to apportion (SALib would divide by zero)
            for key in out:
                out[key].append(np.zeros(k))
            continue
        res = sobol_analyze.analyze(
            problem.salib(),
            y,
            calc_second_order=False,
            num_resamples=num_resamples,
            conf_level=conf_level,
            seed=seed + 1,  # SALib's Sobol analysis leaves the bootstrap unseeded for a seed of 0 ('if seed:')
        )
        for key in out:
            out[key].append(np.asarray(res[key], dtype=float))
    return SobolResult(
        problem.names, *(np.stack(out[key]) for key in ("S1", "S1_conf", "ST", "ST_conf")), conf_level, rows.shape[1]
    )


def sobol(
    problem: Problem, f: Model, n: int, seed: int = 0, num_resamples: int = 1000, conf_level: float = 0.95
) -> SobolResult:
    """Sobol first-order and total indices of ``f`` with bootstrap confidence intervals (n (k + 2) evaluations)."""
    X = sobol_design(problem, n, seed)
    return sobol_analyse(problem, f(X), seed, num_resamples, conf_level)


def morris_design(problem: Problem, r: int, levels: int = 4, seed: int = 0) -> np.ndarray:
    """Morris's design: ``r`` trajectories of k + 1 points on a ``levels`` grid, (r (k + 1), k)."""
    from SALib.sample import morris as morris_sample

    if r < 2:
        raise ValueError(f"Morris screening needs at least 2 trajectories, got {r}")
    return morris_sample.sample(problem.salib(), r, num_levels=levels, seed=seed)


def morris_analyse(
    problem: Problem,
    X: np.ndarray,
    Y: np.ndarray,
    levels: int = 4,
    seed: int = 0,
    num_resamples: int = 1000,
    conf_level: float = 0.95,
) -> MorrisResult:
    """Morris statistics from the model's values ``Y`` on the design ``X`` (:func:`morris_design`)."""
    from SALib.analyze import morris as morris_analyze

    rows = _outputs(Y, X.shape[0])
    out = {key: [] for key in ("mu", "mu_star", "mu_star_conf", "sigma")}
    for y in rows:
        res = morris_analyze.analyze(
            problem.salib(), X, y, num_resamples=num_resamples, conf_level=conf_level, num_levels=levels, seed=seed
        )
        for key in out:
            out[key].append(np.asarray(res[key], dtype=float))
    return MorrisResult(
        problem.names, *(np.stack(out[key]) for key in ("mu", "mu_star", "mu_star_conf", "sigma")), conf_level, len(X)
    )


def morris(
    problem: Problem,
    f: Model,
    r: int,
    levels: int = 4,
    seed: int = 0,
    num_resamples: int = 1000,
    conf_level: float = 0.95,
) -> MorrisResult:
    """Morris screening of ``f``: r (k + 1) evaluations."""
    X = morris_design(problem, r, levels, seed)
    return morris_analyse(problem, X, f(X), levels, seed, num_resamples, conf_level)
