"""Planar two-link arm: dynamics, kinematics and one RK4 step (docs/equations.md#the-2-link-arm).

All functions are pure and batch-first: every argument may carry leading batch
axes ``...`` (trials, sigma points, Monte Carlo samples), which broadcast.

Conventions (units SI):

* ``q``   (..., 2)  joint angles [rad], ``q = [q1, q2]``, q2 is the elbow.
* ``w``   (..., 2)  joint rates [rad/s].
* ``x``   (..., 4)  plant state ``[q1, q2, w1, w2]``.
* ``abd`` (..., 3)  dynamic parameters ``[a, b, d]`` [kg m^2] (the paper's
  alpha, beta, delta, eq. 18).
* ``lengths`` (..., 2)  link lengths ``[L1, L2]`` [m].
* ``u``   (..., 2)  joint torques [N m].

The arm moves in the horizontal plane, so there is no gravity term.
"""

from __future__ import annotations

from typing import Any

from robustrack.core.primitives import matmul, rk4, sincos, stack
from robustrack.core.xp import namespace

Array = Any

__all__ = [
    "abd_from_physical",
    "coriolis",
    "forward_dynamics",
    "forward_kinematics",
    "jacobian",
    "jacobian_det",
    "jdot_w",
    "kinetic_energy",
    "mass_matrix",
    "plant_derivative",
    "rk4_step",
]


def abd_from_physical(
    L1: float, r1: float, r2: float, m1: float, m2: float, I1: float, I2: float
) -> tuple[float, float, float]:
    """Independent dynamic parameters (a, b, d) from the 8 physical ones (eq. 18).

    ``a = I1 + I2 + m1 r1^2 + m2 (L1^2 + r2^2)``, ``b = m2 L1 r2``,
    ``d = I2 + m2 r2^2``, all in kg m^2. (L2 does not enter the dynamics.)
    """
    a = I1 + I2 + m1 * r1**2 + m2 * (L1**2 + r2**2)
    b = m2 * L1 * r2
    d = I2 + m2 * r2**2
    return a, b, d


def mass_matrix(q: Array, abd: Array) -> Array:
    """Mass matrix ``M(q)`` (..., 2, 2) [kg m^2]: [[a + 2b c2, d + b c2], [d + b c2, d]]."""
    _, c2 = sincos(q[..., 1])
    a, b, d = abd[..., 0], abd[..., 1], abd[..., 2]
    m11 = a + 2.0 * b * c2
    m12 = d + b * c2
    m22 = d + 0.0 * c2
    return stack([stack([m11, m12], axis=-1), stack([m12, m22], axis=-1)], axis=-2)


def coriolis(q: Array, w: Array, abd: Array) -> Array:
    """Coriolis/centripetal torque ``C(q, w) w`` (..., 2) [N m].

    ``C(q, w) w = b s2 [-(2 w1 w2 + w2^2), w1^2]``: the paper's eq. 25, whose ``M dq/dt + C q`` is a typo
    (docs/equations.md#departures-from-the-printed-paper, D18).
    """
    bs2 = abd[..., 1] * sincos(q[..., 1])[0]
    w1, w2 = w[..., 0], w[..., 1]
    return stack([-bs2 * (2.0 * w1 * w2 + w2 * w2), bs2 * w1 * w1], axis=-1)


def forward_dynamics(q: Array, w: Array, u: Array, abd: Array) -> Array:
    """Joint accelerations ``dw/dt = M^-1 (u - C w)`` (..., 2) [rad/s^2].

    The 2x2 inverse is written out: det M = a d - d^2 - b^2 c2^2, which is
    positive for any physical arm (a - d = I1 + m1 r1^2 + m2 L1^2 > b^2 / d).
    """
    dw1, dw2 = _accelerations(
        q[..., 1], w[..., 0], w[..., 1], u[..., 0], u[..., 1], abd[..., 0], abd[..., 1], abd[..., 2]
    )
    return stack([dw1, dw2], axis=-1)


def plant_derivative(x: Array, u: Array, abd: Array) -> Array:
    """Time derivative of the plant state ``[w, M^-1 (u - C w)]`` (..., 4)."""
    return _derivative(x, u[..., 0], u[..., 1], abd[..., 0], abd[..., 1], abd[..., 2])


