"""Square-root unscented Kalman filter (van der Merwe & Wan 2001) as pure batch-first functions.

The filter carries the lower Cholesky factor ``S`` of the covariance
(``P = S S^T``, positive diagonal) instead of ``P``. Its time update
triangularises the weighted sigma-point deviations and a root of Q by a QR
decomposition; its measurement update factors the innovation covariance the
same way and removes the gain's columns from ``S`` by rank-one Cholesky
downdates. ``S S^T`` is then positive semi-definite by construction (the QR is
backward stable), so the rounding that makes the covariance form's P
indefinite cannot occur in the time update; a downdate that would leave a
non-positive pivot gives NaN, which the ``ok`` masks report. The weights,
sigma points and moments are those of :mod:`robustrack.estimation.ukf`, so in exact
arithmetic both filters give the same numbers (docs/filter.md).

Shapes: mean ``x`` (..., n), factor ``S`` (..., n, n) lower triangular, sigma
points (..., 2n+1, n), measurement ``y`` (..., m); roots ``Q_root`` (n, n)
and ``R_root`` (..., m, m) with ``Q = Q_root Q_root^T``, ``R = R_root R_root^T``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from robustrack.core.primitives import matmul, qr_r, solve_lower, stack
from robustrack.core.xp import namespace
from robustrack.estimation.ukf import UKFWeights, sigma_points

Array = Any

__all__ = [
    "chol_update",
    "covariance",
    "factor_rows",
    "leading_update",
    "matrix_root",
    "predict",
    "selected_update",
    "unscented_update",
]


def chol_update(S: Array, v: Array, sign: float = 1.0) -> Array:
    """Lower factor of ``S S^T + sign v v^T`` for lower ``S`` (..., n, n) with positive diagonal, ``v`` (..., n).

    ``sign`` is +1 (update) or -1 (downdate). The rotation recursion
    (Golub & Van Loan 6.5.4, the column-wise LINPACK ``dchud``/``dchdd``),
    one column per Python iteration over the static n. Where a downdate
    would leave a non-positive pivot (the result is not positive definite),
    the factor is NaN from that column on.
    """
    xp = namespace(S, v)
    n = S.shape[-1]
    cols = []
    x = v
    for k in range(n):
        col = S[..., k:, k]
        d, xk = col[..., 0], x[..., 0]
        r2 = d * d + sign * (xk * xk)
        r = xp.sqrt(xp.where(r2 > 0.0, r2, xp.nan))  # NaN, not numpy's sqrt warning, for a failed downdate
        c, s = r / d, xk / d
        below = (col[..., 1:] + sign * s[..., None] * x[..., 1:]) / c[..., None]
        x = c[..., None] * x[..., 1:] - s[..., None] * below
        head = [0.0 * S[..., :k, k]] if k else []
        cols.append(xp.concat([*head, r[..., None], below], axis=-1))
    return stack(cols, axis=-1)


def factor_rows(B: Array) -> Array:
    """Lower-triangular ``S`` (..., n, n) with ``S S^T = B^T B`` and a non-negative diagonal, for ``B`` (..., N, n).

    ``B``'s rows are the compound matrix's columns (scaled deviations, noise
    roots); N >= n. ``S`` is the transposed R of B's QR, its columns' signs
    made those of a Cholesky factor.
    """
    xp = namespace(B)
    R = qr_r(B)
    flip = xp.where(xp.linalg.diagonal(R) < 0.0, -1.0, 1.0)
    return xp.matrix_transpose(R * flip[..., :, None])


def _root_moments(dev: Array, w: UKFWeights, noise_root: Array) -> Array:
    """Factor of ``sum_i Wc_i dev_i dev_i^T + N N^T`` (..., m, m) for deviations (..., 2n+1, m), ``N = noise_root``.

    The points with non-negative weights enter the QR; a negative Wc0 (small
    alpha) is removed after it by a downdate, as in van der Merwe & Wan.
    """
    xp = namespace(dev, noise_root)
    root_w = xp.sqrt(xp.abs(xp.asarray(w.wc, dtype=dev.dtype)))
    first = 1 if w.wc0_negative else 0
    rows = dev[..., first:, :] * root_w[first:, None]
    noise_rows = xp.matrix_transpose(noise_root)
    noise_rows = xp.broadcast_to(noise_rows, (*rows.shape[:-2], *noise_rows.shape[-2:]))
    S = factor_rows(xp.concat([rows, noise_rows], axis=-2))
    if w.wc0_negative:
        S = chol_update(S, root_w[0] * dev[..., 0, :], -1.0)
    return S


def _finite_factor(S: Array) -> tuple[Array, Array]:
    """``(S, ok)``: ``ok`` (...,) where S is finite; elsewhere S is replaced by I so the batch can go on."""
    xp = namespace(S)
    ok = xp.all(xp.isfinite(S), axis=(-2, -1))
    return xp.where(ok[..., None, None], S, xp.eye(S.shape[-1], dtype=S.dtype)), ok


def predict(
    x: Array, S: Array, f: Callable[[Array], Array], Q_root: Array, w: UKFWeights
) -> tuple[Array, Array, Array, Array]:
    """Square-root unscented time update through ``f`` (sigma points (..., 2n+1, n) to the same shape).

    Returns ``(x_pred, S_pred, propagated sigma points, ok)``; ``ok`` (...,)
    is False where ``S`` or the predicted factor is not finite.
    """
    xp = namespace(x, S)
    S, ok = _finite_factor(S)
    sig = f(sigma_points(x, S, w.gamma))
    wm = xp.asarray(w.wm, dtype=x.dtype)
    mean = xp.sum(wm[:, None] * sig, axis=-2)
    S_pred = _root_moments(sig - mean[..., None, :], w, Q_root)
    return mean, S_pred, sig, ok & xp.all(xp.isfinite(S_pred), axis=(-2, -1))


def _apply_gain(x: Array, S: Array, C: Array, S_y: Array, innovation: Array) -> tuple[Array, Array, Array]:
    """Update with cross-covariance ``C`` (..., n, m) and innovation factor ``S_y`` (..., m, m).

    ``U = K S_y = C S_y^-T``; ``x + K (y - y_hat) = x + U S_y^-1 (y - y_hat)``
    and ``S S^T - U U^T`` by one downdate per column of U.
    """
    xp = namespace(x, S, C)
    U = solve_lower(S_y[..., None, :, :], C)  # row i: S_y^-1 C_i
    x_new = x + matmul(U, solve_lower(S_y, innovation)[..., None])[..., 0]
    for j in range(C.shape[-1]):
        S = chol_update(S, U[..., :, j], -1.0)
    return x_new, S, xp.all(xp.isfinite(S), axis=(-2, -1))


def unscented_update(
    x: Array,
    S: Array,
    h: Callable[[Array], Array],
    y: Array,
    R_root: Array,
    w: UKFWeights,
    sig: Array | None = None,
) -> tuple[Array, Array, Array]:
    """Square-root unscented measurement update; as :func:`robustrack.estimation.ukf.unscented_update`, with factors.

    ``h`` maps sigma points (..., 2n+1, n) to (..., 2n+1, m). ``sig`` are
    sigma points of (x, S S^T) (those of the time update), or None to draw
    them from (x, S). Returns ``(x, S, ok)``; ``ok`` (...,) is False where
    the input factor was not finite or a downdate failed.
    """
    xp = namespace(x, S, y)
    ok = xp.ones(x.shape[:-1], dtype=xp.bool)
    if sig is None:
        S, ok = _finite_factor(S)
        sig = sigma_points(x, S, w.gamma)
    Y = h(sig)
    wm = xp.asarray(w.wm, dtype=x.dtype)
    wc = xp.asarray(w.wc, dtype=x.dtype)
    y_hat = xp.sum(wm[:, None] * Y, axis=-2)
    dy = Y - y_hat[..., None, :]
    S_y = _root_moments(dy, w, R_root)
    C = matmul(xp.matrix_transpose((sig - x[..., None, :]) * wc[:, None]), dy)  # (..., n, m)
    x_new, S_new, ok_update = _apply_gain(x, S, C, S_y, y - y_hat)
    return x_new, S_new, ok & ok_update


def selected_update(x: Array, S: Array, y: Array, R_root: Array, sel: slice) -> tuple[Array, Array, Array]:
    """Square-root Kalman update for ``y = x[..., sel] + v`` (H selects states), ``v ~ N(0, R_root R_root^T)``.

    The array form (Morf & Kailath 1975): the pre-array ``[[R_root, H S], [0, S]]``
    triangularised by one QR is ``[[S_y, 0], [U, S_new]]`` with ``U = K S_y``.
    No downdate: ``S_new`` comes out of orthogonal transformations, so it
    stays a real factor even when the sensor is 1e8 times more precise than
    the prior, where ``S S^T - U U^T`` cancels to rounding (docs/filter.md).
    ``H S`` is the rows ``sel`` of S. Returns ``(x, S, ok)``.
    """
    xp = namespace(x, S, y)
    m = y.shape[-1]
    HS = S[..., sel, :]  # (..., m, n)
    R_rows = xp.matrix_transpose(xp.broadcast_to(R_root, (*HS.shape[:-2], m, m)))
    top = xp.concat([R_rows, 0.0 * HS], axis=-1)  # (..., m, m + n)
    bottom = xp.concat([xp.matrix_transpose(HS), xp.matrix_transpose(S)], axis=-1)  # (..., n, m + n)
    post = factor_rows(xp.concat([top, bottom], axis=-2))
    S_y, U = post[..., :m, :m], post[..., m:, :m]
    x_new = x + matmul(U, solve_lower(S_y, y - x[..., sel])[..., None])[..., 0]
    S_new = post[..., m:, m:]
    return x_new, S_new, xp.all(xp.isfinite(S_new), axis=(-2, -1))


def leading_update(x: Array, S: Array, y: Array, R_root: Array) -> tuple[Array, Array, Array]:
    """:func:`selected_update` of the first m states (``H = [I 0]``), m = ``y.shape[-1]``."""
    return selected_update(x, S, y, R_root, slice(0, y.shape[-1]))


def covariance(S: Array) -> Array:
    """``S S^T`` (..., n, n), exactly symmetric."""
    xp = namespace(S)
    P = matmul(S, xp.matrix_transpose(S))
    return 0.5 * (P + xp.matrix_transpose(P))


def matrix_root(Q: np.ndarray) -> np.ndarray:
    """A root ``Q_root`` with ``Q_root Q_root^T = Q`` of a symmetric positive semi-definite ``Q`` (n, n) (numpy).

    The square roots of a diagonal Q's entries (zero entries allowed, unlike
    a Cholesky factor); otherwise from the eigendecomposition, negative
    rounding-level eigenvalues clipped to zero. For setting up a run, not the loop.
    """
    Q = np.asarray(Q, dtype=float)
    if np.array_equal(Q, np.diag(np.diag(Q))):
        return np.diag(np.sqrt(np.maximum(np.diag(Q), 0.0)))
    e, V = np.linalg.eigh(0.5 * (Q + Q.T))
    return V * np.sqrt(np.maximum(e, 0.0))
