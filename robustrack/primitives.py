"""Small-matrix and trigonometric primitives of the hot loop, one implementation per kind of backend.

The maths modules call these instead of ``xp.sin``, ``xp.matmul``,
``xp.linalg.cholesky``: the operation is the same on every backend, but the
fastest way to compute it is not (docs/performance.md):

* **numpy** pays microseconds of overhead per call, so it gets its own
  routines (``np.sin``, ``np.matmul``, batched LAPACK, a ``stack`` without
  ``np.stack``'s checks): few calls, each on a whole batch;
* **compiled backends** (JAX/XLA) get elementwise formulations. With the
  trial axis stored last (``robustrack.backend_jax``), each is one
  vectorised loop across trials: a polynomial ``sincos`` instead of XLA's
  scalar float64 ``sin``/``cos`` (about 12 ns an element), and unrolled
  Cholesky, triangular solve and matrix products for 9x9 and smaller
  matrices instead of one library call per trial.

The elementwise versions are plain array-API code, so the tests run them on
numpy too and compare them with numpy's routines (``tests/test_primitives.py``).
Shapes: ``(..., n, n)`` matrices and ``(..., n)`` vectors with any leading
batch axes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from robustrack._xp import namespace

Array = Any

__all__ = [
    "cholesky_lower",
    "cholesky_unrolled",
    "matmul",
    "matmul_unrolled",
    "qr_r",
    "qr_r_unrolled",
    "sincos",
    "sincos_poly",
    "solve_lower",
    "stack",
    "weighted_cov",
    "weighted_cov_unrolled",
]

_TWO_OVER_PI = 0.63661977236758134308
# pi/2 in three parts (Cephes' DP1..DP3 for pi/4, doubled): the first two have
# short mantissas, so j * part is exact for |j| < 2**29 (|x| < 8e8).
_PIO2 = (1.57079625129699707031, 7.54978941586159635335e-8, 5.39030285815811905290e-15)
# Cephes' minimax polynomials for sin and cos on [-pi/4, pi/4] (relative error about 1e-16).
_SIN = (
    1.58962301576546568060e-10,
    -2.50507477628578072866e-8,
    2.75573136213857245213e-6,
    -1.98412698295895385996e-4,
    8.33333333332211858878e-3,
    -1.66666666666666307295e-1,
)
_COS = (
    -1.13585365213876817300e-11,
    2.08757008419747316778e-9,
    -2.75573141792967388112e-7,
    2.48015872888517045348e-5,
    -1.38888888888730564116e-3,
    4.16666666666665929218e-2,
)


def stack(arrays: Sequence[Array], axis: int = -1) -> Array:
    """``xp.stack(arrays, axis)`` of same-shape arrays.

    On numpy, for the negative axes the maths uses, a concatenation of views
    with a new axis: the same result without ``np.stack``'s Python-level
    checks, which cost about 4 us a call, more than the copy itself for one
    trial's arrays.
    """
    xp = namespace(*arrays)
    if xp is np and axis < 0:
        new_axis = (Ellipsis, None) + (slice(None),) * (-1 - axis)
        return np.concatenate([a[new_axis] for a in arrays], axis=axis)
    return xp.stack(arrays, axis=axis)


def sincos(x: Array) -> tuple[Array, Array]:
    """``(sin x, cos x)`` elementwise [rad]: numpy's ufuncs on numpy, :func:`sincos_poly` elsewhere."""
    if namespace(x) is np:
        return np.sin(x), np.cos(x)
    return sincos_poly(x)


def sincos_poly(x: Array) -> tuple[Array, Array]:
    """``(sin x, cos x)`` from one range reduction and two polynomials (Cephes), elementwise arithmetic only.

    ``x = j pi/2 + r`` with ``|r| <= pi/4`` (Cody-Waite, three-part pi/2),
    then the quadrant ``j mod 4`` swaps and negates the two polynomials.
    Absolute error within 2.3e-16 for ``|x| < 1e5`` (tests).
    """
    xp = namespace(x)
    j = xp.round(x * _TWO_OVER_PI)
    r = ((x - j * _PIO2[0]) - j * _PIO2[1]) - j * _PIO2[2]
    z = r * r
    ps, pc = _SIN[0], _COS[0]
    for cs, cc in zip(_SIN[1:], _COS[1:], strict=True):
        ps = ps * z + cs
        pc = pc * z + cc
    s = r + (r * z) * ps
    c = (1.0 - 0.5 * z) + (z * z) * pc
    quadrant = j - 4.0 * xp.floor(0.25 * j)  # 0, 1, 2, 3
    odd = (quadrant == 1.0) | (quadrant == 3.0)
    sin_x = xp.where(odd, c, s)
    cos_x = xp.where(odd, s, c)
    return (
        xp.where(quadrant >= 2.0, -sin_x, sin_x),
        xp.where((quadrant == 1.0) | (quadrant == 2.0), -cos_x, cos_x),
    )


def matmul(a: Array, b: Array) -> Array:
    """``a @ b`` over the last two axes, batch axes broadcast: ``np.matmul`` on numpy, unrolled elsewhere."""
    if namespace(a, b) is np:
        return np.matmul(a, b)
    return matmul_unrolled(a, b)