def _accelerations(
    q2: Array, w1: Array, w2: Array, u1: Array, u2: Array, a: Array, b: Array, d: Array
) -> tuple[Array, Array]:
    # M^-1 (u - C w) on split components: the one place the equation of motion is written.
    s2, c2 = sincos(q2)
    bs2 = b * s2
    bc2 = b * c2
    r1 = u1 + bs2 * w2 * (2.0 * w1 + w2)
    r2 = u2 - bs2 * w1 * w1
    m11 = a + 2.0 * bc2
    m12 = d + bc2
    inv_det = 1.0 / (m11 * d - m12 * m12)
    return (d * r1 - m12 * r2) * inv_det, (m11 * r2 - m12 * r1) * inv_det


def _derivative(x: Array, u1: Array, u2: Array, a: Array, b: Array, d: Array) -> Array:
    # The RK4 stage: parameters and torque arrive pre-split, one stack per call.
    w1, w2 = x[..., 2], x[..., 3]
    dw1, dw2 = _accelerations(x[..., 1], w1, w2, u1, u2, a, b, d)
    return stack([w1, w2, dw1, dw2], axis=-1)


def rk4_step(x: Array, u: Array, abd: Array, dt: float, substeps: int = 1) -> Array:
    """Advance the plant by ``dt`` [s] with classic RK4, torque held constant.

    ``substeps`` RK4 steps of ``dt / substeps`` each (the truth may use several,
    the filter's process model uses one). Returns the new state (..., 4).
    """
    # The parameters and the torque are constant over the step: split them once.
    args = (u[..., 0], u[..., 1], abd[..., 0], abd[..., 1], abd[..., 2])
    return rk4(lambda s: _derivative(s, *args), x, dt, substeps)


def kinetic_energy(x: Array, abd: Array) -> Array:
    """Kinetic energy ``T = w^T M(q) w / 2`` (...,) [J] (eq. 17)."""
    xp = namespace(x, abd)
    w = x[..., 2:4]
    mw = matmul(mass_matrix(x[..., 0:2], abd), w[..., None])[..., 0]
    return 0.5 * xp.sum(w * mw, axis=-1)


def forward_kinematics(q: Array, lengths: Array) -> Array:
    """End-effector position ``z = [L1 c1 + L2 c12, L1 s1 + L2 s12]`` (..., 2) [m]."""
    q1 = q[..., 0]
    q12 = q1 + q[..., 1]
    L1, L2 = lengths[..., 0], lengths[..., 1]
    s1, c1 = sincos(q1)
    s12, c12 = sincos(q12)
    return stack([L1 * c1 + L2 * c12, L1 * s1 + L2 * s12], axis=-1)


def jacobian(q: Array, lengths: Array) -> Array:
    """Jacobian ``J = dz/dq`` (..., 2, 2) [m/rad]."""
    q1 = q[..., 0]
    q12 = q1 + q[..., 1]
    L1, L2 = lengths[..., 0], lengths[..., 1]
    s1, c1 = sincos(q1)
    s12, c12 = sincos(q12)
    row0 = stack([-L1 * s1 - L2 * s12, -L2 * s12], axis=-1)
    row1 = stack([L1 * c1 + L2 * c12, L2 * c12], axis=-1)
    return stack([row0, row1], axis=-2)


def jacobian_det(q: Array, lengths: Array) -> Array:
    """``det J = L1 L2 sin(q2)`` (...,) [m^2]: zero at the elbow singularities q2 = 0, pi."""
    xp = namespace(q, lengths)
    return lengths[..., 0] * lengths[..., 1] * xp.sin(q[..., 1])


def jdot_w(q: Array, w: Array, lengths: Array) -> Array:
    """``(dJ/dt) w`` (..., 2) [m/s^2], the velocity-product part of d2z/dt2.

    ``d2z/dt2 = J dw/dt + (dJ/dt) w`` with
    ``(dJ/dt) w = -[L1 c1 w1^2 + L2 c12 (w1+w2)^2, L1 s1 w1^2 + L2 s12 (w1+w2)^2]``.
    """
    q1 = q[..., 0]
    q12 = q1 + q[..., 1]
    L1, L2 = lengths[..., 0], lengths[..., 1]
    w1sq = w[..., 0] * w[..., 0]
    w12 = w[..., 0] + w[..., 1]
    w12sq = w12 * w12
    s1, c1 = sincos(q1)
    s12, c12 = sincos(q12)
    return stack(
        [
            -(L1 * c1 * w1sq + L2 * c12 * w12sq),
            -(L1 * s1 * w1sq + L2 * s12 * w12sq),
        ],
        axis=-1,
    )
