"""The desired end-effector path and its analytic time derivatives (docs/equations.md#reference-path).

Polar form ``r = r0 + r_amp sin(phi)``, ``phi(t) = phi0 + omega(t) t`` with
``omega(t) = omega0 + omega_dot cos(nu t)``, taken literally (``phi`` is not the
integral of ``omega``), ``z_ref = r [cos phi, sin phi]``. An arm with the
pose task (3 links) also tracks an orientation ``theta(t) = theta0 + theta_amp
sin(theta_nu t)`` (:func:`task_reference`; not in the paper).

An exciting path (``reference.kind: fourier``, robustrack excite) adds to the radius, the polar angle and
the orientation a few harmonics of a base rate ``w``, ``sum_k c_k (1 - cos(k w t))`` (zero, with zero rate,
at t = 0), under a window that is 1 and tapers to 0 over one base period before ``excite_s``: after it the
path is the paper's (:func:`harmonics`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from robustrack.core.primitives import stack
from robustrack.core.xp import namespace

Array = Any

__all__ = ["PathParams", "harmonics", "orientation", "radius", "reference", "task_reference", "wrist"]


@dataclass(frozen=True)
class PathParams:
    """Constants of the reference path; defaults are the paper's (section 4)."""

    r0: float = 0.5  # mean radius [m]
    r_amp: float = 0.3  # radius amplitude [m]
    omega0: float = 0.1  # base angular rate [rad/s]
    omega_dot: float = 0.01  # angular-rate amplitude [rad/s]
    phi0: float = 0.7854  # initial polar angle [rad]
    nu: float = 0.01  # frequency of the angular-rate modulation [rad/s]
    theta0: float = 0.0  # mean end-effector orientation of the pose task [rad]
    theta_amp: float = 0.0  # its amplitude [rad]
    theta_nu: float = 0.0  # its frequency [rad/s]
    harmonics_rate: float = 0.0  # base rate w of the exciting harmonics [rad/s]
    r_harmonics: tuple[float, ...] = ()  # coefficients c_k of the radius [m]
    phi_harmonics: tuple[float, ...] = ()  # of the polar angle [rad]
    theta_harmonics: tuple[float, ...] = ()  # of the orientation [rad]
    excite_s: float = 0.0  # end of the excitation [s]


def _window(t: Array, p: PathParams) -> tuple[Array, Array, Array]:
    """``(w, w', w'')`` of the excitation's window: 1, then a quintic smoothstep to 0 over ``tau`` before
    ``excite_s``; its rate and acceleration vanish at both ends, so the reference's acceleration is continuous."""
    xp = namespace(t)
    # Array maths, not Python's min: the JAX driver traces the path's numbers.
    tau = xp.minimum(0.0 * t + p.excite_s, 0.0 * t + 2.0 * math.pi / p.harmonics_rate)
    start = p.excite_s - tau
    s = xp.clip((t - start) / tau, 0.0, 1.0)
    w = 1.0 - s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
    dw = -30.0 * s * s * (1.0 - s) * (1.0 - s) / tau
    ddw = -60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / (tau * tau)
    return w, dw, ddw


def harmonics(t: Array, p: PathParams, coefficients: tuple[float, ...]) -> tuple[Array, Array, Array]:
    """``(f, f', f'')`` (...,) of ``f = window(t) sum_k c_k (1 - cos(k w t))`` at ``t`` (...,) [s]."""
    xp = namespace(t)
    g, dg, ddg = 0.0 * t, 0.0 * t, 0.0 * t
    for k, c in enumerate(coefficients, start=1):
        wk = k * p.harmonics_rate
        g = g + c * (1.0 - xp.cos(wk * t))
        dg = dg + c * wk * xp.sin(wk * t)
        ddg = ddg + c * wk * wk * xp.cos(wk * t)
    w, dw, ddw = _window(t, p)
    return w * g, dw * g + w * dg, ddw * g + 2.0 * dw * dg + w * ddg


