"""The backend-specific primitives against numpy's own routines (compiled backends' versions run on numpy here)."""

from __future__ import annotations

import numpy as np
import pytest

from robustrack.core import primitives
from robustrack.estimation import ukf

pytestmark = pytest.mark.unit


def test_sincos_poly_matches_libm_to_rounding() -> None:
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [
            rng.uniform(-30.0, 30.0, 200_000),
            np.linspace(-1e5, 1e5, 200_001),
            # Quadrant boundaries and their neighbours, where the branch changes.
            np.arange(-64, 65) * (np.pi / 4),
            np.nextafter(np.arange(-64, 65) * (np.pi / 4), np.inf),
            np.array([0.0, -0.0, 1e-300, -1e-12, 0.1, 7.85398163397448279e-01]),
        ]
    )
    s, c = primitives.sincos_poly(x)
    assert np.max(np.abs(s - np.sin(x))) <= 2.3e-16
    assert np.max(np.abs(c - np.cos(x))) <= 2.3e-16
    # Relative accuracy near zero, where the absolute bound says little.
    small = np.geomspace(1e-300, 1e-3, 500)
    np.testing.assert_allclose(primitives.sincos_poly(small)[0], np.sin(small), rtol=3e-16, atol=0)
    np.testing.assert_array_equal(primitives.sincos_poly(-small)[0], -primitives.sincos_poly(small)[0])


def test_sincos_poly_propagates_nan() -> None:
    with np.errstate(invalid="ignore"):
        s, c = primitives.sincos_poly(np.array([np.nan, np.inf]))
    assert np.isnan(s).all() and np.isnan(c).all()


def test_matmul_unrolled_equals_matmul_with_broadcast_batches() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 1, 9, 19))
    b = rng.normal(size=(4, 19, 2))
    np.testing.assert_allclose(primitives.matmul_unrolled(a, b), np.matmul(a, b), rtol=1e-13, atol=1e-13)
    K = rng.normal(size=(2, 6))
    v = rng.normal(size=(5, 6, 1))
    np.testing.assert_allclose(primitives.matmul_unrolled(K, v), K @ v, rtol=1e-13, atol=1e-13)


def _spd(rng: np.random.Generator, batch: tuple[int, ...], n: int, decades: float = 8.0) -> np.ndarray:
    G = rng.normal(size=(*batch, n, n))
    # Eigenvalues spread over several decades, as in the filter (prior stds 0.01-0.06, then shrinking).
    D = np.geomspace(10.0**-decades, 1.0, n)
    return G @ (D[:, None] * np.swapaxes(G, -1, -2)) + 1e-10 * np.eye(n)


@pytest.mark.parametrize("n", [1, 7, 9, 14])  # 7 and 14: the 2- and 3-link arms' filter states
def test_cholesky_columns_equals_lapack(n: int) -> None:
    rng = np.random.default_rng(2)
    # Backward stable: L L^T reproduces P to rounding even when P is ill-conditioned ...
    P = _spd(rng, (50,), n)
    L = primitives.cholesky_columns(P)
    assert np.all(np.triu(L, 1) == 0.0)
    scale = np.abs(P).max(axis=(-2, -1), keepdims=True)
    assert np.max(np.abs(L @ np.swapaxes(L, -1, -2) - P) / scale) < 1e-14
    # ... and equals LAPACK's factor where P is well conditioned (condition number 1e3: eigenvalues 1e-3 .. 1
    # on random orthogonal axes; a random G's own conditioning would make it 1e7-1e9, where the two summation
    # orders may differ by cond x eps in the small entries).
    Q = np.linalg.qr(rng.normal(size=(50, n, n)))[0]
    P = Q @ (np.geomspace(1e-3, 1.0, n)[:, None] * np.swapaxes(Q, -1, -2))
    np.testing.assert_allclose(primitives.cholesky_columns(P), np.linalg.cholesky(P), rtol=1e-10, atol=1e-14)


