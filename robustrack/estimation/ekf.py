"""The extended Kalman filter (covariance form), Jacobians by central differences, as pure batch-first functions.

Predict ``x- = f(x)``, ``P- = F P F^T + Q``; update ``S = H P H^T + R``, ``K = P H^T S^-1``,
``x+ = x + K (y - h(x))`` and the Joseph form ``P+ = (I - K H) P (I - K H)^T + K R K^T``
(any textbook: Simon, *Optimal State Estimation*, 2006, ch. 13; docs/filter.md).

Why central differences for ``F`` and ``H``: the process model is the arm's RK4 step, with no closed-form
derivative, and it must run on numpy and JAX alike (one maths for both backends). The stencil
``[x, x + d_i e_i, x - d_i e_i]`` has ``2n + 1`` points, the shape of a sigma-point set, so the process
and measurement functions the loop hands every estimator (they map ``(..., 2n+1, n)`` points) serve as
they are. The step is scipy's for a 3-point derivative, ``d_i = eps^(1/3) max(1, |x_i|)`` (truncation
``O(d^2)`` against rounding ``O(eps |f| / d)``): every Jacobian entry of the paper's arm to about 1e-10
absolute, 1.5e-10 at worst
(tests/test_ekf.py checks it against JAX's forward-mode derivative and closed forms).

Shapes: ``x`` (..., n), ``P`` (..., n, n), ``y`` (..., m), ``R`` (..., m, m).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from robustrack.core.primitives import matmul
from robustrack.core.xp import namespace
from robustrack.estimation.ukf import _right_divide, symmetrise

Array = Any

__all__ = ["STEP", "jacobian", "predict", "stencil", "steps", "update"]

#: Relative step of the central differences, eps^(1/3) (scipy.optimize's '3-point' rule).
STEP = float(np.finfo(np.float64).eps ** (1.0 / 3.0))


def steps(x: Array) -> Array:
    """The central differences' step per state (..., n): ``STEP * max(1, |x_i|)``, in each state's unit."""
    xp = namespace(x)
    a = xp.abs(x)
    return STEP * xp.where(a > 1.0, a, 1.0 + 0.0 * a)


def stencil(x: Array, d: Array) -> Array:
    """The points ``[x, x + d_i e_i, x - d_i e_i]`` (..., 2n+1, n) of steps ``d`` (..., n)."""
    xp = namespace(x, d)
    D = d[..., None] * xp.eye(x.shape[-1], dtype=x.dtype)  # row i: d_i e_i
    return xp.concat([x[..., None, :], x[..., None, :] + D, x[..., None, :] - D], axis=-2)


def jacobian(Y: Array, d: Array) -> tuple[Array, Array]:
    """``(g(x) (..., m), dg/dx (..., m, n))`` from ``Y = g(stencil(x, d))`` (..., 2n+1, m)."""
    xp = namespace(Y, d)
    n = d.shape[-1]
    J_T = (Y[..., 1 : n + 1, :] - Y[..., n + 1 :, :]) / (2.0 * d[..., :, None])  # (..., n, m)
    return Y[..., 0, :], xp.matrix_transpose(J_T)


def predict(x: Array, P: Array, f: Callable[[Array], Array], Q: Array) -> tuple[Array, Array]:
    """Time update through ``f`` (maps (..., 2n+1, n) points): ``(x-, P-)``."""
    xp = namespace(x, P)
    d = steps(x)
    x_pred, F = jacobian(f(stencil(x, d)), d)
    return x_pred, symmetrise(matmul(matmul(F, P), xp.matrix_transpose(F)) + Q)


def update(x: Array, P: Array, h: Callable[[Array], Array], y: Array, R: Array) -> tuple[Array, Array, Array]:
    """Measurement update with ``y = h(x) + v``, ``v ~ N(0, R)``, the Joseph form: ``(x+, P+, finite)``."""
    xp = namespace(x, P, y)
    d = steps(x)
    y_hat, H = jacobian(h(stencil(x, d)), d)
    PHt = matmul(P, xp.matrix_transpose(H))  # (..., n, m)
    S = matmul(H, PHt) + R
    K = _right_divide(PHt, S)
    x_new = x + matmul(K, (y - y_hat)[..., None])[..., 0]
    IKH = xp.eye(x.shape[-1], dtype=x.dtype) - matmul(K, H)
    P_new = matmul(matmul(IKH, P), xp.matrix_transpose(IKH)) + matmul(matmul(K, R), xp.matrix_transpose(K))
    return x_new, symmetrise(P_new), xp.all(xp.isfinite(x_new), axis=-1)
