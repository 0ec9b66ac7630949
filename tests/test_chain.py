"""The n-link planar chain against two_link.py's closed forms (n = 2), Pinocchio (n = 1..4) and its invariants."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from robustrack.config.scenario import Scenario
from robustrack.core.trials_last import TrialsLast
from robustrack.model import chain
from robustrack.model import two_link as arm
from robustrack.model.chain import PlanarChain

pytestmark = pytest.mark.unit

try:  # the `pin` package (test extra): the independent rigid-body implementation
    import pinocchio as pin
except ImportError:
    pin = None
needs_pin = pytest.mark.skipif(pin is None, reason="needs Pinocchio: pip install pin")


def _random_chain(rng: np.random.Generator, n: int) -> PlanarChain:
    return PlanarChain(
        masses=rng.uniform(0.5, 2.0, n),
        lengths=rng.uniform(0.3, 1.0, n),
        com=rng.uniform(0.05, 0.5, n),
        inertias=rng.uniform(0.01, 0.2, n),
    )


def _states(rng: np.random.Generator, shape: tuple[int, ...], n: int) -> tuple[np.ndarray, ...]:
    """Joint angles over several turns, rates and accelerations/torques of either sign."""
    return rng.uniform(-7.0, 7.0, (*shape, n)), rng.normal(0.0, 2.0, (*shape, n)), rng.normal(0.0, 2.0, (*shape, n))


# ----------------------------------------------------------------------------- n = 2: two_link.py's closed forms


def test_paper_arm_base_parameters_are_table_4() -> None:
    c = Scenario().spec().chain()
    assert c.n == 2
    np.testing.assert_array_equal(c.base_parameters(), Scenario().plant.abd())
    np.testing.assert_allclose(c.base_parameters(), [0.6225, 0.125, 0.1625], rtol=0, atol=1e-15)
    assert chain.base_parameter_names(2) == ("a1", "b2", "a2")  # the paper's a, b, d
    sc = Scenario().with_overrides(plant={"m2_kg": 1.7, "r2_m": 0.3, "L1_m": 0.6})
    np.testing.assert_allclose(sc.spec().chain().base_parameters(), sc.plant.abd(), rtol=1e-15)


def _two_link_cases() -> dict[str, tuple[Callable[..., np.ndarray], Callable[..., np.ndarray]]]:
    # (generic, closed form) of (q, w, u, beta or abd, lengths).
    return {
        "mass_matrix": (
            lambda q, w, u, p, L: chain.mass_matrix(q, p, L),
            lambda q, w, u, p, L: arm.mass_matrix(q, p),
        ),
        "coriolis": (
            lambda q, w, u, p, L: chain.coriolis(q, w, p, L),
            lambda q, w, u, p, L: arm.coriolis(q, w, p),
        ),
        "forward_dynamics": (
            lambda q, w, u, p, L: chain.forward_dynamics(q, w, u, p, L),
            lambda q, w, u, p, L: arm.forward_dynamics(q, w, u, p),
        ),
        "forward_kinematics": (
            lambda q, w, u, p, L: chain.forward_kinematics(q, L),
            lambda q, w, u, p, L: arm.forward_kinematics(q, L),
        ),
        "jacobian": (lambda q, w, u, p, L: chain.jacobian(q, L), lambda q, w, u, p, L: arm.jacobian(q, L)),
        "jdot_w": (lambda q, w, u, p, L: chain.jdot_w(q, w, L), lambda q, w, u, p, L: arm.jdot_w(q, w, L)),
    }


@pytest.mark.parametrize("name", list(_two_link_cases()))
def test_two_links_equal_arm_closed_forms(name: str) -> None:
    rng = np.random.default_rng(20)
    shape = (7, 30)  # e.g. sigma points x trials, each with its own parameters
    m, L, r, inertia = (rng.uniform(lo, hi, (*shape, 2)) for lo, hi in [(0.5, 2), (0.3, 1), (0.05, 0.5), (0.01, 0.2)])
    beta = chain.base_parameters(m, L, r, inertia)
    abd = np.stack(
        arm.abd_from_physical(L[..., 0], r[..., 0], r[..., 1], m[..., 0], m[..., 1], inertia[..., 0], inertia[..., 1]),
        axis=-1,
    )
    np.testing.assert_allclose(beta, abd, rtol=0, atol=1e-15)
    q, w, u = _states(rng, shape, 2)
    generic, closed = _two_link_cases()[name]
    got, ref = generic(q, w, u, beta, L), closed(q, w, u, abd, L)
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)


# ----------------------------------------------------------------------------- n = 1..4: Pinocchio


def _pinocchio_model(c: PlanarChain) -> tuple[object, int]:
    """The chain as a Pinocchio model of RZ joints, and the id of an end-effector frame at the last link's tip."""
    model = pin.Model()
    parent = 0
    for k in range(c.n):
        offset = np.array([c.lengths[k - 1] if k else 0.0, 0.0, 0.0])
        parent = model.addJoint(parent, pin.JointModelRZ(), pin.SE3(np.eye(3), offset), f"joint{k + 1}")
        # Only I_zz acts on RZ joints; the others are set to a valid value.
        inertia = np.diag([c.inertias[k]] * 3)
        model.appendBodyToJoint(
            parent, pin.Inertia(c.masses[k], np.array([c.com[k], 0.0, 0.0]), inertia), pin.SE3.Identity()
        )
    tip = pin.SE3(np.eye(3), np.array([c.lengths[-1], 0.0, 0.0]))
    frame = model.addFrame(pin.Frame("tip", parent, 0, tip, pin.FrameType.OP_FRAME))
    # Horizontal arm: no gravity (two_link.py). With RZ joints gravity along -z would give no torque either.
    model.gravity = pin.Motion.Zero()
    return model, frame


