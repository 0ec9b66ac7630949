"""The unscented transform and filter steps against closed forms and the plain Kalman filter."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from robustrack.estimation import ukf

pytestmark = pytest.mark.unit


@pytest.mark.parametrize(("alpha", "beta", "kappa"), [(1.0, 2.0, 0.0), (1e-3, 2.0, 0.0), (0.5, 0.0, 1.0)])
def test_weights(alpha: float, beta: float, kappa: float) -> None:
    n = 9
    w = ukf.ukf_weights(n, alpha, beta, kappa)
    lam = alpha**2 * (n + kappa) - n
    assert w.wm.shape == (19,) and w.wm.sum() == pytest.approx(1.0)
    assert w.wc.sum() == pytest.approx(2.0 - alpha**2 + beta)
    assert w.gamma == pytest.approx(np.sqrt(n + lam))
    assert w.wm[0] == pytest.approx(lam / (n + lam))


@pytest.mark.parametrize("alpha", [1.0, 1e-2])
def test_unscented_transform_exact_on_linear_maps(alpha: float) -> None:
    rng = np.random.default_rng(0)
    n, m = 5, 3
    x = rng.normal(size=(4, n))  # a batch of 4
    G = rng.normal(size=(4, n, n))
    P = G @ np.swapaxes(G, -1, -2) + np.eye(n)
    A, b = rng.normal(size=(m, n)), rng.normal(size=m)
    w = ukf.ukf_weights(n, alpha, 2.0, 0.0)
    L, ok = ukf.cholesky(P)
    assert ok.all()
    sig = ukf.sigma_points(x, L, w.gamma)
    assert sig.shape == (4, 2 * n + 1, n)
    mean, cov, _ = ukf.unscented_moments(sig @ A.T + b, w)
    np.testing.assert_allclose(mean, x @ A.T + b, atol=1e-9)
    np.testing.assert_allclose(cov, A @ P @ A.T, rtol=1e-7, atol=1e-8)


def _kalman(x, P, F, Q, H, R, y):
    x, P = F @ x, F @ P @ F.T + Q
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    return x + K @ (y - H @ x), (np.eye(len(x)) - K @ H) @ P


def test_ukf_equals_kalman_filter_on_linear_gaussian_model() -> None:
    rng = np.random.default_rng(1)
    n = 4
    F = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    Q = 0.01 * np.eye(n)
    H = rng.normal(size=(2, n))
    R = 0.1 * np.eye(2)
    w = ukf.ukf_weights(n, 1.0, 2.0, 0.0)
    x_kf, P_kf = np.zeros(n), np.eye(n)
    x_u, P_u = x_kf.copy(), P_kf.copy()
    x_l, P_l = x_kf.copy(), P_kf.copy()
    truth = rng.normal(size=n)
    for _ in range(30):
        truth = F @ truth + rng.multivariate_normal(np.zeros(n), Q)
        y = H @ truth + rng.multivariate_normal(np.zeros(2), R)
        x_kf, P_kf = _kalman(x_kf, P_kf, F, Q, H, R, y)
        x_u, P_u, _, _ = ukf.predict(x_u, P_u, lambda s: s @ F.T, Q, w)
        x_u, P_u, _ = ukf.unscented_update(x_u, P_u, lambda s: s @ H.T, y, R, w)  # fresh sigma points
        x_l, P_l, _, _ = ukf.predict(x_l, P_l, lambda s: s @ F.T, Q, w)
        x_l, P_l = ukf.linear_update(x_l, P_l, H, y, R)
        np.testing.assert_allclose(P_u, P_kf, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(x_u, x_kf, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(P_l, P_kf, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(x_l, x_kf, rtol=1e-9, atol=1e-12)


def test_update_with_time_update_sigma_points_equals_fresh_ones_on_linear_model() -> None:
    rng = np.random.default_rng(2)
    n = 3
    F, H, R = np.eye(n) + 0.2 * rng.normal(size=(n, n)), rng.normal(size=(2, n)), 0.2 * np.eye(2)
    w = ukf.ukf_weights(n, 1.0, 2.0, 0.0)
    x, P, sig, _ = ukf.predict(np.ones(n), np.eye(n), lambda s: s @ F.T, np.zeros((n, n)), w)
    y = rng.normal(size=2)
    a = ukf.unscented_update(x, P, lambda s: s @ H.T, y, R, w, sig=sig)
    b = ukf.unscented_update(x, P, lambda s: s @ H.T, y, R, w)
    np.testing.assert_allclose(a[0], b[0], atol=1e-12)
    np.testing.assert_allclose(a[1], b[1], atol=1e-12)


def test_cholesky_reports_bad_rows_instead_of_nan() -> None:
    P = np.stack([np.eye(3), -np.eye(3), np.full((3, 3), np.nan), 2 * np.eye(3)])
    L, ok = ukf.cholesky(P)
    np.testing.assert_array_equal(ok, [True, False, False, True])
    assert np.all(np.isfinite(L))
    np.testing.assert_allclose(L[3], np.sqrt(2) * np.eye(3))


def test_joseph_update_keeps_symmetric_positive_definite() -> None:
    rng = np.random.default_rng(3)
    n = 9
    P = np.diag([1e-4, 1e-4, 1e-4, 1e-4, 3.6e-3, 1e-4, 1e-4, 2.5e-3, 2.5e-3])
    H = np.concatenate([np.eye(2), np.zeros((2, 7))], axis=1)
    x = np.zeros(n)
    for _ in range(2000):
        x, P = ukf.linear_update(x, P, H, rng.normal(size=2) * 1e-2, 1e-8 * np.eye(2))  # very precise sensor
    np.testing.assert_array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0


def test_nees_consistent_on_small_nonlinear_model() -> None:
    """A pendulum with a cubic position sensor: per step, the trial-averaged NEES lies in its 95 % band."""
    rng = np.random.default_rng(4)
    trials, steps, dt = 400, 60, 0.1
    q_std, r_std = 0.02, 0.05
    w = ukf.ukf_weights(2, 1.0, 2.0, 0.0)
    Q = np.eye(2) * q_std**2
    R = np.eye(1) * r_std**2

    def f(s: np.ndarray) -> np.ndarray:
        return np.stack([s[..., 0] + dt * s[..., 1], s[..., 1] - dt * np.sin(s[..., 0])], axis=-1)

    def h(s: np.ndarray) -> np.ndarray:
        return s[..., 0:1] + 0.3 * s[..., 0:1] ** 3

    P = np.broadcast_to(0.05 * np.eye(2), (trials, 2, 2)).copy()
    x = np.broadcast_to([0.8, 0.0], (trials, 2)).copy()
    truth = x + rng.multivariate_normal(np.zeros(2), P[0], size=trials)
    avg = []
    for _ in range(steps):
        truth = f(truth) + rng.normal(size=(trials, 2)) * q_std
        y = h(truth) + rng.normal(size=(trials, 1)) * r_std
        x, P, _, _ = ukf.predict(x, P, f, Q, w)
        x, P, _ = ukf.unscented_update(x, P, h, y, R, w)  # sigma points redrawn from (x, P) with Q in P
        avg.append(ukf.nees(x - truth, P).mean())
    lo, hi = stats.chi2.ppf([0.025, 0.975], 2 * trials) / trials
    inside = np.mean((np.asarray(avg) > lo) & (np.asarray(avg) < hi))
    assert inside >= 0.85, (inside, lo, hi, avg)
    assert np.mean(avg) == pytest.approx(2.0, rel=0.05)


def test_leading_update_equals_linear_update_with_selection_h() -> None:
    """The loop's joint update, written for H = [I 0], equals the generic Joseph-form update."""
    rng = np.random.default_rng(5)
    G = rng.normal(size=(4, 9, 9))
    P = G @ np.swapaxes(G, -1, -2) + np.eye(9)
    x, y = rng.normal(size=(4, 9)), rng.normal(size=(4, 2))
    R = 0.01 * np.eye(2)
    H = np.concatenate([np.eye(2), np.zeros((2, 7))], axis=1)
    xa, Pa = ukf.leading_update(x, P, y, R)
    xb, Pb = ukf.linear_update(x, P, H, y, R)
    np.testing.assert_allclose(xa, xb, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Pa, Pb, rtol=0, atol=1e-12)
