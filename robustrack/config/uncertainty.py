"""A scenario's uncertainty box: its points as true parameters and noise levels, and draws from it.

A point ``x`` (k,) gives a value to each uncertain parameter of the scenario's ``uncertainty`` section, in
its order (robustrack.config.scenario.Uncertainty), for any arm (robustrack.config.scenario.ArmSpec names them).
The closed loop
needs the true model parameters (:func:`true_params_at`: the paper's ``[a, b, d, L1, L2]``, an n-link chain's
base parameters and lengths; grouped values directly, physical ones through the model's own map, eq. 18 for
the paper's arm, the others the nominal arm's) and the sensors' noise stds (:func:`noise_std_at`). Draws
(:func:`sample`) map uniform numbers of each trial's truth stream through each parameter's inverse CDF
(:func:`from_unit`), so trial k's truth depends only on its seed, as without the section.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from robustrack.config import build
from robustrack.core.seeds import trial_rngs
from robustrack.model import chain

if TYPE_CHECKING:
    from robustrack.config.scenario import Scenario

__all__ = [
    "at_scenario",
    "from_unit",
    "names",
    "noise_names",
    "noise_std_at",
    "points",
    "positive_definite",
    "sample",
    "trial_noise_std",
    "true_params_at",
    "varies_noise",
]

#: Joint-angle grid (per joint 2..n) on which an n >= 3 chain's mass matrix is checked positive definite.
PD_GRID = 24


def names(sc: Scenario) -> tuple[str, ...]:
    """The uncertain parameters' names (k,), in the section's order (empty without one)."""
    return tuple(sc.uncertainty.parameters) if sc.uncertainty is not None else ()


def _columns(sc: Scenario, X: np.ndarray) -> dict[str, np.ndarray]:
    X = np.atleast_2d(np.asarray(X, dtype=float))
    return {n: X[:, i] for i, n in enumerate(names(sc))}


def true_params_at(sc: Scenario, X: np.ndarray) -> np.ndarray:
    """True model parameters (N, n_model) at the box points ``X`` (N, k) (the paper: ``[a, b, d, L1, L2]``).

    Listed grouped (base) parameters are taken as they are; otherwise any listed physical parameter or length
    gives the base parameters through the arm model's map (eq. 18 for the paper's arm); the rest are nominal.
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    col, spec, N = _columns(sc, X), sc.spec(), X.shape[0]
    nominal = spec.physical_nominal()

    def get(*keys: str) -> np.ndarray:
        return np.stack([col[k] if k in col else np.full(N, nominal[k]) for k in keys], axis=1)

    k = range(1, spec.n + 1)
    L = get(*(f"L{i}_m" for i in k))
    grouped, beta0 = spec.grouped_names, spec.nominal[: 2 * spec.n - 1]
    if any(n in col for n in grouped):
        beta = np.stack([col[n] if n in col else np.full(N, v) for n, v in zip(grouped, beta0, strict=True)], axis=1)
    elif any(n in col for n in (*spec.physical_names(), *(f"L{i}_m" for i in k))):
        masses, com, inertias = (get(*(f"{s}{i}_{u}" for i in k)) for s, u in (("m", "kg"), ("r", "m"), ("I", "kgm2")))
        beta = build.arm_model(sc).base_parameters(masses, L, com, inertias)
    else:
        beta = np.broadcast_to(np.asarray(beta0, dtype=float), (N, len(beta0)))
    return np.concatenate([beta, L], axis=1)


def positive_definite(beta: np.ndarray, lengths: np.ndarray) -> bool:
    """Whether the mass matrix of every arm ``beta`` (N, 2n - 1) [kg m^2], ``lengths`` (N, n) [m] is positive
    definite at every joint angle: for 2 links the closed form ``a d - d^2 - b^2 > 0`` (and ``d > 0``), beyond on a
    grid of :data:`PD_GRID` angles per joint 2..n (M does not depend on q1)."""
    n = lengths.shape[-1]
    if n == 2:
        a, b, d = beta.T
        return bool(np.all(a * d - d**2 - b**2 > 0.0) and np.all(d > 0.0))
    grid = np.linspace(-np.pi, np.pi, PD_GRID, endpoint=False)
    q = np.stack(np.meshgrid(*([grid] * (n - 1)), indexing="ij"), axis=-1).reshape(-1, n - 1)
    q = np.concatenate([np.zeros((q.shape[0], 1)), q], axis=1)
    M = chain.mass_matrix(q[:, None, :], beta[None], lengths[None])  # (G, N, n, n)
    return bool(np.all(np.linalg.eigvalsh(M)[..., 0] > 0.0))


