"""Reference path against finite differences and the paper's ranges."""

from __future__ import annotations

import numpy as np
import pytest

from robustrack.model.reference import PathParams, harmonics, radius, reference, task_reference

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


EXCITE = PathParams(
    harmonics_rate=0.8,
    r_harmonics=(0.03, -0.02),
    phi_harmonics=(0.2, 0.05, -0.04),
    theta_harmonics=(0.1,),
    excite_s=20.0,
    theta0=0.3,
)


def test_an_exciting_path_has_its_derivatives_through_the_window() -> None:
    """The harmonics and their window (flat, a quintic smoothstep over one base period before excite_s, then 0)
    against finite differences, on a grid through the taper and its ends."""
    t = np.concatenate([np.linspace(0.0, 30.0, 301), [20.0 - 2 * np.pi / 0.8, 20.0]]) + 1e-3
    h = 1e-5
    z, dz, ddz = task_reference(t, EXCITE, "pose")
    zp, dzp, _ = task_reference(t + h, EXCITE, "pose")
    zm, dzm, _ = task_reference(t - h, EXCITE, "pose")
    np.testing.assert_allclose(dz, (zp - zm) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(ddz, (dzp - dzm) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(z[:, :2], axis=-1), radius(t, EXCITE), atol=1e-15)


def test_an_exciting_paths_acceleration_is_continuous_at_the_tapers_ends() -> None:
    """At a rate whose periods do not end on the taper's ends the harmonics are not 0 there: a window whose own
    acceleration jumps (a half cosine: by pi^2 / (2 tau^2) times the harmonics) steps the reference's."""
    start = 20.0 - 2 * np.pi / 0.8
    for at in (start, 20.0):
        before, after = (
            task_reference(np.array([at - 1e-7]), EXCITE, "pose"),
            task_reference(np.array([at + 1e-7]), EXCITE, "pose"),
        )
        np.testing.assert_allclose(after[2], before[2], atol=1e-5)
    assert abs(harmonics(np.array([start]), EXCITE, EXCITE.r_harmonics)[0][0]) > 0.02  # what a jump would scale


def test_an_exciting_path_starts_and_ends_on_the_papers() -> None:
    paper = PathParams(theta0=0.3)
    start, after = np.array([0.0]), np.linspace(20.0, 60.0, 9)
    for a, b in zip(task_reference(start, EXCITE, "pose")[:2], task_reference(start, paper, "pose")[:2], strict=True):
        np.testing.assert_allclose(a, b, atol=1e-15)  # the position and its rate at t = 0 (not the acceleration)
    for a, b in zip(task_reference(after, EXCITE, "pose"), task_reference(after, paper, "pose"), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-15)  # everything from excite_s on
    # The harmonics' own closed form where the window is 1: c (1 - cos(k w t)).
    t = np.array([3.0])
    f = harmonics(t, EXCITE, (0.03, -0.02))[0]
    assert f[0] == pytest.approx(0.03 * (1 - np.cos(0.8 * 3.0)) - 0.02 * (1 - np.cos(1.6 * 3.0)), rel=1e-14)
