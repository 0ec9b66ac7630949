"""The posterior Cramer-Rao bound's recursion and the measurements' Fisher information (robustrack.estimation.bound),
against the Kalman filter (filterpy's, an independent implementation) and closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from robustrack.estimation import bound

pytestmark = pytest.mark.unit


def test_the_bound_of_a_linear_model_with_singular_process_noise_is_filterpys_kalman_covariance() -> None:
    """Constant velocity, position measured: Q = diag(0, q) is singular (the joint angles' case); the covariance
    form needs no Q^-1 and equals the Kalman filter's covariance step by step."""
    filterpy = pytest.importorskip("filterpy.kalman")
    dt, q, r = 0.1, 0.3, 0.02
    F, H, Q = np.array([[1.0, dt], [0.0, 1.0]]), np.array([[1.0, 0.0]]), np.diag([0.0, q])
    kf = filterpy.KalmanFilter(dim_x=2, dim_z=1)
    kf.F, kf.H, kf.Q, kf.R, kf.P = F, H, Q, np.array([[r]]), np.diag([1.0, 4.0])
    B = kf.P.copy()
    for _ in range(50):
        kf.update(np.array([0.0]))
        B = bound.update(B, H, np.array([r]))
        np.testing.assert_allclose(B, kf.P, rtol=1e-12, atol=1e-15)
        kf.predict()
        B = bound.predict(B, F, Q)
        np.testing.assert_allclose(B, kf.P, rtol=1e-12, atol=1e-15)


def test_the_bound_of_a_random_walk_reaches_the_closed_form_steady_state() -> None:
    """x' = x + v, y = x + e: the steady-state prior variance p solves p = p r / (p + r) + q."""
    q, r = 0.01, 0.5
    B = np.array([[10.0]])
    for _ in range(2000):
        B = bound.predict(bound.update(B, np.array([[1.0]]), np.array([r])), np.eye(1), np.array([[q]]))
    p = (q + np.sqrt(q * q + 4 * q * r)) / 2
    assert B[0, 0] == pytest.approx(p, rel=1e-12)


def test_the_bound_runs_batched_over_trials() -> None:
    rng = np.random.default_rng(0)
    A = rng.standard_normal((4, 3, 3))
    B = A @ np.swapaxes(A, -1, -2) + np.eye(3)
    H, r = rng.standard_normal((4, 2, 3)), np.abs(rng.standard_normal((4, 2))) + 0.1
    both = bound.update(B, H, r)
    for t in range(4):
        np.testing.assert_allclose(both[t], bound.update(B[t], H[t], r[t]), rtol=1e-13)
        # The information form: B^-1 + H^T R^-1 H.
        J = np.linalg.inv(B[t]) + H[t].T @ np.diag(1 / r[t]) @ H[t]
        np.testing.assert_allclose(both[t], np.linalg.inv(J), rtol=1e-10)


def test_fisher_information_of_repeated_measurements_of_a_constant_is_n_over_r() -> None:
    info, Phi = np.zeros((2, 2)), np.eye(2)
    H, r = np.array([[1.0, 0.0]]), np.array([0.25])
    for _ in range(40):
        info = bound.fisher_step(info, Phi, H, r)
    np.testing.assert_allclose(info, [[40 / 0.25, 0.0], [0.0, 0.0]])
    # Through a known motion x_k = x_0 + k v_0: the information about (x0, v0) is sum [1, k; k, k^2] / r.
    F, info, Phi = np.array([[1.0, 1.0], [0.0, 1.0]]), np.zeros((2, 2)), np.eye(2)
    for _ in range(5):
        info = bound.fisher_step(info, Phi, H, r)
        Phi = F @ Phi
    k = np.arange(5.0)
    np.testing.assert_allclose(info, np.array([[5, k.sum()], [k.sum(), (k * k).sum()]]) / 0.25)


def test_schur_complement_removes_the_nuisance() -> None:
    info = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]])
    got = bound.schur(info, slice(0, 1))
    np.testing.assert_allclose(got, info[1:, 1:] - np.outer(info[1:, 0], info[0, 1:]) / 4.0)
    # The inverse's block: the parameters' bound with the nuisance unknown.
    np.testing.assert_allclose(np.linalg.inv(got), np.linalg.inv(info)[1:, 1:])


def test_weak_directions_name_the_null_space_in_relative_units() -> None:
    """Information about L1, L2 only through L1 + L2 (relative): L1 - L2 is unobservable; a, the third, is seen."""
    names, scale = ("a", "L1", "L2"), np.array([2.0, 0.5, 0.25])
    g = np.array([0.0, 1.0, 1.0]) / scale  # the information of relative changes: g_rel = scale * g = (0, 1, 1)
    info = 50.0 * np.outer(g, g) + np.diag([3.0 / scale[0] ** 2, 0.0, 0.0])
    out = bound.weak_directions(info, names, scale)
    assert out["rank"] == 2 and out["size"] == 3 and out["condition_number"] is None
    assert out["unobservable"] == ["L1 - L2"]
    assert out["weakest"] == "a"
    np.testing.assert_allclose(out["eigenvalues"], [0.0, 3.0, 100.0], atol=1e-9)
    full = bound.weak_directions(info + np.diag([0.0, 1.0, 0.0]) / scale**2, names, scale)
    assert full["rank"] == 3 and full["unobservable"] == [] and full["condition_number"] > 1


def test_a_direction_reads_as_a_combination() -> None:
    assert bound._direction(np.array([0.5, -0.98, 0.01]), ("L1", "L2", "a")) == "-0.51 L1 + L2"
    assert bound._direction(np.array([1.0, 0.98]), ("L1", "L2")) == "L1 + 0.98 L2"


def test_averaging_the_information_gives_a_smaller_bound_than_averaging_the_covariances() -> None:
    """Jensen for the matrix inverse: (E J)^-1 <= E[J^-1] in the Loewner order, the update of the posterior bound
    against the mean of the trials' own updates (and their equality when every trial measures the same)."""
    rng = np.random.default_rng(3)
    B = np.diag([0.5, 2.0, 1.0])
    H, r = rng.standard_normal((8, 2, 3)), np.full((8, 2), 0.3)
    info = np.mean(np.swapaxes(H, -1, -2) @ (H / r[..., None]), axis=0)
    posterior = bound.add_information(B, info)
    mean_of_trials = bound.update(np.broadcast_to(B, (8, 3, 3)), H, r).mean(axis=0)
    assert np.linalg.eigvalsh(mean_of_trials - posterior).min() > 1e-6
    same = bound.add_information(B, np.swapaxes(H[0], -1, -2) @ (H[0] / r[0][:, None]))
    np.testing.assert_allclose(same, bound.update(B, H[0], r[0]), rtol=1e-12)
