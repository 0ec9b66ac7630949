"""Feedback-linearising tracking controller with an integral error state (docs/equations.md#controller).

Error state ``x_e = [e'', e', e]`` (each an n_task-vector: (..., 6) for the paper's (x, y)) with
``e' = z_ref - z``, ``e'' = dz_ref/dt - J w`` and ``e`` the integral of ``e'``.
The law, built from estimated quantities (hats),

    u = M^ J^^-1 (d2z_ref/dt2 - (dJ^/dt) w^ - K x^_e) + f^,     f = C(q, w) w,

gives ``e''' = K x_e`` when the estimates are exact. ``K = [K2 K1 K0]`` is
2x6 with negative entries for a stable loop (the paper's K is the default).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from robustrack.core.primitives import matmul, stack
from robustrack.core.xp import namespace
from robustrack.model import two_link as arm
from robustrack.model.arm import ArmModel, TwoLink

Array = Any

__all__ = [
    "PAPER_K",
    "control_law",
    "error_dynamics_matrices",
    "error_state",
    "input_gain_matrix",
    "integrate_error",
    "paper_gain",
]

#: The paper's robust gain (section 4): K2 = -3.7156 I, K1 = -2.3804 I, K0 = -0.4145 I.
PAPER_K: tuple[tuple[float, ...], ...] = (
    (-3.7156, 0.0, -2.3804, 0.0, -0.4145, 0.0),
    (0.0, -3.7156, 0.0, -2.3804, 0.0, -0.4145),
)


def paper_gain(n_out: int = 2) -> np.ndarray:
    """The paper's gains K2, K1, K0 (section 4) on each of ``n_out`` outputs: (n_out, 3 n_out) [1/s^k by block]."""
    k2, k1, k0 = PAPER_K[0][0], PAPER_K[0][2], PAPER_K[0][4]
    return np.kron(np.array([[k2, k1, k0]]), np.eye(n_out)) + 0.0  # + 0.0: no negative zeros


