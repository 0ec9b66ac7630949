"""The estimator interface: the UKF and the square-root UKF behind it give the same filter on the paper model."""

from __future__ import annotations

import numpy as np
import pytest

from robustrack.config.scenario import Scenario
from robustrack.estimation import estimator, ukf
from robustrack.model import two_link as arm
from robustrack.model.arm import TwoLink
from robustrack.model.layout import StateLayout
from robustrack.model.sensors import end_effector

pytestmark = pytest.mark.unit


def _step_both(kind_a: str, kind_b: str) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Mean and covariance of both estimators after each call of a predict, position and joint update cycle."""
    lay = StateLayout()
    w = ukf.ukf_weights(lay.n_state, 1.0, 2.0, 0.0)
    a, b = estimator.from_kind(kind_a, w), estimator.from_kind(kind_b, w)
    sc = Scenario()
    rng = np.random.default_rng(2)
    T = 3
    x0 = np.broadcast_to(sc.prior_mean(), (T, lay.n_state)).copy()
    P0 = np.broadcast_to(np.diag(sc.prior_std() ** 2), (T, lay.n_state, lay.n_state)).copy()
    sa, sb = a.initialise(x0, P0), b.initialise(x0, P0)
    Q = np.diag([0.0, 0.0, 1e-8, 1e-8, *([1e-12] * 5)])
    Q_root = np.sqrt(Q)
    u = np.array([[0.5, -0.2]] * T)

    def f(sig: np.ndarray) -> np.ndarray:
        xj = arm.rk4_step(sig[..., lay.joint], u[..., None, :], sig[..., 4:7], 0.01, 1)
        return np.concatenate([xj, sig[..., lay.p]], axis=-1)

    def h(sig: np.ndarray) -> np.ndarray:
        return end_effector(sig, sig[..., lay.p], lay, TwoLink())

    out = []
    for _ in range(5):
        y_pos = h(x0[:, None, :])[:, 0] + 0.05 * rng.standard_normal((T, 2))
        y_q = x0[:, lay.q] + 0.01 * rng.standard_normal((T, 2))
        std_pos, std_q = np.full(2, 0.05), np.full(2, 0.01)
        sa, ok_a = a.update_unscented(sa, h, y_pos, std_pos, True)
        sb, ok_b = b.update_unscented(sb, h, y_pos, std_pos, True)
        assert ok_a.all() and ok_b.all()
        sa, _ = a.update_selected(sa, y_q, std_q, lay.q)
        sb, _ = b.update_selected(sb, y_q, std_q, lay.q)
        out.append((sa["x_hat"], a.covariance(sa), sb["x_hat"], b.covariance(sb)))
        for est, s in ((a, sa), (b, sb)):
            np.testing.assert_allclose(est.variances(s), np.diagonal(est.covariance(s), axis1=-2, axis2=-1), rtol=1e-12)
        sa, _ = a.predict(sa, f, estimator.ProcessNoise(Q, Q_root))
        sb, _ = b.predict(sb, f, estimator.ProcessNoise(Q, Q_root))
    return out


def test_ukf_and_square_root_ukf_agree_through_the_interface() -> None:
    for xa, Pa, xb, Pb in _step_both("ukf", "srukf"):
        np.testing.assert_allclose(xb, xa, rtol=0, atol=1e-13)  # measured 1.7e-16
        np.testing.assert_allclose(Pb, Pa, rtol=1e-11, atol=1e-18)  # measured 2.7e-15 of max |P|


@pytest.mark.parametrize("kind", sorted(estimator.KINDS))
def test_the_nees_of_an_error_equals_its_closed_form(kind: str) -> None:
    """NEES err^T P^-1 err from each estimator's own representation, against numpy's solve."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 9, 9))
    P = A @ np.swapaxes(A, -1, -2) + 9 * np.eye(9)
    err = rng.normal(size=(4, 9))
    est = estimator.from_kind(kind, ukf.ukf_weights(9, 1.0, 2.0, 0.0))
    s = est.initialise(np.zeros((4, 9)), P)
    nees, finite, _ = est.nees_and_factor(err, s)
    want = np.einsum("ti,ti->t", err, np.linalg.solve(P, err[..., None])[..., 0])
    assert finite.all()
    np.testing.assert_allclose(nees, want, rtol=1e-12)
    _, finite_bad, _ = est.nees_and_factor(err, est.corrupt(s, np.array([True, False, False, False])[:, None, None]))
    assert list(finite_bad) == [False, True, True, True]
