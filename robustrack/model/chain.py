"""A planar serial chain of n revolute joints about z, as data: dynamics and kinematics for any n.

Link k (0-based here, 1-based in the docs) runs from joint k to joint k + 1;
it has mass ``m_k`` [kg], length ``l_k`` [m], centre of mass on the link's
line at ``r_k`` [m] from joint k, and inertia ``I_k`` [kg m^2] about its
centre of mass. The arm moves in the horizontal plane: no gravity (as two_link.py).
The derivation and the base parameters are in docs/arm_model.md.

With the absolute link angles ``theta_k = q_0 + ... + q_k`` the kinetic energy
is ``T = theta_dot^T H theta_dot / 2`` with

    H_kk = J_k = I_k + m_k r_k^2 + l_k^2 sum_{j>k} m_j
    H_ab = g_ab cos(theta_b - theta_a),  g_ab = l_a mu_b  (a < b),
    mu_b = m_b r_b + l_b sum_{j>b} m_j,

and ``theta = T q`` (T lower-triangular ones), so ``M = T^T H T``, i.e.
``M_ij = sum_{a>=i, b>=j} H_ab``: every ``cos(q_{a+1} + ... + q_b)``.

The dynamics depend on the physical parameters only through ``2n - 1`` base
parameters, ordered ``beta = [a_0, b_1, a_1, b_2, a_2, ..., b_{n-1}, a_{n-1}]``:

* ``a_k = sum_{j>=k} J_j`` (the constant part of ``M_kk``), and
* ``b_k = l_{k-1} mu_k`` (the coupling of link k with link k - 1),

so for n = 2 ``beta`` is the paper's ``[a, b, d]`` (eq. 18). The other
couplings are ``g_ab = b_b l_a / l_{b-1}``: for n >= 3 the dynamics also
depend on the ratios of the link lengths (for n = 2 not at all).

Shapes (batch axes ``...`` broadcast): ``q``, ``w``, ``u`` (..., n) [rad],
[rad/s], [N m]; ``beta`` (..., 2n - 1) [kg m^2]; ``lengths`` (..., n) [m].
Task outputs: ``"position"`` (x, y) [m] of the end of the last link, or
``"pose"`` (x, y, phi) with ``phi = theta_{n-1}`` [rad].
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from robustrack.core.primitives import sincos, stack
from robustrack.core.xp import namespace

Array = Any
Task = Literal["position", "pose"]

__all__ = [
    "PlanarChain",
    "Task",
    "base_parameter_names",
    "base_parameters",
    "coriolis",
    "coriolis_matrix",
    "forward_dynamics",
    "forward_kinematics",
    "input_gain_matrix",
    "inverse_dynamics",
    "jacobian",
    "jdot_w",
    "length_names",
    "mass_matrix",
    "parameter_names",
    "regressor",
]


# ----------------------------------------------------------------------------- base parameters


def base_parameter_names(n: int) -> tuple[str, ...]:
    """Names of the ``2n - 1`` base parameters, 1-based: ``("a1", "b2", "a2", ...)``; n = 2: the paper's a, b, d."""
    names = ["a1"]
    for k in range(2, n + 1):
        names += [f"b{k}", f"a{k}"]
    return tuple(names)


def length_names(n: int) -> tuple[str, ...]:
    """Names of the link lengths ``("L1", ..., "Ln")``."""
    return tuple(f"L{k}" for k in range(1, n + 1))


def parameter_names(n: int) -> tuple[str, ...]:
    """The model's parameter vector of an n-link chain: the base parameters, then the lengths."""
    return (*base_parameter_names(n), *length_names(n))


def base_parameters(masses: Array, lengths: Array, com: Array, inertias: Array) -> Array:
    """Base parameters ``beta`` (..., 2n - 1) [kg m^2] from the physical ones, each (..., n) (SI units).

    ``a_k = sum_{j>=k} (I_j + m_j r_j^2 + l_j^2 sum_{i>j} m_i)`` and
    ``b_k = l_{k-1} (m_k r_k + l_k sum_{i>k} m_i)``; n = 2 gives eq. (18).
    """
    n = masses.shape[-1]
    m = [masses[..., k] for k in range(n)]
    L, r, inertia = lengths, com, inertias
    outboard = [0.0 * m[0]] * n  # mass of the links beyond link k
    for k in range(n - 2, -1, -1):
        outboard[k] = outboard[k + 1] + m[k + 1]
    J = [inertia[..., k] + m[k] * r[..., k] ** 2 + L[..., k] ** 2 * outboard[k] for k in range(n)]
    a = _suffix(J)
    beta = [a[0]]
    for k in range(1, n):
        mu = m[k] * r[..., k] + L[..., k] * outboard[k]
        beta += [L[..., k - 1] * mu, a[k]]
    return stack(beta, axis=-1)


