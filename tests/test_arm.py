"""Plant maths against closed forms, invariants and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robustrack.model import two_link as arm

pytestmark = pytest.mark.unit

ABD = np.array([0.6225, 0.125, 0.1625])
LEN = np.array([0.5, 0.5])


def test_abd_from_table_2() -> None:
    a, b, d = arm.abd_from_physical(L1=0.5, r1=0.2, r2=0.25, m1=1.5, m2=1.0, I1=0.15, I2=0.1)
    np.testing.assert_allclose([a, b, d], [0.6225, 0.125, 0.1625], rtol=0, atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(q2=st.floats(-np.pi, np.pi), scale=st.floats(0.5, 1.5))
def test_mass_matrix_symmetric_positive_definite(q2: float, scale: float) -> None:
    M = arm.mass_matrix(np.array([0.3, q2]), ABD * np.array([scale, 1.0, 1.0]))
    np.testing.assert_array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0.0


def test_energy_conserved_with_zero_torque() -> None:
    x = np.array([[0.2, 1.0, 1.5, -2.0], [0.0, 2.5, -0.7, 0.4]])
    abd = np.stack([ABD, ABD * [1.1, 0.9, 1.05]])
    e0 = arm.kinetic_energy(x, abd)
    dt = 1e-3
    for _ in range(5000):  # 5 s
        x = arm.rk4_step(x, np.zeros((2, 2)), abd, dt)
    drift = np.abs(arm.kinetic_energy(x, abd) - e0) / e0
    assert drift.max() < 1e-10, drift


def _christoffel_cw(q: np.ndarray, w: np.ndarray, abd: np.ndarray, h: float = 1e-6) -> np.ndarray:
    # (C w)_i = sum_jk (dM_ij/dq_k - dM_jk/dq_i / 2) w_j w_k, dM by central differences.
    dM = []
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        dM.append((arm.mass_matrix(q + e, abd) - arm.mass_matrix(q - e, abd)) / (2 * h))
    dM = np.stack(dM)  # dM[k, i, j] = dM_ij / dq_k
    return np.array(
        [sum((dM[k, i, j] - 0.5 * dM[i, j, k]) * w[j] * w[k] for j in range(2) for k in range(2)) for i in range(2)]
    )


def test_coriolis_equals_lagrange_christoffel_form() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        q, w = rng.uniform(-3, 3, 2), rng.uniform(-2, 2, 2)
        np.testing.assert_allclose(arm.coriolis(q, w, ABD), _christoffel_cw(q, w, ABD), atol=1e-8)


def test_forward_dynamics_solves_equation_of_motion() -> None:
    rng = np.random.default_rng(2)
    q, w, u = rng.normal(size=(50, 2)), rng.normal(size=(50, 2)), rng.normal(size=(50, 2))
    dw = arm.forward_dynamics(q, w, u, ABD)
    lhs = np.einsum("nij,nj->ni", arm.mass_matrix(q, ABD), dw) + arm.coriolis(q, w, ABD)
    np.testing.assert_allclose(lhs, u, atol=1e-12)


def test_jacobian_and_jdot_w_against_finite_differences() -> None:
    rng = np.random.default_rng(3)
    h = 1e-6
    for _ in range(20):
        q, w = rng.uniform(-3, 3, 2), rng.uniform(-2, 2, 2)
        J = arm.jacobian(q, LEN)
        J_fd = np.stack(
            [
                (arm.forward_kinematics(q + h * e, LEN) - arm.forward_kinematics(q - h * e, LEN)) / (2 * h)
                for e in np.eye(2)
            ],
            axis=-1,
        )
        np.testing.assert_allclose(J, J_fd, atol=1e-9)
        # d/dt [J(q + w t)] w at t = 0
        Jdw_fd = (arm.jacobian(q + h * w, LEN) - arm.jacobian(q - h * w, LEN)) @ w / (2 * h)
        np.testing.assert_allclose(arm.jdot_w(q, w, LEN), Jdw_fd, atol=1e-8)
        np.testing.assert_allclose(arm.jacobian_det(q, LEN), np.linalg.det(J), atol=1e-14)


def test_batch_equals_one_by_one() -> None:
    rng = np.random.default_rng(4)
    x = rng.normal(size=(3, 5, 4))
    u = rng.normal(size=(3, 5, 2))
    abd = ABD * rng.uniform(0.9, 1.1, size=(3, 5, 3))
    batch = arm.rk4_step(x, u, abd, 0.01, 2)
    for i in range(3):
        for j in range(5):
            np.testing.assert_array_equal(batch[i, j], arm.rk4_step(x[i, j], u[i, j], abd[i, j], 0.01, 2))
    assert arm.forward_kinematics(x[..., :2], LEN).shape == (3, 5, 2)
    assert arm.jacobian(x[..., :2], LEN).shape == (3, 5, 2, 2)


def test_rk4_is_fourth_order() -> None:
    x0 = np.array([0.1, 1.2, 1.0, -0.5])
    u = np.array([0.05, -0.02])

    def integrate(n: int) -> np.ndarray:
        x = x0
        for _ in range(n):
            x = arm.rk4_step(x, u, ABD, 1.0 / n)
        return x

    ref = integrate(4096)
    e1 = np.abs(integrate(32) - ref).max()
    e2 = np.abs(integrate(64) - ref).max()
    assert 12 < e1 / e2 < 20  # 2^4 = 16
