"""The sensitivity pipeline against published and closed-form indices (robustrack.studies.sensitivity)."""

from __future__ import annotations

import numpy as np
import pytest

from robustrack.studies import sensitivity as sa

pytestmark = pytest.mark.component

# Ishigami and Homma (1990), a = 7, b = 0.1, x_i ~ U(-pi, pi): the published indices (Saltelli et al. 2008, 4.4).
ISHIGAMI_S1 = np.array([0.314, 0.442, 0.000])
ISHIGAMI_ST = np.array([0.558, 0.442, 0.244])


def ishigami(X: np.ndarray, a: float = 7.0, b: float = 0.1) -> np.ndarray:
    return np.sin(X[:, 0]) + a * np.sin(X[:, 1]) ** 2 + b * X[:, 2] ** 4 * np.sin(X[:, 0])


def ishigami_exact() -> tuple[np.ndarray, np.ndarray]:
    """The closed form the published values round: V1, V2, V13 over V (Sobol's decomposition)."""
    a, b, pi = 7.0, 0.1, np.pi
    V1 = 0.5 * (1 + b * pi**4 / 5) ** 2
    V2 = a**2 / 8
    V13 = b**2 * pi**8 * (1 / 18 - 1 / 50)
    V = V1 + V2 + V13
    return np.array([V1, V2, 0.0]) / V, np.array([V1 + V13, V2, V13]) / V


def test_ishigami_closed_form_rounds_to_the_published_values() -> None:
    S1, ST = ishigami_exact()
    assert np.allclose(S1, ISHIGAMI_S1, atol=5e-4) and np.allclose(ST, ISHIGAMI_ST, atol=5e-4)


@pytest.mark.parametrize("seed", [0, 1])
def test_sobol_reproduces_ishigami_within_its_confidence_intervals(seed: int) -> None:
    problem = sa.Problem(("x1", "x2", "x3"), np.array([[-np.pi, np.pi]] * 3))
    res = sa.sobol(problem, ishigami, n=2**13, seed=seed, num_resamples=500)
    assert res.evaluations == 2**13 * 5
    for est, ci, ref in ((res.S1[0], res.S1_conf[0], ISHIGAMI_S1), (res.ST[0], res.ST_conf[0], ISHIGAMI_ST)):
        assert np.all(np.abs(est - ref) <= ci), (est, ci, ref)
        # Honest but not vacuous: intervals narrow enough to tell the inputs apart.
        assert np.all(ci < 0.05), ci


def test_sobol_of_a_linear_model_equals_its_closed_form() -> None:
    c = np.array([1.0, -2.0, 0.5, 3.0])
    bounds = np.array([[0.0, 1.0], [-1.0, 1.0], [2.0, 6.0], [0.0, 0.5]])
    var = (bounds[:, 1] - bounds[:, 0]) ** 2 / 12.0  # of U(low, high)
    exact = c**2 * var / np.sum(c**2 * var)
    problem = sa.Problem(("p", "q", "r", "s"), bounds)
    # Two outputs at once: the model and its negative (same indices), as for several metrics.
    res = sa.sobol(problem, lambda X: np.stack([X @ c, -(X @ c)], axis=1), n=2**12, seed=3, num_resamples=500)
    assert res.S1.shape == (2, 4)
    for row in range(2):
        assert np.all(np.abs(res.S1[row] - exact) <= res.S1_conf[row]), (res.S1[row], exact)
        assert np.all(np.abs(res.ST[row] - exact) <= res.ST_conf[row]), (res.ST[row], exact)


def test_morris_of_a_linear_model_gives_its_effects_over_the_whole_range() -> None:
    c = np.array([1.0, -2.0, 0.5])
    bounds = np.array([[0.0, 1.0], [-1.0, 1.0], [2.0, 6.0]])
    problem = sa.Problem(("p", "q", "r"), bounds)
    res = sa.morris(problem, lambda X: X @ c, r=20, seed=0)
    assert res.evaluations == 20 * 4
    width = bounds[:, 1] - bounds[:, 0]
    assert np.allclose(res.mu[0], c * width)  # every elementary effect of a linear model is the same
    assert np.allclose(res.mu_star[0], np.abs(c) * width)
    assert np.allclose(res.sigma[0], 0.0, atol=1e-9)