def _couplings(beta: Array, lengths: Array, n: int) -> tuple[list[Array], dict[tuple[int, int], Array]]:
    """``a_k`` and the couplings ``g_ab = l_a mu_b`` (a < b) from ``beta = [a_0, b_1, a_1, ...]``.

    The adjacent coupling ``g_{b-1,b}`` is ``b_b`` itself, the others ``b_b l_a / l_{b-1}``.
    """
    a = [beta[..., 2 * k] for k in range(n)]
    g: dict[tuple[int, int], Array] = {}
    for j in range(1, n):
        bj = g[j - 1, j] = beta[..., 2 * j - 1]
        for i in range(j - 1):
            g[i, j] = bj * (lengths[..., i] / lengths[..., j - 1])
    return a, g


# ----------------------------------------------------------------------------- angles and sums


def _relative_sincos(q: Array, n: int) -> dict[tuple[int, int], tuple[Array, Array]]:
    """``sin, cos`` of ``theta_b - theta_a = q_{a+1} + ... + q_b`` for a < b, summed from q (no differences)."""
    out = {}
    for a in range(n - 1):
        phi = q[..., a + 1]
        out[a, a + 1] = sincos(phi)
        for b in range(a + 2, n):
            phi = phi + q[..., b]
            out[a, b] = sincos(phi)
    return out


def _cumulative(x: Array, n: int) -> list[Array]:
    """Prefix sums ``x_0 + ... + x_k`` of the last axis, k = 0..n-1 (absolute angles or rates)."""
    out = [x[..., 0]]
    for k in range(1, n):
        out.append(out[-1] + x[..., k])
    return out


def _add(x: Array | None, y: Array | None) -> Array | None:
    # None is a structural zero: no operation spent on it.
    return y if x is None else x if y is None else x + y


def _suffix(v: list[Array | None]) -> list[Array | None]:
    """Suffix sums ``v_k + ... + v_{n-1}`` (the ``T^T`` of ``theta = T q``); None entries are zeros."""
    out = [v[-1]]
    for x in v[-2::-1]:
        out.insert(0, _add(x, out[0]))
    return out


def _congruence(X: dict[tuple[int, int], Array], n: int) -> list[list[Array | None]]:
    """``(T^T X T)_ij = sum_{a>=i, b>=j} X_ab`` as nested lists; ``X`` sparse (missing entries zero)."""
    rows = [_suffix([X.get((a, b)) for b in range(n)]) for a in range(n)]
    cols = [_suffix([rows[a][j] for a in range(n)]) for j in range(n)]
    return [[cols[j][i] for j in range(n)] for i in range(n)]


def _matrix(entries: list[list[Array]]) -> Array:
    return stack([stack(row, axis=-1) for row in entries], axis=-2)


# ----------------------------------------------------------------------------- dynamics


Pairs = dict[tuple[int, int], Array]


@functools.cache
def _mass_plan(n: int) -> dict[tuple[int, int], tuple[tuple[tuple[int, int], float], ...]]:
    """For ``i <= j``: the pairs ``a < b`` in ``M_ij - a_j = sum_{a'>=i, b'>=j, a' != b'} K_a'b'`` and their counts.

    ``K_ab`` (symmetric) enters once through ``(a, b)`` if ``a >= i, b >= j`` and once through
    ``(b, a)`` if ``a >= j``: a static plan per n, so the arithmetic is only the nonzero terms.
    """
    plan = {}
    for i in range(n):
        for j in range(i, n):
            terms = []
            for b in range(n):
                for a in range(b):
                    count = (a >= i and b >= j) + (a >= j)
                    if count:
                        terms.append(((a, b), float(count)))
            plan[i, j] = tuple(terms)
    return plan


