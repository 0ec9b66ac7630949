"""Scaled unscented transform and Kalman filter steps as pure batch-first functions.

Shapes: mean ``x`` (..., n), covariance ``P`` (..., n, n), sigma points
(..., 2n+1, n), measurement ``y`` (..., m). Nothing is kept between calls:
every step takes (mean, covariance) and returns new ones. The weights
(docs/equations.md#sigma-points-and-weights; the paper's Table 1 and eq. 24
print them with typos) are, with
``lambda = alpha^2 (n + kappa) - n``,

    gamma = sqrt(n + lambda),   Wm0 = lambda / (n + lambda),
    Wc0 = Wm0 + 1 - alpha^2 + beta,   Wmi = Wci = 1 / (2 (n + lambda)).

Positive definiteness is guarded three ways: every covariance is symmetrised
after a step, the linear update uses the Joseph form, and :func:`cholesky`
reports which batch rows are not positive definite instead of returning NaN
(the caller marks those trials failed; see docs/filter.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from robustrack.core.primitives import cholesky_lower, matmul, solve_lower, stack, weighted_cov
from robustrack.core.trials_last import TrialsLast, wrap
from robustrack.core.xp import namespace

Array = Any

__all__ = [
    "UKFWeights",
    "cholesky",
    "leading_update",
    "linear_update",
    "nees",
    "nees_from_factor",
    "predict",
    "selected_update",
    "sigma_points",
    "symmetrise",
    "ukf_weights",
    "unscented_moments",
    "unscented_update",
]


@dataclass(frozen=True)
class UKFWeights:
    """Scaled unscented-transform constants for an ``n``-dimensional state."""

    n: int
    lam: float
    gamma: float
    wm: np.ndarray  # (2n+1,) mean weights
    wc: np.ndarray  # (2n+1,) covariance weights
    #: Wc0 < 0 (small alpha): a static fact, since the square-root filter then needs a Cholesky downdate.
    wc0_negative: bool


def ukf_weights(n: int, alpha: float, beta: float, kappa: float) -> UKFWeights:
    """Weights of the scaled unscented transform (Julier 2002; Wan & van der Merwe 2000).

    Raises ``ValueError`` when ``n + lambda <= 0`` (no real sigma-point spread).
    """
    lam = alpha * alpha * (n + kappa) - n
    if n + lam <= 0.0:
        raise ValueError(f"UKF scaling gives n + lambda = {n + lam:g} <= 0 (alpha={alpha}, kappa={kappa}, n={n})")
    wi = 1.0 / (2.0 * (n + lam))
    wm = np.full(2 * n + 1, wi)
    wc = np.full(2 * n + 1, wi)
    wm[0] = lam / (n + lam)
    wc[0] = lam / (n + lam) + 1.0 - alpha * alpha + beta
    return UKFWeights(n=n, lam=lam, gamma=float(np.sqrt(n + lam)), wm=wm, wc=wc, wc0_negative=bool(wc[0] < 0.0))


def symmetrise(P: Array) -> Array:
    """``(P + P^T) / 2`` over the last two axes."""
    xp = namespace(P)
    return 0.5 * (P + xp.matrix_transpose(P))


def cholesky(P: Array) -> tuple[Array, Array]:
    """Lower Cholesky factor of each matrix of ``P`` (..., n, n), and a (...,) ok mask.

    Rows that are not positive definite (or not finite) get ``ok = False`` and
    the identity as their factor, so the rest of the batch can go on; numpy's
    own routine raises for the whole batch, JAX's returns NaN: both are mapped
    to the mask here.
    """
    xp = namespace(P)
    try:
        L = cholesky_lower(P)
    except np.linalg.LinAlgError:  # numpy only
        if type(P) is TrialsLast:  # trials stored last on numpy (tests): the same on its batch-first view
            L, ok = _cholesky_rowwise(np.moveaxis(P.data, -1, 0))
            return wrap(L, np), wrap(ok, np)
        return _cholesky_rowwise(np.asarray(P))
    ok = xp.all(xp.isfinite(L), axis=(-2, -1))
    eye = xp.eye(P.shape[-1], dtype=P.dtype)
    return xp.where(ok[..., None, None], L, eye), ok


def _cholesky_rowwise(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # Failure path only (numpy): factor row by row to find the bad ones.
    n = P.shape[-1]
    flat = P.reshape(-1, n, n)
    L = np.empty_like(flat)
    ok = np.ones(flat.shape[0], dtype=bool)
    for i, Pi in enumerate(flat):
        try:
            L[i] = np.linalg.cholesky(Pi)
            ok[i] = bool(np.all(np.isfinite(L[i])))
        except np.linalg.LinAlgError:
            ok[i] = False
        if not ok[i]:
            L[i] = np.eye(n)
    return L.reshape(P.shape), ok.reshape(P.shape[:-2])


def sigma_points(x: Array, L: Array, gamma: float) -> Array:
    """Sigma points ``[x, x + gamma L_i, x - gamma L_i]`` (..., 2n+1, n).

    ``L`` (..., n, n) is a square root of P with ``L L^T = P``; ``L_i`` its columns.
    """
    xp = namespace(x, L)
    cols = gamma * xp.matrix_transpose(L)  # row i = column i of L
    return xp.concat([x[..., None, :], x[..., None, :] + cols, x[..., None, :] - cols], axis=-2)


def unscented_moments(Y: Array, w: UKFWeights) -> tuple[Array, Array, Array]:
    """Weighted mean (..., m), covariance (..., m, m) and deviations (..., 2n+1, m) of ``Y``."""
    xp = namespace(Y)
    wm = xp.asarray(w.wm, dtype=Y.dtype)
    wc = xp.asarray(w.wc, dtype=Y.dtype)
    mean = xp.sum(wm[:, None] * Y, axis=-2)
    dev = Y - mean[..., None, :]
    return mean, weighted_cov(dev, wc), dev


def predict(
    x: Array,
    P: Array,
    f: Callable[[Array], Array],
    Q: Array,
    w: UKFWeights,
    chol: tuple[Array, Array] | None = None,
) -> tuple[Array, Array, Array, Array]:
    """Unscented time update through the process function ``f``.

    ``f`` maps sigma points (..., 2n+1, n) to propagated ones of the same shape.
    ``Q`` (n, n) or (..., n, n) is the additive process-noise covariance.
    ``chol`` is :func:`cholesky` of ``P`` when the caller already has it.
    Returns ``(x_pred, P_pred, propagated sigma points, ok)``; ``ok`` (...,) is
    False where ``P`` had no Cholesky factor.
    """
    L, ok = cholesky(P) if chol is None else chol
    sig = f(sigma_points(x, L, w.gamma))
    mean, cov, _ = unscented_moments(sig, w)
    return mean, cov + Q, sig, ok


def unscented_update(
    x: Array,
    P: Array,
    h: Callable[[Array], Array],
    y: Array,
    R: Array,
    w: UKFWeights,
    sig: Array | None = None,
) -> tuple[Array, Array, Array]:
    """Unscented measurement update with the measurement function ``h``.

    ``h`` maps sigma points (..., 2n+1, n) to predicted measurements
    (..., 2n+1, m); ``y`` (..., m) is the measurement, ``R`` (m, m) its noise
    covariance. ``sig`` are sigma points of (x, P), for instance those of the
    time update (the paper's Table 1); when None they are drawn from (x, P),
    which is required right after another update or before any predict.
    Returns ``(x, P, ok)``.
    """
    xp = namespace(x, P, y)
    ok = xp.ones(x.shape[:-1], dtype=xp.bool)
    if sig is None:
        L, ok = cholesky(P)
        sig = sigma_points(x, L, w.gamma)
    y_hat, S, dy = unscented_moments(h(sig), w)
    S = S + R
    wc = xp.asarray(w.wc, dtype=x.dtype)
    dx = sig - x[..., None, :]
    C = matmul(xp.matrix_transpose(dx * wc[:, None]), dy)  # (..., n, m)
    K = _right_divide(C, S)
    x_new = x + matmul(K, (y - y_hat)[..., None])[..., 0]
    P_new = symmetrise(P - matmul(matmul(K, S), xp.matrix_transpose(K)))
    return x_new, P_new, ok


def _right_divide(C: Array, S: Array) -> Array:
    """``C S^-1`` for a symmetric ``S`` (..., m, m); m = 1, 2 and 3 (the sensors of a 2- or 3-link arm) written
    out, elementwise (the JAX driver's trials-last arrays have no batched solve)."""
    xp = namespace(C, S)
    if S.shape[-1] == 1:
        return C / S
    if S.shape[-1] == 3:
        return _right_divide3(C, S)
    if S.shape[-1] != 2:
        return xp.matrix_transpose(xp.linalg.solve(S, xp.matrix_transpose(C)))
    a, b, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
    det = a * d - b * b
    c0, c1 = C[..., 0], C[..., 1]
    return (
        stack([(d[..., None] * c0 - b[..., None] * c1), (a[..., None] * c1 - b[..., None] * c0)], axis=-1)
        / (det[..., None, None])
    )


def _right_divide3(C: Array, S: Array) -> Array:
    """``C S^-1`` for a symmetric 3x3 ``S`` by its adjugate (elementwise: no batched LAPACK call)."""
    a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
    d, e, f = S[..., 1, 1], S[..., 1, 2], S[..., 2, 2]
    adj = [
        [d * f - e * e, c * e - b * f, b * e - c * d],
        [c * e - b * f, a * f - c * c, b * c - a * e],
        [b * e - c * d, b * c - a * e, a * d - b * b],
    ]
    inv_det = (1.0 / (a * adj[0][0] + b * adj[0][1] + c * adj[0][2]))[..., None]
    cols = [C[..., i] for i in range(3)]
    return stack(
        [
            (cols[0] * adj[0][j][..., None] + cols[1] * adj[1][j][..., None] + cols[2] * adj[2][j][..., None]) * inv_det
            for j in range(3)
        ],
        axis=-1,
    )


def selected_update(x: Array, P: Array, y: Array, R: Array, sel: slice) -> tuple[Array, Array]:
    """Kalman update for ``y = x[..., sel] + v`` (H selects the states ``sel``), Joseph form written for that H.

    Equals :func:`linear_update` with that selection matrix H at a fraction of the cost:
    ``P - K P_s. - (K P_s.)^T + K S K^T`` with ``P_s.`` the rows ``sel`` of P.
    """
    xp = namespace(x, P, y)
    Pxm = P[..., :, sel]
    S = P[..., sel, sel] + R
    K = _right_divide(Pxm, S)
    x_new = x + matmul(K, (y - x[..., sel])[..., None])[..., 0]
    A = matmul(K, xp.matrix_transpose(Pxm))
    P_new = P - A - xp.matrix_transpose(A) + matmul(matmul(K, S), xp.matrix_transpose(K))
    return x_new, symmetrise(P_new)


def leading_update(x: Array, P: Array, y: Array, R: Array) -> tuple[Array, Array]:
    """:func:`selected_update` of the first m states (``H = [I 0]``), m = ``y.shape[-1]``."""
    return selected_update(x, P, y, R, slice(0, y.shape[-1]))


def linear_update(x: Array, P: Array, H: Array, y: Array, R: Array) -> tuple[Array, Array]:
    """Kalman update for a linear measurement ``y = H x + v``, ``v ~ N(0, R)``, Joseph form.

    ``H`` (m, n), ``R`` (m, m). ``P = (I - K H) P (I - K H)^T + K R K^T`` stays
    symmetric positive semi-definite under rounding, unlike ``P - K H P``.
    """
    xp = namespace(x, P, y)
    Ht = xp.matrix_transpose(H)
    PHt = xp.matmul(P, Ht)
    S = xp.matmul(H, PHt) + R
    K = xp.matrix_transpose(xp.linalg.solve(S, xp.matrix_transpose(PHt)))
    x_new = x + xp.matmul(K, (y - xp.matmul(H, x[..., None])[..., 0])[..., None])[..., 0]
    IKH = xp.eye(x.shape[-1], dtype=x.dtype) - xp.matmul(K, H)
    P_new = xp.matmul(xp.matmul(IKH, P), xp.matrix_transpose(IKH)) + xp.matmul(xp.matmul(K, R), xp.matrix_transpose(K))
    return x_new, symmetrise(P_new)


def nees(err: Array, P: Array) -> Array:
    """Normalised estimation error squared ``err^T P^-1 err`` (...,), with ``err`` (..., n)."""
    xp = namespace(err, P)
    sol = xp.linalg.solve(P, err[..., None])[..., 0]
    return xp.sum(err * sol, axis=-1)


def nees_from_factor(err: Array, L: Array) -> Array:
    """:func:`nees` from a Cholesky factor ``L`` of ``P`` (``L L^T = P``): ``|L^-1 err|^2`` (...,)."""
    xp = namespace(err, L)
    z = solve_lower(L, err)
    return xp.sum(z * z, axis=-1)