def test_morris_ranks_ishigami_and_sees_the_x1_x3_interaction() -> None:
    problem = sa.Problem(("x1", "x2", "x3"), np.array([[-np.pi, np.pi]] * 3))
    res = sa.morris(problem, ishigami, r=200, seed=0)
    # x3 acts only through its interaction with x1: its effects average out (mu ~ 0) but not their size.
    assert res.mu_star[0, 2] > 1.0 and abs(res.mu[0, 2]) < res.mu_star[0, 2] / 3
    assert res.sigma[0, 2] > 1.0


def test_bad_inputs_are_refused() -> None:
    problem = sa.Problem(("x",), np.array([[0.0, 1.0]]))
    with pytest.raises(ValueError, match="power of two"):
        sa.sobol_design(problem, 100)
    with pytest.raises(ValueError, match="non-finite"):
        sa.sobol(problem, lambda X: np.full(len(X), np.nan), n=8)
    with pytest.raises(ValueError, match="low < high"):
        sa.Problem(("x",), np.array([[1.0, 1.0]]))
    # A constant output has nothing to apportion: zero indices, not NaN.
    res = sa.sobol(problem, lambda X: np.ones(len(X)), n=8)
    assert res.S1[0, 0] == 0.0 and res.ST[0, 0] == 0.0


def test_de_search_finds_a_known_interior_maximiser() -> None:
    from robustrack.studies import robust

    bounds = np.array([[0.0, 1.0], [0.0, 2.0], [-1.0, 1.0], [0.5, 1.5]])
    width = bounds[:, 1] - bounds[:, 0]
    peak = np.array([0.3, 1.7, -0.2, 0.6])
    calls: list[int] = []

    def f(X: np.ndarray) -> np.ndarray:
        calls.append(len(X))
        r2 = np.sum(((X - peak) / width) ** 2, axis=1)
        # A peak with a ripple of local maxima around it, highest at the peak.
        return np.exp(-r2 / 0.05) + 0.3 * np.cos(8 * np.pi * (X[:, 0] - peak[0])) * np.exp(-r2)

    res = robust.de_search(f, bounds, budget=1600, seed=0)
    assert np.all(np.abs(res.x - peak) <= 0.02 * width), res.x
    assert sum(calls) == res.evaluations <= 1600 and len(set(calls)) == 1  # one batch per generation
    assert len(calls) == len(res.history["best"]) and res.history["best"][-1] == res.value


def test_de_search_finds_a_corner_maximiser_and_beats_random() -> None:
    """A monotone metric, like a tracking error that grows with every parameter's distance from the prior."""
    from robustrack.studies import robust

    bounds = np.array([[0.9, 1.1], [0.45, 0.55], [0.1, 0.2], [0.0, 1.0], [2.0, 3.0]])
    c = np.array([1.0, -2.0, 0.5, 0.1, -0.3])

    def f(X: np.ndarray) -> np.ndarray:
        return X @ c + 0.1 * np.sin(X @ c)

    res = robust.de_search(f, bounds, budget=400, seed=1)
    corner = np.where(c > 0, bounds[:, 1], bounds[:, 0])
    assert np.allclose(res.x, corner, rtol=0, atol=0.03 * (bounds[:, 1] - bounds[:, 0]).max())
    rng = np.random.default_rng(2)
    random = bounds[:, 0] + rng.random((res.evaluations, 5)) * (bounds[:, 1] - bounds[:, 0])
    assert res.value > f(random).max()
    assert f(corner[None])[0] >= res.value


def test_the_bootstrap_intervals_are_reproducible() -> None:
    problem = sa.Problem(("x1", "x2", "x3"), np.array([[-np.pi, np.pi]] * 3))
    X = sa.sobol_design(problem, 256, seed=0)
    a, b = (sa.sobol_analyse(problem, ishigami(X), seed=0, num_resamples=50) for _ in range(2))
    assert np.array_equal(a.S1_conf, b.S1_conf) and np.array_equal(a.ST_conf, b.ST_conf)
    Xm = sa.morris_design(problem, 10, seed=0)
    m1, m2 = (sa.morris_analyse(problem, Xm, ishigami(Xm), seed=0, num_resamples=50) for _ in range(2))
    assert np.array_equal(m1.mu_star_conf, m2.mu_star_conf)