@functools.cache
def _coriolis_plan(n: int) -> tuple[tuple[tuple[tuple[int, int], ...], tuple[tuple[int, int], ...]], ...]:
    """For each joint i: the pairs ``a < b`` with ``a >= i`` and those with ``a < i <= b`` (see _coriolis_entries)."""
    pairs = [(a, b) for b in range(n) for a in range(b)]
    return tuple((tuple(p for p in pairs if p[0] >= i), tuple(p for p in pairs if p[0] < i <= p[1])) for i in range(n))


def _mass_entries(q: Array, a: list[Array], g: Pairs, sc: dict) -> list[list[Array]]:
    """``M_ij`` as nested lists: ``a_{max(i,j)}`` plus the cosine terms ``K_ab = g_ab cos(theta_b - theta_a)``."""
    n = len(a)
    K = {p: gp * sc[p][1] for p, gp in g.items()}
    # M_nn = a_n has no q in it: broadcast it over q's batch axes.
    zero = 0.0 * (K[n - 2, n - 1] if n > 1 else q[..., 0])
    rows: list[list[Array]] = [[None] * n for _ in range(n)]
    for (i, j), terms in _mass_plan(n).items():
        m = a[j]
        for p, count in terms:
            m = m + (K[p] if count == 1.0 else count * K[p])
        # Upper triangle computed, lower mirrored: M is symmetric bit for bit.
        rows[i][j] = rows[j][i] = m if terms else m + zero
    return rows


def _coriolis_entries(g: Pairs, sc: dict, rate: list[Array], zero: Array | None) -> list[Array]:
    """``(C w)_i = sum_{a>=i} h_a`` with ``h_a = sum_{b != a} g_ab sin(theta_a - theta_b) theta_dot_b^2``.

    A pair ``a < b`` gives ``h_a -= G theta_dot_b^2``, ``h_b += G theta_dot_a^2`` (``G = g_ab sin(theta_b -
    theta_a)``), so it adds ``G (theta_dot_a^2 - theta_dot_b^2)`` to joints ``i <= a`` and ``G theta_dot_a^2``
    to joints ``a < i <= b``.
    """
    n = len(rate)
    sq = [r * r for r in rate] if n > 1 else []
    G = {p: gp * sc[p][0] for p, gp in g.items()}
    both: dict[tuple[int, int], Array] = {}
    out = []
    for inner, outer in _coriolis_plan(n):
        c = None
        for a, b in inner:
            if (a, b) not in both:
                both[a, b] = G[a, b] * (sq[a] - sq[b])
            c = _add(c, both[a, b])
        for a, b in outer:
            c = _add(c, G[a, b] * sq[a])
        out.append(zero if c is None else c)
    return out


def _parts(q: Array, beta: Array, lengths: Array) -> tuple[list[Array], Pairs, dict]:
    n = q.shape[-1]
    a, g = _couplings(beta, lengths, n)
    return a, g, _relative_sincos(q, n)


def _zero(q: Array, w: Array, beta: Array) -> Array | None:
    # C w of one link is zero, broadcast over every input's batch axes; none needed for n >= 2.
    return 0.0 * (q[..., 0] * w[..., 0]) + 0.0 * beta[..., 0] if q.shape[-1] == 1 else None


def mass_matrix(q: Array, beta: Array, lengths: Array) -> Array:
    """Mass matrix ``M(q)`` (..., n, n) [kg m^2], exactly symmetric.

    ``M_ij = a_{max(i,j)} + sum_{a>=i, b>=j, a != b} g_ab cos(q_{min+1} + ... + q_max)``.
    """
    a, g, sc = _parts(q, beta, lengths)
    return _matrix(_mass_entries(q, a, g, sc))


def coriolis(q: Array, w: Array, beta: Array, lengths: Array) -> Array:
    """Coriolis/centrifugal torque ``C(q, w) w`` (..., n) [N m].

    In absolute angles ``h_a = sum_{b != a} g_ab sin(theta_a - theta_b) theta_dot_b^2``;
    the joint torque is ``T^T h``: ``(C w)_i = sum_{a>=i} h_a``.
    """
    _, g, sc = _parts(q, beta, lengths)
    return stack(_coriolis_entries(g, sc, _cumulative(w, q.shape[-1]), _zero(q, w, beta)), axis=-1)


