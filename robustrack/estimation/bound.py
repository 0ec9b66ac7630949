"""The posterior Cramer-Rao bound's recursion and the measurements' Fisher information, as pure batch-first maths.

**The bound** (Tichavsky, Muravchik and Nehorai, "Posterior Cramer-Rao bounds for discrete-time nonlinear
filtering", IEEE Trans. Signal Processing 46(5), 1998). For ``x_{k+1} = f(x_k) + v_k``, ``v ~ N(0, Q)``, and
``y_k = h(x_k) + e_k``, ``e ~ N(0, R)``, its information matrix obeys, in the form for additive Gaussian noise,

    J_{k+1} = (Q + F_k J_k^-1 F_k^T)^-1 + H_{k+1}^T R^-1 H_{k+1},

which needs no ``Q^-1`` (the joint angles carry no process noise: ``Q`` is singular, and the general
recursion's ``D11 = E[F^T Q^-1 F]`` does not exist). It is run here in covariance form, ``B = J^-1``:

    B-  = F B F^T + Q                                   (:func:`predict`)
    B   = B- - B- H^T (H B- H^T + R)^-1 H B-            (:func:`update`, Joseph form)

that is, the Kalman filter's Riccati recursion with the Jacobians ``F = df/dx``, ``H = dh/dx`` taken on the
*true* state (robustrack.studies.identify evaluates them on each trial's true trajectory), starting from the
prior's covariance. With ``F`` and ``H`` fixed (a linear model) ``B`` is exactly the Kalman filter's
covariance; along a nonlinear trajectory it is the bound with the expectations over the state replaced by
their values on that trajectory (no ``Q^-1``, no averaging inside the recursion), averaged over trials as mean
squares afterwards.

**The measurements' information** about the initial state of a noise-free model (no prior, no process noise):
``I = sum_k Phi_k^T H_k^T R^-1 H_k Phi_k``, ``Phi_{k+1} = F_k Phi_k``, ``Phi_0 = I`` (:func:`fisher_step`); its
parameter block with the joint states as nuisance is :func:`schur`'s complement.

Shapes: ``B``, ``F``, ``Phi``, ``I`` (..., n, n); ``H`` (..., m, n); ``r`` (..., m) the noise variances (R diagonal).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from robustrack.core.primitives import matmul
from robustrack.core.xp import namespace
from robustrack.estimation.ukf import symmetrise

Array = Any

__all__ = ["add_information", "fisher_step", "predict", "schur", "update", "weak_directions"]


def predict(B: Array, F: Array, Q: Array) -> Array:
    """``F B F^T + Q`` (..., n, n): the bound through one step of the process."""
    xp = namespace(B, F)
    return symmetrise(matmul(matmul(F, B), xp.matrix_transpose(F)) + Q)


def update(B: Array, H: Array, r: Array) -> Array:
    """The bound after a measurement of Jacobian ``H`` (..., m, n) and noise variances ``r`` (..., m).

    Joseph form ``(I - K H) B (I - K H)^T + K R K^T`` with ``K = B H^T S^-1``, ``S = H B H^T + R``: the
    information ``H^T R^-1 H`` added, without inverting ``B``; symmetric and positive semi-definite in floating
    point.
    """
    xp = namespace(B, H, r)
    Ht = xp.matrix_transpose(H)
    BHt = matmul(B, Ht)
    R = r[..., :, None] * xp.eye(r.shape[-1], dtype=B.dtype)
    S = matmul(H, BHt) + R
    K = xp.matrix_transpose(xp.linalg.solve(S, xp.matrix_transpose(BHt)))  # S symmetric
    A = xp.eye(B.shape[-1], dtype=B.dtype) - matmul(K, H)
    KRKt = matmul(matmul(K, R), xp.matrix_transpose(K))
    return symmetrise(matmul(matmul(A, B), xp.matrix_transpose(A)) + KRKt)


def add_information(B: np.ndarray, info: np.ndarray) -> np.ndarray:
    """``(B^-1 + info)^-1`` (n, n): the bound after measurements of (expected) information ``info`` (numpy)."""
    J = np.linalg.inv(B) + info
    out = np.linalg.inv(J)
    return 0.5 * (out + out.T)


def fisher_step(info: Array, Phi: Array, H: Array, r: Array) -> Array:
    """``info + (H Phi)^T R^-1 (H Phi)``: a measurement's information about the initial state (..., n, n)."""
    xp = namespace(info, Phi, H, r)
    G = matmul(H, Phi)
    return info + matmul(xp.matrix_transpose(G), G / r[..., :, None])


def schur(info: np.ndarray, nuisance: slice) -> np.ndarray:
    """The information (..., k, k) about the states outside ``nuisance`` when those are unknown too:
    ``I_pp - I_pn I_nn^+ I_np`` (pseudo-inverse: a nuisance the measurements cannot see costs nothing)."""
    n = info.shape[-1]
    keep = [i for i in range(n) if not (nuisance.start or 0) <= i < nuisance.stop]
    I_pp, I_pn = info[..., keep, :][..., :, keep], info[..., keep, nuisance]
    I_nn = info[..., nuisance, nuisance]
    return I_pp - I_pn @ np.linalg.pinv(I_nn, hermitian=True) @ np.swapaxes(I_pn, -1, -2)


#: An eigenvalue of the scaled information below this fraction of the largest is a direction the measurements
#: do not see (the central differences' Jacobians are good to about 1e-10 relative: docs/identify.md).
RANK_TOL = 1e-8


def weak_directions(info: np.ndarray, names: tuple[str, ...], scale: np.ndarray) -> dict[str, Any]:
    """The rank, condition number and weak directions of the information ``info`` (k, k) about parameters
    ``names`` of magnitudes ``scale`` (k,) (their nominal values: the information about relative changes).

    A direction is written in the parameters' names with coefficients of their relative changes, scaled so the
    largest is 1 (``"L1 + 0.98 L2"``); the unobservable ones (eigenvalue below :data:`RANK_TOL` of the largest)
    and the weakest observable one.
    """
    D = np.diag(scale)
    lam, V = np.linalg.eigh(D @ info @ D)
    top = max(float(lam[-1]), 0.0)
    seen = lam > RANK_TOL * top
    rank = int(seen.sum())
    words = [_direction(V[:, i], names) for i in range(len(lam))]
    return {
        "rank": rank,
        "size": len(names),
        "condition_number": float(lam[-1] / lam[0]) if rank == len(names) else None,
        "eigenvalues": [float(v) for v in lam],
        "unobservable": [w for w, s in zip(words, seen, strict=True) if not s],
        "weakest": words[int(np.argmax(seen))] if rank else None,
    }


def _direction(v: np.ndarray, names: tuple[str, ...], floor: float = 0.05) -> str:
    """``v`` in names: ``"L1 + 0.98 L2"``, the largest coefficient 1 and those under ``floor`` of it dropped."""
    v = v / v[np.argmax(np.abs(v))]
    out = ""
    for c, name in zip(v, names, strict=True):
        if abs(c) < floor:
            continue
        mag = "" if abs(abs(c) - 1.0) < 5e-3 else f"{abs(c):.2g} "
        sign = "-" if c < 0 else "+"
        out += f"{'' if not out and sign == '+' else f' {sign} ' if out else '-'}{mag}{name}"
    return out