def error_dynamics_matrices(n_out: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """``A`` (3 n_out, 3 n_out) and nominal ``B0`` (3 n_out, n_out) of ``dx_e/dt = A x_e + B U`` (eq. 12).

    ``A = [[0,0,0],[I,0,0],[0,I,0]]`` and ``B0 = [I; 0; 0]`` in n_out x n_out blocks
    (``A = A1 (x) I``, ``B0 = b1 (x) I`` with the per-output chain of integrators
    ``A1``, ``b1``); n_out = 2 (default) is the paper's end-effector (x, y).
    """
    A1 = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    b1 = np.array([[1.0], [0.0], [0.0]])
    eye = np.eye(n_out)
    return np.kron(A1, eye), np.kron(b1, eye)


_PAPER_ARM = TwoLink()


def error_state(
    z_ref: Array,
    dz_ref: Array,
    z_hat: Array,
    q_hat: Array,
    w_hat: Array,
    lengths_hat: Array,
    e_int: Array,
    model: ArmModel = _PAPER_ARM,
) -> Array:
    """Estimated error state ``x^_e = [e'', e', e]`` (..., 3 n_task) of arm ``model`` (default the paper's).

    ``e' = z_ref - z^`` [m], ``e'' = dz_ref/dt - J^ w^`` [m/s], ``e = e_int`` [m s] (orientation rows in rad).
    """
    xp = namespace(z_ref, z_hat, w_hat, e_int)
    jw = matmul(model.jacobian(q_hat, lengths_hat), w_hat[..., None])[..., 0]
    return xp.concat([dz_ref - jw, z_ref - z_hat, e_int], axis=-1)


def integrate_error(e_int: Array, z_ref: Array, z_hat: Array, dt: float) -> Array:
    """Integral error after one step: ``e + dt (z_ref - z^)`` (..., n_task) [m s].

    Forward Euler, consistent with the zero-order-hold torque: the torque of
    step k uses ``e_k``, which holds the errors of steps 0..k-1.
    """
    return e_int + dt * (z_ref - z_hat)


def control_law(
    K: Array,
    x_e: Array,
    ddz_ref: Array,
    q_hat: Array,
    w_hat: Array,
    abd_hat: Array,
    lengths_hat: Array,
    sin_elbow_min: float,
    model: ArmModel = _PAPER_ARM,
) -> tuple[Array, Array]:
    """Joint torque ``u`` (..., n) [N m] and a singularity flag (...,) bool, for arm ``model``.

    ``K`` is (n_task, 3 n_task) or (..., n_task, 3 n_task); ``abd_hat`` the estimated base
    parameters. Near an elbow singularity (``model.singularity`` below ``sin_elbow_min``:
    ``|sin q2^|``) ``J^`` cannot be inverted safely: the flag is raised and the torque set
    to zero instead of a huge value; the caller reports the failure.
    """
    xp = namespace(x_e, ddz_ref, q_hat, w_hat, abd_hat)
    J = model.jacobian(q_hat, lengths_hat)
    singular = model.singularity(q_hat, lengths_hat) < sin_elbow_min
    kx = matmul(K, x_e[..., None])[..., 0]
    v = ddz_ref - model.jdot_w(q_hat, w_hat, lengths_hat) - kx
    jinv_v = solve_square(J, v, singular)
    M = model.mass_matrix(q_hat, abd_hat, lengths_hat)
    u = matmul(M, jinv_v[..., None])[..., 0] + model.coriolis(q_hat, w_hat, abd_hat, lengths_hat)
    u = xp.where(singular[..., None], 0.0 * u, u)
    return u, singular


def solve_square(J: Array, v: Array, singular: Array) -> Array:
    """``J^-1 v`` (..., m) for a 2x2 or 3x3 ``J`` (..., m, m) by its adjugate, written out (elementwise).

    Where ``singular`` (...,) the determinant is replaced by 1 (the caller discards those rows).
    """
    xp = namespace(J, v)
    if J.shape[-1] == 2:
        det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
        safe_det = xp.where(singular, 1.0, det)
        return stack(
            [
                (J[..., 1, 1] * v[..., 0] - J[..., 0, 1] * v[..., 1]) / safe_det,
                (J[..., 0, 0] * v[..., 1] - J[..., 1, 0] * v[..., 0]) / safe_det,
            ],
            axis=-1,
        )

    def e(i: int, j: int) -> Array:
        return J[..., i % 3, j % 3]

    # Cofactors C_ij (cyclic form); J^-1 = C^T / det.
    C = [[e(i + 1, j + 1) * e(i + 2, j + 2) - e(i + 1, j + 2) * e(i + 2, j + 1) for j in range(3)] for i in range(3)]
    det = e(0, 0) * C[0][0] + e(0, 1) * C[0][1] + e(0, 2) * C[0][2]
    safe_det = xp.where(singular, 1.0, det)
    return stack([(C[0][j] * v[..., 0] + C[1][j] * v[..., 1] + C[2][j] * v[..., 2]) / safe_det for j in range(3)], -1)


def input_gain_matrix(q: Array, abd: Array, lengths: Array, abd_hat: Array, lengths_hat: Array) -> Array:
    """Uncertain input matrix ``I~ = J M^-1 M^ J^^-1`` (..., 2, 2) of the error dynamics (eq. 11).

    ``J, M`` at the true parameters, ``J^, M^`` at the estimated ones, all at
    joint angles ``q`` (..., 2). With exact estimates ``I~ = I``; under
    estimation errors ``e''' = I~ K x_e + du``.
    """
    xp = namespace(q, abd, abd_hat)
    J = arm.jacobian(q, lengths)
    J_hat = arm.jacobian(q, lengths_hat)
    MinvMh = xp.linalg.solve(arm.mass_matrix(q, abd), arm.mass_matrix(q, abd_hat))
    # X J^^-1 = (J^^-T X^T)^T: a solve instead of an inverse.
    right = xp.matrix_transpose(xp.linalg.solve(xp.matrix_transpose(J_hat), xp.matrix_transpose(MinvMh)))
    return xp.matmul(J, right)