@pytest.mark.filterwarnings("ignore:invalid value encountered in sqrt")  # the point of the test
def test_cholesky_columns_flags_indefinite_rows_with_nan() -> None:
    rng = np.random.default_rng(3)
    P = _spd(rng, (4,), 9)
    P[1] = -np.eye(9)
    P[2, 5, 5] = -1.0  # indefinite only from row 5 on
    L = primitives.cholesky_columns(P)
    ok = np.all(np.isfinite(L), axis=(-2, -1))
    np.testing.assert_array_equal(ok, [True, False, False, True])


def test_solve_lower_and_nees_from_factor() -> None:
    rng = np.random.default_rng(4)
    P = _spd(rng, (20,), 9, decades=3.0)
    L = np.linalg.cholesky(P)
    b = rng.normal(size=(20, 9))
    np.testing.assert_allclose(
        primitives.solve_lower(L, b), np.linalg.solve(L, b[..., None])[..., 0], rtol=1e-9, atol=0
    )
    np.testing.assert_allclose(ukf.nees_from_factor(b, L), ukf.nees(b, P), rtol=1e-7)


@pytest.mark.parametrize("n", [1, 2, 5])
def test_solve_lower_small_sizes(n: int) -> None:
    rng = np.random.default_rng(n)
    L = np.tril(rng.uniform(0.5, 2.0, (3, n, n)))
    b = rng.normal(size=(3, n))
    np.testing.assert_allclose(L @ primitives.solve_lower(L, b)[..., None], b[..., None], rtol=1e-12, atol=1e-12)


def test_weighted_cov_unrolled_equals_matmul_and_is_symmetric() -> None:
    rng = np.random.default_rng(5)
    dev = rng.normal(size=(7, 19, 9))
    w = rng.uniform(0.1, 2.0, 19)
    ref = np.swapaxes(dev * w[:, None], -1, -2) @ dev
    for cov in (primitives.weighted_cov_unrolled(dev, w), primitives.weighted_cov(dev, w)):
        np.testing.assert_allclose(cov, ref, rtol=1e-13, atol=1e-13)
        np.testing.assert_array_equal(cov, np.swapaxes(cov, -1, -2))


@pytest.mark.parametrize(
    ("shape", "axis"),
    [((), -1), ((1,), -1), ((1,), -2), ((3, 4), -1), ((3, 4), -2), ((3, 4), -3), ((3, 4), 0), ((3, 4), 1)],
)
def test_stack_equals_np_stack(shape: tuple[int, ...], axis: int) -> None:
    rng = np.random.default_rng(1)
    arrays = [rng.standard_normal(shape) for _ in range(3)]
    expected = np.stack(arrays, axis=axis)
    got = primitives.stack(arrays, axis=axis)
    assert got.shape == expected.shape
    np.testing.assert_array_equal(got, expected)
    with pytest.raises(ValueError):
        primitives.stack([arrays[0], rng.standard_normal((*shape, 2))], axis=axis)


@pytest.mark.parametrize("shape", [(28, 9), (11, 11), (21, 2), (3, 1)])
def test_qr_r_unrolled_equals_lapack_up_to_row_signs(shape: tuple[int, int]) -> None:
    A = np.random.default_rng(sum(shape)).normal(size=(5, *shape))
    R = primitives.qr_r_unrolled(A)
    ref = np.linalg.qr(A, mode="r")
    np.testing.assert_array_equal(np.tril(R, -1), 0.0)
    signs = np.sign(np.diagonal(R, axis1=-2, axis2=-1) * np.diagonal(ref, axis1=-2, axis2=-1))
    np.testing.assert_allclose(signs[..., :, None] * R, ref, rtol=0, atol=1e-13)


def test_qr_r_unrolled_of_rank_deficient_matrix_is_finite() -> None:
    A = np.zeros((2, 6, 3))
    A[:, :, 0] = 1.0  # rank 1: columns 2 and 3 are zero
    R = primitives.qr_r_unrolled(A)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.swapaxes(A, -1, -2) @ A, atol=1e-15)
