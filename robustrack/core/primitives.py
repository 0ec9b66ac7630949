"""Small-matrix and trigonometric primitives of the hot loop, in the form that is fastest on each platform.

The maths modules call these instead of ``xp.sin``, ``xp.matmul``,
``xp.linalg.cholesky``: the operation is the same everywhere, but the
fastest way to compute it is not (docs/performance.md). Each primitive has
two forms:

* **library**: the namespace's own routine (``sin``/``cos``, ``matmul``,
  ``linalg.cholesky``): few calls, each on a whole batch;
* **elementwise**: a polynomial ``sincos`` (:func:`sincos_poly`), a
  column-by-column Cholesky, unrolled matrix products, written in plain
  array arithmetic. With the trial axis stored last
  (``robustrack.sim.backend_jax``), each is one vectorised loop across trials.

Which form runs is chosen per platform (numpy, XLA CPU, XLA GPU, other) by
:data:`PLATFORM_FORMS`, from the measurements cited there, and can be
overridden with ``ROBUSTRACK_PRIMITIVES`` (:func:`configure`). The
elementwise versions are plain array-API code, so the tests run them on
numpy too and compare them with numpy's routines (``tests/test_primitives.py``).
Shapes: ``(..., n, n)`` matrices and ``(..., n)`` vectors with any leading
batch axes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import array_api_compat
import numpy as np

from robustrack.core.trials_last import Namespace as TrialsLastNamespace
from robustrack.core.xp import namespace

Array = Any

__all__ = [
    "FORMS",
    "PLATFORM_FORMS",
    "PRIMITIVES",
    "cholesky_columns",
    "cholesky_lower",
    "configure",
    "forms",
    "matmul",
    "matmul_unrolled",
    "platform",
    "qr_r",
    "qr_r_unrolled",
    "rk4",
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

#: The primitives with two forms (:func:`solve_lower` and :func:`stack` have one form everywhere).
PRIMITIVES = ("sincos", "matmul", "weighted_cov", "cholesky")
FORMS = ("library", "elementwise")
_LIBRARY = dict.fromkeys(PRIMITIVES, "library")

#: The form of each primitive on each platform. Measurements: docs/performance.md, on this 2-core VM.
PLATFORM_FORMS: dict[str, dict[str, str]] = {
    # numpy pays about 0.3-1 us per call whatever the array (scripts/numpy_step_floor.py): the polynomial
    # sincos is about 30 calls against 2, the unrolled 9x9 Cholesky about 130 against one batched LAPACK call.
    "numpy": _LIBRARY,
    # XLA CPU, trials stored last (scripts/bench_kernels.py, 512 trials, per core; docs/performance.md): float64
    # sin + cos 16.7 ns an element (XLA's are scalar) against 3.3 for the polynomial; Cholesky 0.35 us a 9x9
    # matrix (one LAPACK call per trial) against 0.10 unrolled; covariance of 19 sigma points 0.67 us against
    # 0.055; a (9x2)(2x9) product 0.062 against 0.008; the whole step 5.9 us a trial in the library forms
    # against 3.0. The covariance only up to COV_ELEMENTWISE_MAX states (below).
    "xla-cpu": dict.fromkeys(PRIMITIVES, "elementwise"),
    # XLA GPU: not measured (no GPU here). The library forms, because what makes the elementwise forms win on
    # the CPU does not hold there: GPU sin/cos are vectorised, and cuSOLVER/cuBLAS factor and multiply whole
    # batches in one call; the unrolled forms also compile 5-9 s (docs/performance.md). Measure with
    # scripts/bench_kernels.py and ROBUSTRACK_PRIMITIVES before changing this.
    "xla-gpu": _LIBRARY,
    # Anything else (TPU, other array-API libraries): the standard's functions, the portable choice.
    "other": _LIBRARY,
}

_active: dict[str, dict[str, bool]] | None = None  # platform -> primitive -> elementwise?


def configure(spec: str | None = None) -> dict[str, dict[str, str]]:
    """Apply the platform table with the override ``spec`` (None: ``$ROBUSTRACK_PRIMITIVES``); return the result.

    ``spec`` is a comma-separated list of ``[PLATFORM:][PRIMITIVE=]FORM``
    entries, applied in order; without a platform an entry applies to every
    platform, without a primitive to every primitive. E.g. ``library`` (the
    library forms everywhere), ``xla-gpu:elementwise``,
    ``xla-cpu:cholesky=library``. Raises ``ValueError`` naming a bad entry.
    The choice is read when a program is traced (JAX) or run (numpy), so it
    is set before the run; worker processes read the environment variable.
    """
    global _active
    import os

    text = os.environ.get("ROBUSTRACK_PRIMITIVES", "") if spec is None else spec
    table = {p: dict(f) for p, f in PLATFORM_FORMS.items()}
    for entry in (e.strip() for e in text.split(",") if e.strip()):
        where, _, what = entry.rpartition(":")
        name, _, form = what.rpartition("=")
        platforms = [where] if where else list(table)
        names = [name] if name else list(PRIMITIVES)
        if form not in FORMS or any(p not in table for p in platforms) or any(n not in PRIMITIVES for n in names):
            raise ValueError(
                f"ROBUSTRACK_PRIMITIVES: {entry!r} is not [PLATFORM:][PRIMITIVE=]FORM with PLATFORM one of "
                f"{', '.join(table)}, PRIMITIVE one of {', '.join(PRIMITIVES)}, FORM one of {', '.join(FORMS)}"
            )
        for p in platforms:
            for n in names:
                table[p][n] = form
    _active = {p: {n: f == "elementwise" for n, f in row.items()} for p, row in table.items()}
    return table


def forms() -> dict[str, dict[str, str]]:
    """The forms in effect, per platform and primitive (the table with the override applied)."""
    active = _active if _active is not None else _configured()
    return {p: {n: FORMS[int(e)] for n, e in row.items()} for p, row in active.items()}


def _configured() -> dict[str, dict[str, bool]]:
    configure()
    assert _active is not None
    return _active


def platform(xp: Any) -> str:
    """The platform key of :data:`PLATFORM_FORMS` for the array namespace ``xp``.

    JAX arrays count as the default backend's platform (the JAX driver runs
    on ``jax.devices()``, the default backend's devices).
    """
    if xp is np:
        return "numpy"
    inner = xp._xp if type(xp) is TrialsLastNamespace else xp
    if inner is np or array_api_compat.is_numpy_namespace(inner):
        return "numpy"
    if array_api_compat.is_jax_namespace(inner):
        import jax  # already imported: its arrays are here

        backend = jax.default_backend()
        return "xla-cpu" if backend == "cpu" else "xla-gpu" if backend in ("gpu", "cuda", "rocm") else "other"
    return "other"


def _elementwise(name: str, xp: Any) -> bool:
    """Whether primitive ``name`` takes its elementwise form for namespace ``xp``."""
    active = _active if _active is not None else _configured()
    return active[platform(xp)][name]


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
    """``(sin x, cos x)`` elementwise [rad]: the namespace's ``sin``/``cos`` or :func:`sincos_poly`."""
    xp = namespace(x)
    if _elementwise("sincos", xp):
        return sincos_poly(x)
    return xp.sin(x), xp.cos(x)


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
    """``a @ b`` over the last two axes, batch axes broadcast: ``xp.matmul`` or :func:`matmul_unrolled`."""
    xp = namespace(a, b)
    if _elementwise("matmul", xp):
        return matmul_unrolled(a, b)
    return xp.matmul(a, b)


