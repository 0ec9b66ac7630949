"""Reference path against finite differences and the paper's ranges."""

from __future__ import annotations

import numpy as np
import pytest

from robustrack.model.reference import PathParams, radius, reference, task_reference

pytestmark = pytest.mark.unit


def test_derivatives_against_finite_differences() -> None:
    p = PathParams()
    t = np.linspace(0.0, 200.0, 41)
    h = 1e-4
    z, dz, ddz = reference(t, p)
    zp, dzp, _ = reference(t + h, p)
    zm, dzm, _ = reference(t - h, p)
    np.testing.assert_allclose(dz, (zp - zm) / (2 * h), atol=1e-8)
    np.testing.assert_allclose(ddz, (dzp - dzm) / (2 * h), atol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(z, axis=-1), radius(t, p), atol=1e-15)


def test_pose_reference_derivatives_against_finite_differences() -> None:
    p = PathParams(theta0=0.7, theta_amp=0.2, theta_nu=0.05)
    t = np.linspace(0.0, 200.0, 41)
    h = 1e-4
    z, dz, ddz = task_reference(t, p, "pose")
    zp, dzp, _ = task_reference(t + h, p, "pose")
    zm, dzm, _ = task_reference(t - h, p, "pose")
    assert z.shape == (41, 3)
    np.testing.assert_allclose(dz, (zp - zm) / (2 * h), atol=1e-8)
    np.testing.assert_allclose(ddz, (dzp - dzm) / (2 * h), atol=1e-8)
    np.testing.assert_array_equal(z[:, :2], reference(t, p)[0])
    np.testing.assert_allclose(z[:, 2], 0.7 + 0.2 * np.sin(0.05 * t), rtol=1e-15)


def test_phi_is_literal_not_integral() -> None:
    p = PathParams()
    t = 37.0
    phi = p.phi0 + (p.omega0 + p.omega_dot * np.cos(p.nu * t)) * t
    z, _, _ = reference(np.asarray(t), p)
    np.testing.assert_allclose(z, (0.5 + 0.3 * np.sin(phi)) * np.array([np.cos(phi), np.sin(phi)]), atol=1e-15)


def test_elbow_range_of_the_paper() -> None:
    t = np.linspace(0, 100, 10001)
    r = radius(t, PathParams())
    q2 = np.arccos((r**2 - 0.5) / 0.5)  # L1 = L2 = 0.5
    assert r.min() >= 0.2 - 1e-9 and r.max() <= 0.8 + 1e-9
    np.testing.assert_allclose([q2.min(), q2.max()], [1.287, 2.739], atol=2e-3)