def coriolis_matrix(q: Array, w: Array, beta: Array, lengths: Array) -> Array:
    """A Coriolis matrix ``C(q, w)`` (..., n, n) [kg m^2/s] with ``C w`` = :func:`coriolis` and ``dM/dt - 2C`` skew.

    In absolute angles ``C_ab = g_ab sin(theta_a - theta_b) theta_dot_b`` (a != b), whose
    ``dH/dt - 2C`` has entries ``-g_ab sin(theta_a - theta_b) (theta_dot_a + theta_dot_b)``:
    skew-symmetric; in joints ``T^T C T``.
    """
    n = q.shape[-1]
    _, g, sc = _parts(q, beta, lengths)
    zero = 0.0 * (q[..., 0] * w[..., 0]) + 0.0 * beta[..., 0]
    rate = _cumulative(w, n)
    X: Pairs = {}
    for (i, j), gij in g.items():
        gs = gij * sc[i, j][0]
        X[i, j] = -gs * rate[j]
        X[j, i] = gs * rate[i]
    S = _congruence(X, n)
    return _matrix([[zero if S[i][j] is None else S[i][j] + zero for j in range(n)] for i in range(n)])


def inverse_dynamics(q: Array, w: Array, dw: Array, beta: Array, lengths: Array) -> Array:
    """Joint torques ``u = M(q) dw + C(q, w) w`` (..., n) [N m] for accelerations ``dw`` [rad/s^2]."""
    n = q.shape[-1]
    a, g, sc = _parts(q, beta, lengths)
    M = _mass_entries(q, a, g, sc)
    c = _coriolis_entries(g, sc, _cumulative(w, n), _zero(q, w, beta))
    tau = [sum((M[i][j] * dw[..., j] for j in range(1, n)), c[i] + M[i][0] * dw[..., 0]) for i in range(n)]
    return stack(tau, axis=-1)


def regressor(q: Array, w: Array, dw: Array, lengths: Array) -> Array:
    """``Y`` (..., n, 2n - 1) with ``inverse_dynamics(q, w, dw, beta, lengths) = Y beta`` (linear in ``beta``)."""
    xp = namespace(q)
    n = q.shape[-1]
    eye = xp.eye(2 * n - 1, dtype=q.dtype)
    cols = [inverse_dynamics(q, w, dw, eye[p], lengths) for p in range(2 * n - 1)]
    return stack(cols, axis=-1)


def forward_dynamics(q: Array, w: Array, u: Array, beta: Array, lengths: Array) -> Array:
    """Joint accelerations ``dw/dt = M^-1 (u - C w)`` (..., n) [rad/s^2].

    ``M`` and ``C w`` share their sines and cosines, and ``M`` (positive definite) is
    solved by ``L D L^T`` written out entry by entry: elementwise arithmetic on every
    backend, fewer operations than a batched LAPACK call of 2x2 to 6x6 matrices costs.
    """
    n = q.shape[-1]
    a, g, sc = _parts(q, beta, lengths)
    M = _mass_entries(q, a, g, sc)
    c = _coriolis_entries(g, sc, _cumulative(w, n), _zero(q, w, beta))
    return stack(_solve_ldl(M, [u[..., i] - c[i] for i in range(n)]), axis=-1)


def _solve_ldl(M: list[list[Array]], r: list[Array]) -> list[Array]:
    """``M^-1 r`` for symmetric positive definite ``M`` (lists of entries) by ``M = L D L^T`` (no pivoting)."""
    n = len(r)
    L: dict[tuple[int, int], Array] = {}
    U: dict[tuple[int, int], Array] = {}  # U_ij = L_ij D_j, kept to save a product per use
    dinv: list[Array] = []
    for j in range(n):
        d = M[j][j]
        for k in range(j):
            d = d - L[j, k] * U[j, k]
        dinv.append(1.0 / d)
        for i in range(j + 1, n):
            s = M[i][j]
            for k in range(j):
                s = s - L[i, k] * U[j, k]
            U[i, j] = s
            L[i, j] = s * dinv[j]
    z: list[Array] = []
    for i in range(n):  # L z = r
        s = r[i]
        for k in range(i):
            s = s - L[i, k] * z[k]
        z.append(s)
    x: list[Array] = [None] * n
    for i in range(n - 1, -1, -1):  # D L^T x = z
        s = z[i] * dinv[i]
        for k in range(i + 1, n):
            s = s - L[k, i] * x[k]
        x[i] = s
    return x