def matmul_unrolled(a: Array, b: Array) -> Array:
    """``a @ b`` as a broadcast product summed over the inner axis (XLA fuses it into one loop)."""
    xp = namespace(a, b)
    return xp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


#: The largest ``m`` whose covariance takes the elementwise form where the platform's table asks for it: the
#: unrolled form is m (m + 1) / 2 sums, which XLA compiles one by one. On XLA CPU in the JAX driver (trials
#: last), 9 states: the unrolled form's step 13 % faster than one product; 14 (the 3-link arm): the product
#: as fast and its compilation 15 % shorter (docs/performance.md, "Where a cold compilation goes").
COV_ELEMENTWISE_MAX = 12


def weighted_cov(dev: Array, w: Array) -> Array:
    """``sum_i w_i dev_i dev_i^T`` (..., m, m), exactly symmetric; deviations ``dev`` (..., N, m), weights (N,).

    The elementwise form only up to ``m = COV_ELEMENTWISE_MAX``; a larger one always the product.
    """
    xp = namespace(dev)
    if _elementwise("weighted_cov", xp) and dev.shape[-1] <= COV_ELEMENTWISE_MAX:
        return weighted_cov_unrolled(dev, w)
    cov = xp.matmul(xp.matrix_transpose(dev * w[:, None]), dev)
    return 0.5 * (cov + xp.matrix_transpose(cov))


