"""A scenario's uncertainty box: its points as true parameters and noise levels, and draws from it.

A point ``x`` (k,) gives a value to each uncertain parameter of the scenario's ``uncertainty`` section, in
its order (robustrack.config.Uncertainty). The closed loop needs the true ``[a, b, d, L1, L2]``
(:func:`true_params_at`: grouped values directly, physical ones through eq. 18, the others the plant's) and
the sensors' noise stds (:func:`noise_std_at`). Draws (:func:`sample`) map uniform numbers of each trial's
truth stream through each parameter's inverse CDF (:func:`from_unit`), so trial k's truth depends only on
its seed, as without the section.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import stats

from robustrack import arm
from robustrack.config import UNCERTAIN_GROUPED, UNCERTAIN_PHYSICAL, Scenario

__all__ = [
    "at_scenario",
    "from_unit",
    "names",
    "noise_std_at",
    "points",
    "sample",
    "trial_noise_std",
    "true_params_at",
    "varies_noise",
]


def names(sc: Scenario) -> tuple[str, ...]:
    """The uncertain parameters' names (k,), in the section's order (empty without one)."""
    return tuple(sc.uncertainty.parameters) if sc.uncertainty is not None else ()


def _columns(sc: Scenario, X: np.ndarray) -> dict[str, np.ndarray]:
    X = np.atleast_2d(np.asarray(X, dtype=float))
    return {n: X[:, i] for i, n in enumerate(names(sc))}


def true_params_at(sc: Scenario, X: np.ndarray) -> np.ndarray:
    """True ``[a, b, d, L1, L2]`` (N, 5) at the box points ``X`` (N, k)."""
    X = np.atleast_2d(np.asarray(X, dtype=float))
    col = _columns(sc, X)
    p = sc.plant
    N = X.shape[0]

    def get(name: str) -> np.ndarray:
        return col[name] if name in col else np.full(N, float(getattr(p, name)))

    L1, L2 = get("L1_m"), get("L2_m")
    if any(n in col for n in UNCERTAIN_GROUPED):
        a0, b0, d0 = p.abd()
        abd = [col.get(n, np.full(N, v)) for n, v in zip(UNCERTAIN_GROUPED, (a0, b0, d0), strict=True)]
    elif any(n in col for n in (*UNCERTAIN_PHYSICAL, "L1_m")):
        physical = (get(n) for n in ("r1_m", "r2_m", "m1_kg", "m2_kg", "I1_kgm2", "I2_kgm2"))
        abd = list(arm.abd_from_physical(L1, *physical))
    else:
        abd = [np.full(N, v) for v in p.abd()]
    return np.stack([*abd, L1, L2], axis=1)


def noise_std_at(sc: Scenario, X: np.ndarray) -> np.ndarray:
    """Joint [rad] and position [m] noise stds (N, 2) at the box points ``X`` (N, k)."""
    X = np.atleast_2d(np.asarray(X, dtype=float))
    col = _columns(sc, X)
    N = X.shape[0]
    joint = col.get("joint_std_rad", np.full(N, sc.sensors.joint.std_rad))
    pos = col.get("position_std_m", np.full(N, sc.sensors.position.std_m))
    return np.stack([joint, pos], axis=1)


def varies_noise(sc: Scenario) -> bool:
    """Whether the section lists a sensor noise std."""
    return any(n in names(sc) for n in ("joint_std_rad", "position_std_m"))


def from_unit(sc: Scenario, U: np.ndarray) -> np.ndarray:
    """Box points (N, k) from uniform numbers ``U`` (N, k) in [0, 1]: each parameter's inverse CDF."""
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
    from robustrack.simulate import trial_rngs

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


def trial_noise_std(sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """The trials' joint and position noise stds: shared () arrays, or (T,) when the section varies them."""
    if not varies_noise(sc):
        return np.asarray(sc.sensors.joint.std_rad, dtype=float), np.asarray(sc.sensors.position.std_m, dtype=float)
    stds = noise_std_at(sc, points(sc))
    if sc.simulation.truth == "fixed":
        return np.asarray(stds[0, 0]), np.asarray(stds[0, 1])
    return stds[:, 0].copy(), stds[:, 1].copy()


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