# ----------------------------------------------------------------------------- kinematics


def _link_sincos(q: Array) -> list[tuple[Array, Array]]:
    return [sincos(t) for t in _cumulative(q, q.shape[-1])]


def forward_kinematics(q: Array, lengths: Array, task: Task = "position") -> Array:
    """End-effector ``[x, y]`` (..., 2) [m], or ``[x, y, phi]`` (..., 3) for ``task="pose"``.

    ``x = sum_k l_k cos(theta_k)``, ``y = sum_k l_k sin(theta_k)``, ``phi = theta_{n-1}`` [rad].
    """
    n = q.shape[-1]
    sc = _link_sincos(q)
    x = sum((lengths[..., k] * sc[k][1] for k in range(1, n)), lengths[..., 0] * sc[0][1])
    y = sum((lengths[..., k] * sc[k][0] for k in range(1, n)), lengths[..., 0] * sc[0][0])
    if task == "position":
        return stack([x, y], axis=-1)
    phi = _cumulative(q, n)[-1] + 0.0 * lengths[..., 0]
    return stack([x, y, phi], axis=-1)


def jacobian(q: Array, lengths: Array, task: Task = "position") -> Array:
    """Jacobian of :func:`forward_kinematics`, (..., 2, n) [m/rad] or (..., 3, n) for ``"pose"``.

    ``dx/dq_j = -sum_{k>=j} l_k sin(theta_k)``, ``dy/dq_j = sum_{k>=j} l_k cos(theta_k)``, ``dphi/dq_j = 1``.
    """
    n = q.shape[-1]
    sc = _link_sincos(q)
    rx = _suffix([-lengths[..., k] * sc[k][0] for k in range(n)])
    ry = _suffix([lengths[..., k] * sc[k][1] for k in range(n)])
    rows = [stack(rx, axis=-1), stack(ry, axis=-1)]
    if task == "pose":
        one = 1.0 + 0.0 * rx[0]
        rows.append(stack([one] * n, axis=-1))
    return stack(rows, axis=-2)


def jdot_w(q: Array, w: Array, lengths: Array, task: Task = "position") -> Array:
    """``(dJ/dt) w`` (..., 2) [m/s^2] (or (..., 3), last entry 0 [rad/s^2], for ``"pose"``).

    ``-[sum_k l_k cos(theta_k) theta_dot_k^2, sum_k l_k sin(theta_k) theta_dot_k^2]``.
    """
    n = q.shape[-1]
    sc = _link_sincos(q)
    rate = _cumulative(w, n)
    lw2 = [lengths[..., k] * (rate[k] * rate[k]) for k in range(n)]
    ax = -sum((lw2[k] * sc[k][1] for k in range(1, n)), lw2[0] * sc[0][1])
    ay = -sum((lw2[k] * sc[k][0] for k in range(1, n)), lw2[0] * sc[0][0])
    if task == "position":
        return stack([ax, ay], axis=-1)
    return stack([ax, ay, 0.0 * ax], axis=-1)


def input_gain_matrix(
    q: Array, beta: Array, lengths: Array, beta_hat: Array, lengths_hat: Array, task: Task = "position"
) -> Array:
    """Uncertain input matrix ``I~ = J M^-1 M^ J^^-1`` (..., n_out, n_out) of the error dynamics (eq. 11).

    ``J, M`` at the true ``(beta, lengths)``, ``J^, M^`` at the estimated ones, all at
    joints ``q`` (..., n); the task Jacobian must be square (n = 2 "position", n = 3
    "pose"). n = 2 is ``control.input_gain_matrix``; exact estimates give ``I~ = I``.
    """
    xp = namespace(q, beta, beta_hat)
    J = jacobian(q, lengths, task)
    J_hat = jacobian(q, lengths_hat, task)
    MinvMh = xp.linalg.solve(mass_matrix(q, beta, lengths), mass_matrix(q, beta_hat, lengths_hat))
    # X J^^-1 = (J^^-T X^T)^T: a solve instead of an inverse.
    right = xp.matrix_transpose(xp.linalg.solve(xp.matrix_transpose(J_hat), xp.matrix_transpose(MinvMh)))
    return xp.matmul(J, right)