def noise_names(sc: Scenario) -> tuple[str, ...]:
    """The sensors' noise-std names an uncertainty section may list (``joint_std_rad``, ``position_std_m``, ...)."""
    return tuple(n for n in sc.uncertain_units() if "_std_" in n)


def noise_std_at(sc: Scenario, X: np.ndarray) -> dict[str, np.ndarray]:
    """Sensor -> its noise std (N,) [its unit] at the box points ``X`` (N, k), for each sensor the section varies."""
    col = _columns(sc, X)
    return {n.partition("_")[0]: col[n] for n in noise_names(sc) if n in col}


def varies_noise(sc: Scenario) -> bool:
    """Whether the section lists a sensor noise std."""
    return any(n in names(sc) for n in noise_names(sc))


def from_unit(sc: Scenario, U: np.ndarray) -> np.ndarray:
    """Box points (N, k) from uniform numbers ``U`` (N, k) in [0, 1]: each parameter's inverse CDF."""
    from scipy import stats  # here, not at import: scipy.stats alone takes about 1 s to import

    U = np.atleast_2d(np.asarray(U, dtype=float))
    bounds = sc.uncertain_bounds()
    out = np.empty_like(U)
    for i, spec in enumerate(sc.uncertainty.parameters.values()):  # type: ignore[union-attr]
        lo, hi = bounds[i]
        if spec.distribution == "uniform":
            out[:, i] = lo + U[:, i] * (hi - lo)
        else:
            mid, std = 0.5 * (lo + hi), spec.std if spec.std is not None else (hi - lo) / 4.0
            out[:, i] = stats.truncnorm.ppf(U[:, i], (lo - mid) / std, (hi - mid) / std, loc=mid, scale=std)
    return np.clip(out, bounds[:, 0], bounds[:, 1])


def sample(sc: Scenario) -> np.ndarray:
    """Each trial's box point (T, k) from its own truth stream (``SeedSequence(seed + k)``, spawn 1)."""
    k = len(names(sc))
    _, rngs = trial_rngs(sc.simulation.seed, sc.simulation.trials)
    return from_unit(sc, np.stack([rng.random(k) for rng in rngs]).reshape(-1, k))


def points(sc: Scenario) -> np.ndarray:
    """The trials' box points (T, k): ``uncertainty.at`` for every trial under truth 'fixed', else drawn."""
    unc = sc.uncertainty
    if unc is None:
        return np.zeros((sc.simulation.trials, 0))
    if sc.simulation.truth == "fixed":
        at = unc.at if unc.at is not None else dict(zip(names(sc), sc.uncertain_nominal(), strict=True))
        return np.broadcast_to([float(at[n]) for n in names(sc)], (sc.simulation.trials, len(unc.parameters)))
    return sample(sc)


def trial_noise_std(sc: Scenario) -> dict[str, np.ndarray]:
    """Sensor -> the trials' noise std of each sensor the section varies: shared () under truth 'fixed', else (T,)."""
    if not varies_noise(sc):
        return {}
    stds = noise_std_at(sc, points(sc))
    if sc.simulation.truth == "fixed":
        return {n: np.asarray(v[0]) for n, v in stds.items()}
    return {n: v.copy() for n, v in stds.items()}


def at_scenario(sc: Scenario, x: np.ndarray, trials: int | None = None, seed: int | None = None) -> Scenario:
    """``sc`` with its truth fixed at the box point ``x`` (k,): a candidate of a search, or its replay.

    Not re-validated (``x`` is a point of a box the scenario's validation checked at its corners); the
    YAML of the result (:meth:`Scenario.to_yaml`) loads back, validated, to the same numbers.
    """
    unc = sc.uncertainty
    if unc is None:
        raise ValueError("the scenario has no uncertainty section")
    at = {n: float(v) for n, v in zip(names(sc), np.asarray(x, dtype=float), strict=True)}
    sim: dict[str, Any] = {"truth": "fixed"}
    if trials is not None:
        sim["trials"] = trials
    if seed is not None:
        sim["seed"] = seed
    return sc.model_copy(
        update={"uncertainty": unc.model_copy(update={"at": at}), "simulation": sc.simulation.model_copy(update=sim)}
    )