def weighted_cov_unrolled(dev: Array, w: Array) -> Array:
    """:func:`weighted_cov` entry by entry over the lower triangle, each a sum over the N points."""
    xp = namespace(dev)
    m = dev.shape[-1]
    dw = dev * w[:, None]
    low = {(a, b): xp.sum(dw[..., :, a] * dev[..., :, b], axis=-1) for a in range(m) for b in range(a + 1)}
    return stack([stack([low[max(a, b), min(a, b)] for b in range(m)], axis=-1) for a in range(m)], axis=-2)


def cholesky_lower(P: Array) -> Array:
    """Lower Cholesky factor of ``P`` (..., n, n); NaN where ``P`` is not positive definite.

    ``xp.linalg.cholesky`` (numpy's batched LAPACK raises instead: callers
    catch it) or :func:`cholesky_columns`.
    """
    xp = namespace(P)
    if _elementwise("cholesky", xp):
        return cholesky_columns(P)
    return xp.linalg.cholesky(P)


def cholesky_columns(P: Array) -> Array:
    """Cholesky factor column by column (left-looking), each column one array over its rows and the batch.

    Column j of ``L`` is ``v / sqrt(v_0)`` with ``v = P[j:, j] - L[j:, :j] L[j, :j]``:
    n vector steps, not the n^3 / 6 scalar entries of a Cholesky written out
    entry by entry, which XLA compiled 2.4 times longer at 14 x 14 and ran
    slower (``python scripts/bench_kernels.py``, docs/performance.md). Only
    the lower triangle of ``P`` is read. A non-positive pivot gives NaN
    (square root of a negative number), which propagates to every later
    column, so a finiteness check on the result detects it.
    """
    xp = namespace(P)
    n = P.shape[-1]
    cols: list[Array] = []  # column j: rows j .. n-1
    for j in range(n):
        v = P[..., j:, j]
        if j:
            below = stack([c[..., j - k :] for k, c in enumerate(cols)], axis=-1)  # L[j:, :j]
            v = v - xp.sum(below * below[..., :1, :], axis=-1)
        cols.append(v * (1.0 / xp.sqrt(v[..., 0]))[..., None])
    zero = 0.0 * P[..., :, 0]  # the rows above each column's diagonal
    return stack([xp.concat([zero[..., :j], c], axis=-1) if j else c for j, c in enumerate(cols)], axis=-1)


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


def rk4(deriv: Any, x: Array, dt: float, substeps: int = 1) -> Array:
    """``substeps`` classic RK4 steps of ``dt / substeps`` [s] of ``dx/dt = deriv(x)`` (the arms' integrator)."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = deriv(x)
        k2 = deriv(x + (0.5 * h) * k1)
        k3 = deriv(x + (0.5 * h) * k2)
        k4 = deriv(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    return x