# ----------------------------------------------------------------------------- the model as data


def _floats(values: Sequence[float]) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


@dataclass(frozen=True)
class PlanarChain:
    """An n-link planar arm's physical parameters (SI units), one entry per link, joint 1 at the origin.

    ``masses`` m_k [kg], ``lengths`` l_k [m], ``com`` r_k [m] (joint k to the link's
    centre of mass, on the link's line), ``inertias`` I_k [kg m^2] about the centre
    of mass. The methods evaluate the module's functions with this arm's parameters.
    """

    masses: tuple[float, ...]
    lengths: tuple[float, ...]
    com: tuple[float, ...]
    inertias: tuple[float, ...]

    def __post_init__(self) -> None:
        for name in ("masses", "lengths", "com", "inertias"):
            object.__setattr__(self, name, _floats(getattr(self, name)))
        n = len(self.masses)
        if n < 1 or {len(self.lengths), len(self.com), len(self.inertias)} != {n}:
            raise ValueError("a PlanarChain needs n >= 1 links and n values of each parameter")
        if min(self.masses + self.lengths + self.inertias) <= 0.0 or not all(map(np.isfinite, self.com)):
            raise ValueError("masses, lengths and inertias must be positive, centres of mass finite")

    @classmethod
    def three_link(cls) -> PlanarChain:
        """A nominal 3-link arm (docs/gain.md): masses 1.0, 0.8, 0.5 kg, lengths 0.5, 0.4, 0.25 m.

        Centres of mass at half length, slender-rod inertias ``m l^2 / 12``; base
        parameters ``[a1, b2, a2, b3, a3] = [0.54142, 0.18, 0.13308, 0.025, 0.010417]`` kg m^2.
        """
        m, length = (1.0, 0.8, 0.5), (0.5, 0.4, 0.25)
        return cls(
            m, length, tuple(x / 2 for x in length), tuple(mk * x * x / 12 for mk, x in zip(m, length, strict=True))
        )

    @property
    def n(self) -> int:
        """Number of links (and joints)."""
        return len(self.masses)

    def base_parameters(self) -> np.ndarray:
        """``beta`` (2n - 1,) [kg m^2], ordered as :func:`base_parameter_names`."""
        return base_parameters(*(np.asarray(v) for v in (self.masses, self.lengths, self.com, self.inertias)))

    def _args(self, q: Array) -> tuple[Array, Array]:
        xp = namespace(q)
        return xp.asarray(self.base_parameters()), xp.asarray(np.asarray(self.lengths))

    def mass_matrix(self, q: Array) -> Array:
        """``M(q)`` (..., n, n) [kg m^2]."""
        return mass_matrix(q, *self._args(q))

    def coriolis(self, q: Array, w: Array) -> Array:
        """``C(q, w) w`` (..., n) [N m]."""
        return coriolis(q, w, *self._args(q))

    def coriolis_matrix(self, q: Array, w: Array) -> Array:
        """``C(q, w)`` (..., n, n) with ``dM/dt - 2C`` skew-symmetric."""
        return coriolis_matrix(q, w, *self._args(q))

    def inverse_dynamics(self, q: Array, w: Array, dw: Array) -> Array:
        """``M dw + C w`` (..., n) [N m]."""
        return inverse_dynamics(q, w, dw, *self._args(q))

    def forward_dynamics(self, q: Array, w: Array, u: Array) -> Array:
        """``M^-1 (u - C w)`` (..., n) [rad/s^2]."""
        return forward_dynamics(q, w, u, *self._args(q))

    def forward_kinematics(self, q: Array, task: Task = "position") -> Array:
        """End-effector position (..., 2) [m] or pose (..., 3)."""
        return forward_kinematics(q, self._args(q)[1], task)

    def jacobian(self, q: Array, task: Task = "position") -> Array:
        """Task Jacobian (..., 2 or 3, n)."""
        return jacobian(q, self._args(q)[1], task)

    def jdot_w(self, q: Array, w: Array, task: Task = "position") -> Array:
        """``(dJ/dt) w`` (..., 2 or 3)."""
        return jdot_w(q, w, self._args(q)[1], task)