def matmul_unrolled(a: Array, b: Array) -> Array:
    """``a @ b`` as a broadcast product summed over the inner axis (XLA fuses it into one loop)."""
    xp = namespace(a, b)
    return xp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def weighted_cov(dev: Array, w: Array) -> Array:
    """``sum_i w_i dev_i dev_i^T`` (..., m, m), exactly symmetric; deviations ``dev`` (..., N, m), weights (N,)."""
    xp = namespace(dev)
    if xp is np:
        cov = np.matmul(np.swapaxes(dev * w[:, None], -1, -2), dev)
        return 0.5 * (cov + np.swapaxes(cov, -1, -2))
    return weighted_cov_unrolled(dev, w)


def weighted_cov_unrolled(dev: Array, w: Array) -> Array:
    """:func:`weighted_cov` entry by entry over the lower triangle, each a sum over the N points."""
    xp = namespace(dev)
    m = dev.shape[-1]
    dw = dev * w[:, None]
    low = {(a, b): xp.sum(dw[..., :, a] * dev[..., :, b], axis=-1) for a in range(m) for b in range(a + 1)}
    return stack([stack([low[max(a, b), min(a, b)] for b in range(m)], axis=-1) for a in range(m)], axis=-2)


def cholesky_lower(P: Array) -> Array:
    """Lower Cholesky factor of ``P`` (..., n, n); NaN where ``P`` is not positive definite.

    numpy's batched LAPACK on numpy (which raises instead: callers catch it),
    :func:`cholesky_unrolled` elsewhere.
    """
    xp = namespace(P)
    if xp is np:
        return np.linalg.cholesky(P)
    return cholesky_unrolled(P)


def cholesky_unrolled(P: Array) -> Array:
    """Cholesky-Banachiewicz written out entry by entry, each entry an array over the batch axes.

    Only the lower triangle of ``P`` is read. A non-positive pivot gives NaN
    (square root of a negative number), which propagates to every later
    entry, so a finiteness check on the result detects it.
    """
    xp = namespace(P)
    n = P.shape[-1]
    L: list[list[Array]] = [[None] * n for _ in range(n)]
    for j in range(n):
        s = P[..., j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        d = xp.sqrt(s)
        L[j][j] = d
        inv = 1.0 / d
        for i in range(j + 1, n):
            s = P[..., i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s * inv
    zero = 0.0 * P[..., 0, 0]
    rows = [stack([L[i][j] if j <= i else zero for j in range(n)], axis=-1) for i in range(n)]
    return stack(rows, axis=-2)


def solve_lower(L: Array, b: Array) -> Array:
    """``L^-1 b`` (..., n) for lower-triangular ``L`` (..., n, n), by forward substitution.

    Elementwise on every backend: numpy has no batched triangular solve, and
    the n-step substitution on whole batches costs less than a general solve.
    """
    n = L.shape[-1]
    z: list[Array] = []
    for i in range(n):
        s = b[..., i]
        for k in range(i):
            s = s - L[..., i, k] * z[k]
        z.append(s / L[..., i, i])
    return stack(z, axis=-1)


def qr_r(A: Array) -> Array:
    """Triangular factor ``R`` (..., n, n) of the QR decomposition of each ``A`` (..., N, n), N >= n.

    ``R^T R = A^T A``; the signs of R's diagonal are not normalised. numpy:
    ``np.linalg.qr`` (mode 'r': no Q formed), which loops LAPACK's geqrf over
    the leading axes; compiled backends: :func:`qr_r_unrolled`. jax.numpy's
    ``linalg.qr`` also batches (a trials-last array would move its trial axis
    to the front for it), but its LAPACK call inside the sharded loop over two
    host devices never returned (jaxlib 0.10.2, 64 trials per device; 16
    were fine): the XLA:CPU thread pool wedges, as other projects report.
    """
    xp = namespace(A)
    if xp is np:
        return np.linalg.qr(A, mode="r")
    return qr_r_unrolled(A)


def qr_r_unrolled(A: Array) -> Array:
    """:func:`qr_r` by Householder reflections written out column by column, each entry an array over the batch.

    Reflection k maps the active part ``x`` of column k to ``alpha e_1`` with
    ``alpha = -sign(x_0) |x|`` (no cancellation in ``x_0 - alpha``) and is
    applied to the columns right of it; a zero column gives a zero row of R.
    """
    xp = namespace(A)
    n = A.shape[-1]
    cols = [A[..., :, j] for j in range(n)]  # active parts, (..., N - k) at step k
    R: list[list[Array]] = [[None] * n for _ in range(n)]
    for k in range(n):
        x = cols[k]
        norm = xp.sqrt(xp.sum(x * x, axis=-1))
        x0 = x[..., 0]
        alpha = xp.where(x0 >= 0.0, -norm, norm)
        v = xp.concat([(x0 - alpha)[..., None], x[..., 1:]], axis=-1)
        vv = 2.0 * norm * (norm + xp.abs(x0))  # v^T v
        beta = xp.where(vv > 0.0, 2.0 / xp.where(vv > 0.0, vv, 1.0), 0.0)
        R[k][k] = alpha
        for j in range(k + 1, n):
            y = cols[j]
            y = y - (beta * xp.sum(v * y, axis=-1))[..., None] * v
            R[k][j] = y[..., 0]
            cols[j] = y[..., 1:]
    zero = 0.0 * A[..., 0, 0]
    return stack([stack([R[i][j] if j >= i else zero for j in range(n)], axis=-1) for i in range(n)], axis=-2)