@needs_pin
@pytest.mark.parametrize("n", [1, 3, 4])
def test_dynamics_equal_pinocchio(n: int) -> None:
    rng = np.random.default_rng(30 + n)
    c = _random_chain(rng, n)
    model, _ = _pinocchio_model(c)
    data = model.createData()
    q, w, dw = _states(rng, (40,), n)
    u = rng.normal(0.0, 2.0, (40, n))
    M, tau, acc = c.mass_matrix(q), c.inverse_dynamics(q, w, dw), c.forward_dynamics(q, w, u)
    for t in range(40):
        M_pin = pin.crba(model, data, q[t])
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T  # crba fills the upper triangle
        np.testing.assert_allclose(M[t], M_pin, rtol=0, atol=1e-10)
        np.testing.assert_allclose(tau[t], pin.rnea(model, data, q[t], w[t], dw[t]), rtol=0, atol=1e-10)
        np.testing.assert_allclose(acc[t], pin.aba(model, data, q[t], w[t], u[t]), rtol=0, atol=1e-10)


@needs_pin
@pytest.mark.parametrize("n", [1, 3, 4])
def test_kinematics_equal_pinocchio(n: int) -> None:
    rng = np.random.default_rng(40 + n)
    c = _random_chain(rng, n)
    model, frame = _pinocchio_model(c)
    data = model.createData()
    q, w, _ = _states(rng, (40,), n)
    pose, J, Jdw = c.forward_kinematics(q, "pose"), c.jacobian(q, "pose"), c.jdot_w(q, w, "pose")
    np.testing.assert_array_equal(c.forward_kinematics(q), pose[..., :2])
    np.testing.assert_array_equal(c.jacobian(q), J[..., :2, :])
    np.testing.assert_array_equal(c.jdot_w(q, w), Jdw[..., :2])
    for t in range(40):
        pin.forwardKinematics(model, data, q[t], w[t], np.zeros(n))
        pin.updateFramePlacements(model, data)
        oMf = data.oMf[frame]
        np.testing.assert_allclose(pose[t, :2], oMf.translation[:2], rtol=0, atol=1e-10)
        phi = np.arctan2(oMf.rotation[1, 0], oMf.rotation[0, 0])
        assert abs(np.angle(np.exp(1j * (pose[t, 2] - phi)))) < 1e-10
        pin.computeJointJacobians(model, data, q[t])
        J_pin = pin.getFrameJacobian(model, data, frame, pin.LOCAL_WORLD_ALIGNED)  # rows vx vy vz wx wy wz
        np.testing.assert_allclose(J[t], J_pin.reshape(6, n)[[0, 1, 5]], rtol=0, atol=1e-10)
        # The tip's classical acceleration at zero joint acceleration is (dJ/dt) w.
        a = pin.getFrameClassicalAcceleration(model, data, frame, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(Jdw[t], [a.linear[0], a.linear[1], a.angular[2]], rtol=0, atol=1e-10)


@needs_pin
@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_base_parameters_are_the_identifiable_ones(n: int) -> None:
    """Pinocchio's regressor of the 10 standard parameters per link has rank 3n - 2 (Gautier & Khalil, planar
    chain without gravity); with the centre of mass on the link's line (no MY), 2n - 1: as many as ``beta``,
    whose regressor spans the same columns (a complete grouping) at full rank (none redundant)."""
    rng = np.random.default_rng(50 + n)
    c = _random_chain(rng, n)
    model, _ = _pinocchio_model(c)
    data = model.createData()
    q, w, dw = _states(rng, (12 * n,), n)
    Y_std = np.vstack([pin.computeJointTorqueRegressor(model, data, *s).copy() for s in zip(q, w, dw, strict=True)])
    Y_base = chain.regressor(q, w, dw, np.asarray(c.lengths)).reshape(-1, 2 * n - 1)
    on_axis = [10 * k + i for k in range(n) for i in (0, 1, 9)]  # m, m c_x, I_zz at the joint
    assert np.linalg.matrix_rank(Y_std) == 3 * n - 2
    assert np.linalg.matrix_rank(Y_std[:, on_axis]) == 2 * n - 1
    assert np.linalg.matrix_rank(Y_base) == 2 * n - 1
    assert np.linalg.matrix_rank(np.hstack([Y_std[:, on_axis], Y_base])) == 2 * n - 1
    standard = np.concatenate([model.inertias[k + 1].toDynamicParameters() for k in range(n)])
    np.testing.assert_allclose(Y_base @ c.base_parameters(), Y_std @ standard, rtol=0, atol=1e-10)


# ----------------------------------------------------------------------------- invariants, any n


def _textbook_mass_matrix(c: PlanarChain, q: np.ndarray) -> np.ndarray:
    """``sum_k m_k Jc_k^T Jc_k + I_k jw_k^T jw_k`` from the physical parameters, one state (n,)."""
    theta = np.cumsum(q)
    e = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    joints = np.vstack([np.zeros(2), np.cumsum(np.asarray(c.lengths)[:, None] * e, axis=0)])
    M = np.zeros((c.n, c.n))
    for k in range(c.n):
        com = joints[k] + c.com[k] * e[k]
        Jc = np.zeros((2, c.n))
        for j in range(k + 1):  # z x (com - joint j)
            d = com - joints[j]
            Jc[:, j] = [-d[1], d[0]]
        jw = (np.arange(c.n) <= k).astype(float)
        M += c.masses[k] * Jc.T @ Jc + c.inertias[k] * np.outer(jw, jw)
    return M


def _dM_complex_step(c: PlanarChain, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Directional derivative of M along ``v`` by complex step: exact to rounding (M is analytic in q)."""
    h = 1e-30
    return c.mass_matrix(q + 1j * h * v).imag / h


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
def test_mass_matrix_invariants_and_physical_form(n: int) -> None:
    rng = np.random.default_rng(60 + n)
    c = _random_chain(rng, n)
    q, _, _ = _states(rng, (200,), n)
    M = c.mass_matrix(q)
    np.testing.assert_array_equal(M, np.swapaxes(M, -1, -2))
    assert np.linalg.eigvalsh(M).min() > 0.0
    for t in range(0, 200, 20):
        np.testing.assert_allclose(M[t], _textbook_mass_matrix(c, q[t]), rtol=0, atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
def test_coriolis_invariants(n: int) -> None:
    rng = np.random.default_rng(70 + n)
    c = _random_chain(rng, n)
    for q, w in zip(*_states(rng, (10,), n)[:2], strict=True):
        Cw, C = c.coriolis(q, w), c.coriolis_matrix(q, w)
        np.testing.assert_allclose(C @ w, Cw, rtol=0, atol=1e-12)
        Mdot = _dM_complex_step(c, q, w)
        S = Mdot - 2.0 * C
        np.testing.assert_allclose(S, -S.T, rtol=0, atol=1e-12)  # passivity
        np.testing.assert_allclose(w @ Mdot @ w, 2.0 * w @ Cw, rtol=0, atol=1e-11)  # dT/dt = w^T u at u = 0
        # (C w)_i = sum_jk (dM_ij/dq_k - dM_jk/dq_i / 2) w_j w_k (Lagrange's equations).
        dM = np.stack([_dM_complex_step(c, q, e) for e in np.eye(n)])  # dM[k] = dM/dq_k
        christoffel = np.einsum("kij,j,k->i", dM, w, w) - 0.5 * np.einsum("ijk,j,k->i", dM, w, w)
        np.testing.assert_allclose(Cw, christoffel, rtol=0, atol=1e-12)


def test_same_base_parameters_same_dynamics() -> None:
    """A point mass dm at joint 3 may belong to link 2's tip or to link 3 (at r = 0): two physical arms, one
    ``beta``, one set of dynamics (computed from the physical parameters as well)."""
    rng = np.random.default_rng(80)
    c = _random_chain(rng, 3)
    (_, m1, m2), (_, r1, r2), (_, i1, i2), l1 = c.masses, c.com, c.inertias, c.lengths[1]
    dm = 0.2 * min(m1, m2)
    # Link 2 without dm at its tip (same first and second moments about joint 2, less the point mass).
    m1b = m1 - dm
    r1b = (m1 * r1 - dm * l1) / m1b
    i1b = i1 + m1 * r1**2 - dm * l1**2 - m1b * r1b**2
    # Link 3 with dm at its joint: same moments about joint 3.
    m2b = m2 + dm
    r2b = m2 * r2 / m2b
    i2b = i2 + m2 * r2**2 - m2b * r2b**2
    other = PlanarChain((c.masses[0], m1b, m2b), c.lengths, (c.com[0], r1b, r2b), (c.inertias[0], i1b, i2b))
    np.testing.assert_allclose(other.base_parameters(), c.base_parameters(), rtol=1e-14)
    q, w, u = _states(rng, (50,), 3)
    np.testing.assert_allclose(other.forward_dynamics(q, w, u), c.forward_dynamics(q, w, u), rtol=0, atol=1e-12)
    for t in range(0, 50, 10):
        np.testing.assert_allclose(_textbook_mass_matrix(other, q[t]), c.mass_matrix(q[t]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(_textbook_mass_matrix(other, q[t]), _textbook_mass_matrix(c, q[t]), atol=1e-12)


# ----------------------------------------------------------------------------- backends


def _all_functions(q: object, w: object, u: object, beta: object, L: object) -> dict[str, object]:
    return {
        "mass_matrix": chain.mass_matrix(q, beta, L),
        "coriolis": chain.coriolis(q, w, beta, L),
        "coriolis_matrix": chain.coriolis_matrix(q, w, beta, L),
        "forward_dynamics": chain.forward_dynamics(q, w, u, beta, L),
        "pose": chain.forward_kinematics(q, L, "pose"),
        "jacobian": chain.jacobian(q, L, "pose"),
        "jdot_w": chain.jdot_w(q, w, L, "pose"),
    }


@pytest.mark.parametrize("n", [2, 3])
def test_trials_last_equals_batch_first(n: int) -> None:
    # The JAX driver's layout; on numpy it also runs the non-numpy paths (polynomial sincos, unrolled solve).
    rng = np.random.default_rng(90 + n)
    c = _random_chain(rng, n)
    q, w, u = _states(rng, (25,), n)
    beta, L = c.base_parameters(), np.asarray(c.lengths)
    ref = _all_functions(q, w, u, beta, L)
    wrapped = _all_functions(*(TrialsLast(np.moveaxis(a, 0, -1)) for a in (q, w, u)), beta, L)
    for name, got in wrapped.items():
        np.testing.assert_allclose(np.moveaxis(got.data, -1, 0), ref[name], rtol=1e-13, atol=1e-13, err_msg=name)


@pytest.mark.parametrize("n", [2, 4])
def test_jax_equals_numpy(n: int) -> None:
    pytest.importorskip("jax")
    from robustrack.sim.backend_jax import setup

    jax = setup()  # x64, as the JAX backend runs
    rng = np.random.default_rng(100 + n)
    c = _random_chain(rng, n)
    q, w, u = _states(rng, (4, 25), n)
    beta = c.base_parameters() * rng.uniform(0.9, 1.1, (4, 25, 2 * n - 1))  # per-trial parameters
    L = np.asarray(c.lengths)
    ref = _all_functions(q, w, u, beta, L)
    got = jax.jit(_all_functions)(*(jax.numpy.asarray(a) for a in (q, w, u, beta, L)))
    for name, value in got.items():
        assert value.dtype == np.float64
        np.testing.assert_allclose(np.asarray(value), ref[name], rtol=1e-13, atol=1e-13, err_msg=name)
    methods = jax.jit(lambda q, w, u: (c.mass_matrix(q), c.forward_dynamics(q, w, u)))(q, w, u)
    np.testing.assert_allclose(methods[0], c.mass_matrix(q), rtol=0, atol=1e-13)
    np.testing.assert_allclose(methods[1], c.forward_dynamics(q, w, u), rtol=0, atol=1e-12)


def test_invalid_chains_are_refused() -> None:
    with pytest.raises(ValueError, match="n values"):
        PlanarChain((1.0, 1.0), (0.5,), (0.2, 0.2), (0.1, 0.1))
    with pytest.raises(ValueError, match="n >= 1"):
        PlanarChain((), (), (), ())
    with pytest.raises(ValueError, match="positive"):
        PlanarChain((1.0, -1.0), (0.5, 0.5), (0.2, 0.2), (0.1, 0.1))