def _phi(t: Array, p: PathParams) -> tuple[Array, Array, Array]:
    xp = namespace(t)
    c = xp.cos(p.nu * t)
    s = xp.sin(p.nu * t)
    phi = p.phi0 + (p.omega0 + p.omega_dot * c) * t
    dphi = p.omega0 + p.omega_dot * c - p.omega_dot * p.nu * t * s
    ddphi = -2.0 * p.omega_dot * p.nu * s - p.omega_dot * p.nu * p.nu * t * c
    if p.phi_harmonics:  # static: the paper's path has none
        h, dh, ddh = harmonics(t, p, p.phi_harmonics)
        phi, dphi, ddphi = phi + h, dphi + dh, ddphi + ddh
    return phi, dphi, ddphi


def _radius(t: Array, p: PathParams, phi: tuple[Array, Array, Array]) -> tuple[Array, Array, Array]:
    """``(r, r', r'')`` (...,) of the polar angle ``phi`` with its derivatives."""
    xp = namespace(t)
    phi_, dphi, ddphi = phi
    sp, cp = xp.sin(phi_), xp.cos(phi_)
    r = p.r0 + p.r_amp * sp
    dr = p.r_amp * cp * dphi
    ddr = -p.r_amp * sp * dphi * dphi + p.r_amp * cp * ddphi
    if p.r_harmonics:
        h, dh, ddh = harmonics(t, p, p.r_harmonics)
        r, dr, ddr = r + h, dr + dh, ddr + ddh
    return r, dr, ddr


def radius(t: Array, p: PathParams) -> Array:
    """Distance of the reference point from the shoulder, ``r(t)`` (...,) [m]."""
    return _radius(t, p, _phi(t, p))[0]


def reference(t: Array, p: PathParams) -> tuple[Array, Array, Array]:
    """``(z_ref, dz_ref/dt, d2z_ref/dt2)``, each (..., 2), at times ``t`` (...,) [s].

    Units m, m/s, m/s^2. With ``u = [cos phi, sin phi]`` and ``v = [-sin phi, cos phi]``:
    ``z' = r' u + r phi' v`` and ``z'' = (r'' - r phi'^2) u + (2 r' phi' + r phi'') v``.
    """
    xp = namespace(t)
    phi, dphi, ddphi = _phi(t, p)
    sp, cp = xp.sin(phi), xp.cos(phi)
    r, dr, ddr = _radius(t, p, (phi, dphi, ddphi))
    u = stack([cp, sp], axis=-1)
    v = stack([-sp, cp], axis=-1)
    z = r[..., None] * u
    dz = dr[..., None] * u + (r * dphi)[..., None] * v
    ddz = (ddr - r * dphi * dphi)[..., None] * u + (2.0 * dr * dphi + r * ddphi)[..., None] * v
    return z, dz, ddz


def orientation(t: Array, p: PathParams) -> tuple[Array, Array, Array]:
    """``(theta, theta', theta'')`` (...,) of the pose task's orientation at ``t`` (...,) [rad, rad/s, rad/s^2]."""
    xp = namespace(t)
    s, c = xp.sin(p.theta_nu * t), xp.cos(p.theta_nu * t)
    out = p.theta0 + p.theta_amp * s, p.theta_amp * p.theta_nu * c, -p.theta_amp * p.theta_nu * p.theta_nu * s
    if not p.theta_harmonics:
        return out
    h = harmonics(t, p, p.theta_harmonics)
    return out[0] + h[0], out[1] + h[1], out[2] + h[2]


def task_reference(t: Array, p: PathParams, task: str = "position") -> tuple[Array, Array, Array]:
    """The task's reference and its derivatives, each (..., 2) for ``"position"`` or (..., 3) for ``"pose"``.

    The pose appends :func:`orientation` to :func:`reference`'s position.
    """
    z, dz, ddz = reference(t, p)
    if task == "position":
        return z, dz, ddz
    xp = namespace(t)
    parts = orientation(t, p)
    return tuple(xp.concat([v, o[..., None]], axis=-1) for v, o in zip((z, dz, ddz), parts, strict=True))  # type: ignore[return-value]


def wrist(t: Array, p: PathParams, last_length: float) -> Array:
    """Where the last joint of a pose-tracking arm is at ``t`` (...,): the reference position less the last
    link, of length ``last_length`` [m], along the orientation theta; (..., 2) [m]."""
    xp = namespace(t)
    z, _, _ = reference(t, p)
    theta, _, _ = orientation(t, p)
    return z - last_length * stack([xp.cos(theta), xp.sin(theta)], axis=-1)
