"""The square-root UKF against numpy's Cholesky, filterpy's UKF, and robustrack's covariance-form UKF."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import Collect

from robustrack.config.scenario import Scenario
from robustrack.core import trials_last as tl
from robustrack.estimation import srukf, ukf
from robustrack.loop import closed_loop
from robustrack.model import two_link as arm
from robustrack.sim import simulate, system

pytestmark = pytest.mark.unit

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _spd(rng: np.random.Generator, batch: int, n: int) -> np.ndarray:
    G = rng.normal(size=(batch, n, n))
    return G @ np.swapaxes(G, -1, -2) + 0.1 * np.eye(n)


@pytest.mark.parametrize("n", [1, 2, 9])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_chol_update_equals_cholesky_of_rank_one_change(n: int, sign: float) -> None:
    rng = np.random.default_rng(n)
    P = _spd(rng, 6, n)
    S = np.linalg.cholesky(P)
    # A downdate must leave P - v v^T positive definite: v = 0.9 S z with |z| < 1.
    z = rng.normal(size=(6, n))
    z *= 0.9 / np.linalg.norm(z, axis=-1, keepdims=True)
    v = (S @ z[..., None])[..., 0] if sign < 0 else rng.normal(size=(6, n))
    want = np.linalg.cholesky(P + sign * v[..., :, None] * v[..., None, :])
    np.testing.assert_allclose(srukf.chol_update(S, v, sign), want, rtol=0, atol=1e-12)


def test_chol_downdate_past_singular_gives_nan_without_warning() -> None:
    S = np.linalg.cholesky(_spd(np.random.default_rng(0), 3, 4))
    v = S @ np.array([0.6, 0.0, 0.8, 0.3])  # |S^-1 v| > 1: P - v v^T is indefinite
    with np.errstate(all="raise"):
        out = srukf.chol_update(S, v, -1.0)
    assert np.all(np.isnan(out[:, 3, 3])) and np.all(np.isfinite(out[:, :, 0]))


def test_factor_rows_is_the_cholesky_factor_of_the_gram_matrix() -> None:
    rng = np.random.default_rng(1)
    B = rng.normal(size=(5, 27, 9))
    S = srukf.factor_rows(B)
    np.testing.assert_allclose(S, np.linalg.cholesky(np.swapaxes(B, -1, -2) @ B), rtol=0, atol=1e-12)
    # The same through the JAX driver's trials-last layout (QR with the trial axis moved to the front).
    S_last = srukf.factor_rows(tl.wrap(B, np))
    np.testing.assert_allclose(np.moveaxis(tl.unwrap(S_last, 5, np), -1, 0), S, rtol=0, atol=1e-13)


def test_factor_rows_on_jax_equals_numpy() -> None:
    pytest.importorskip("jax")
    from robustrack.sim.backend_jax import setup

    # x64 and the XLA flags as the JAX backend sets them: starting JAX here without them would leave every
    # later JAX test of this process on one device and without the persistent compilation cache's programs.
    setup()
    import jax.numpy as jnp

    B = np.random.default_rng(2).normal(size=(4, 11, 9))
    np.testing.assert_allclose(np.asarray(srukf.factor_rows(jnp.asarray(B))), srukf.factor_rows(B), atol=1e-13)


def test_matrix_root_of_singular_and_full_matrices() -> None:
    Q = np.diag([0.0, 0.0, 4e-6, 4e-6, 1e-12])
    np.testing.assert_array_equal(srukf.matrix_root(Q), np.diag(np.sqrt(np.diag(Q))))
    G = np.random.default_rng(3).normal(size=(4, 2))
    Q = G @ G.T  # rank 2
    root = srukf.matrix_root(Q)
    np.testing.assert_allclose(root @ root.T, Q, rtol=0, atol=1e-14)


def _filterpy_ukf(alpha: float, x0: np.ndarray, P0: np.ndarray, Q: np.ndarray, dt: float) -> tuple[Any, Any]:
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    def fx(s: np.ndarray, dt_: float, u: np.ndarray) -> np.ndarray:
        return np.concatenate([arm.rk4_step(s[:4], u, s[4:7], dt_, 1), s[4:]])

    points = MerweScaledSigmaPoints(9, alpha=alpha, beta=2.0, kappa=0.0)
    f = UnscentedKalmanFilter(dim_x=9, dim_z=2, dt=dt, hx=_h_pos, fx=fx, points=points)
    f.x, f.P, f.Q = x0.copy(), P0.copy(), Q.copy()
    return f, points


def _h_pos(s: np.ndarray) -> np.ndarray:
    return arm.forward_kinematics(s[..., 0:2], s[..., 7:9])


@pytest.mark.parametrize("alpha", [1.0, 0.5])  # Wc0 = 2 and Wc0 = -0.25 (the downdate branch)
def test_srukf_equals_filterpy_step_by_step_on_the_paper_model(alpha: float) -> None:
    """Predict (RK4 with each sigma point's a, b, d), position update, joint update: mean and S S^T per step."""
    pytest.importorskip("filterpy")
    sc = Scenario()
    dt = sc.simulation.dt_s
    x0, P0 = sc.prior_mean(), np.diag(sc.prior_std() ** 2)
    Q = np.diag([0.0, 0.0, 1e-6, 1e-6, 1e-10, 1e-10, 1e-10, 1e-10, 1e-10])
    fp, points = _filterpy_ukf(alpha, x0, P0, Q, dt)
    w = ukf.ukf_weights(9, alpha, 2.0, 0.0)
    assert w.wc0_negative == (alpha == 0.5)
    x, S = x0.copy(), np.linalg.cholesky(P0)
    Q_root = srukf.matrix_root(Q)
    rng = np.random.default_rng(7)
    truth = np.concatenate([[*sc.plant.q0_rad, *sc.plant.w0_rad_s], sc.true_params()])
    std_pos, std_joint = 0.05, 0.01
    for k in range(100):
        u = np.array([np.sin(0.05 * k), 0.5 * np.cos(0.03 * k)])
        y_pos = _h_pos(truth) + std_pos * rng.normal(size=2)
        y_joint = truth[:2] + std_joint * rng.normal(size=2)
        if k:  # filterpy's predict redraws the sigma points from (x, P): sig=None here
            fp.update(y_pos, R=std_pos**2 * np.eye(2))
            x, S, ok = srukf.unscented_update(x, S, _h_pos, y_pos, std_pos * np.eye(2), w)
            assert ok
        fp.sigmas_f = points.sigma_points(fp.x, fp.P)  # the joint update on sigma points of the posterior
        fp.update(y_joint, R=std_joint**2 * np.eye(2), hx=lambda s: s[0:2])
        x, S, ok = srukf.leading_update(x, S, y_joint, std_joint * np.eye(2))
        assert ok
        np.testing.assert_allclose(x, fp.x, rtol=0, atol=1e-9, err_msg=f"mean after the updates of step {k}")
        np.testing.assert_allclose(S @ S.T, fp.P, rtol=0, atol=1e-9 * np.abs(fp.P).max(), err_msg=f"P at {k}")
        fp.predict(u=u)
        x, S, _, ok = srukf.predict(x, S, lambda s, u=u: _fx_batch(s, u, dt), Q_root, w)
        assert ok
        np.testing.assert_allclose(x, fp.x, rtol=0, atol=1e-9, err_msg=f"predicted mean at step {k}")
        np.testing.assert_allclose(S @ S.T, fp.P, rtol=0, atol=1e-9 * np.abs(fp.P).max(), err_msg=f"P pred at {k}")
        np.testing.assert_array_equal(np.triu(S, 1), 0.0)
        truth = np.concatenate([arm.rk4_step(truth[:4], u, truth[4:7], dt, 2), truth[4:]])


def _fx_batch(s: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    return np.concatenate([arm.rk4_step(s[..., :4], u, s[..., 4:7], dt, 1), s[..., 4:]], axis=-1)


#: Loop wirings the filterpy reference loop is compared on with the square-root filter.
FILTERPY_CASES = {
    "both": {},
    "position_only": {"sensors": {"joint": {"enabled": False}}},
    "rates_50_25": {"sensors": {"position": {"rate_hz": 50.0}, "joint": {"rate_hz": 25.0}}},
    "alpha_0.5": {"filter": {"alpha": 0.5}},
    "propagated_sigma_points": {"filter": {"update_sigma_points": "propagated"}},
}


@pytest.mark.parametrize("case", sorted(FILTERPY_CASES))
def test_srukf_closed_loop_equals_filterpy_loop(case: str) -> None:
    pytest.importorskip("filterpy")
    sys.path.insert(0, str(SCRIPTS))
    from filterpy_reference import run_filterpy

    overrides: dict[str, dict] = {
        # 0.5 s (50 steps), as tests/test_backends.py's cases: bugs 17 and 18 show in the first steps.
        "simulation": {"duration_s": 0.5, "trials": 2, "seed": 4},
        "filter": {"kind": "srukf"},
    }
    for section, values in FILTERPY_CASES[case].items():
        overrides[section] = {**overrides.get(section, {}), **values}
    sc = Scenario().with_overrides(**overrides)
    ours = _records(sc)
    for trial in range(2):
        ref = run_filterpy(sc, trial)
        np.testing.assert_allclose(ours["x_hat"][:, trial], ref["x_hat"], rtol=0, atol=1e-10)
        np.testing.assert_allclose(ours["P_diag"][:, trial], ref["P_diag"], rtol=1e-8, atol=1e-15)
        np.testing.assert_allclose(ours["u"][:, trial], ref["u"], rtol=0, atol=1e-10)


def _records(sc: Scenario, **kw: object) -> Collect:
    sink = Collect()
    sink.result = simulate.run(sc, [sink], **kw)  # type: ignore[attr-defined]
    return sink


#: 3 trials with the full covariance logged, in the two tests that run the SR-UKF on JAX with both sensors: one
#: compiled program (a JAX program's shape is its trial block and its records) serves both.
FULL_COV = {"trials": 3, "log_full_covariance": True}


@pytest.mark.parametrize("backend", ["numpy", "jax"])
def test_srukf_closed_loop_equals_ukf_closed_loop(backend: str) -> None:
    """The paper's both-sensor scenario, 3 s, same seeds: the two filters give the same records."""
    if backend == "jax":
        pytest.importorskip("jax")
    sc = Scenario().with_overrides(simulation={"duration_s": 3.0, "seed": 3, **FULL_COV})
    a = _records(sc, backend=backend)
    b = _records(sc.with_overrides(filter={"kind": "srukf"}), backend=backend)
    # Measured: x_hat within 4e-14, P within 1e-12 relative, NEES within 1e-11 relative (numpy and JAX).
    for name in ("x_hat", "u", "q", "z_hat"):
        np.testing.assert_allclose(b[name], a[name], rtol=0, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(b["P_diag"], a["P_diag"], rtol=1e-10, atol=0)
    np.testing.assert_allclose(b["P"], a["P"], rtol=0, atol=1e-10 * np.abs(a["P"]).max())
    np.testing.assert_allclose(b["nees"], a["nees"], rtol=1e-9)
    assert not a.result.failure.any() and not b.result.failure.any()


#: Joint encoders 1e8 times more precise than the prior on q and w (1e-8 rad against 1 rad).
PRECISE_ENCODERS = {
    "sensors": {"position": {"enabled": False}, "joint": {"std_rad": 1e-8}},
    "prior": {"q_std_rad": (1.0, 1.0), "w_std_rad_s": (1.0, 1.0)},
    "simulation": {"duration_s": 3.0, "trials": 3},
}


@pytest.mark.parametrize("backend", ["numpy", "jax"])
def test_srukf_survives_where_the_ukf_loses_positive_definiteness(backend: str) -> None:
    """The first joint update leaves the UKF's q-block at the 1e-16 of R, below P's rounding: P is indefinite."""
    if backend == "jax":
        pytest.importorskip("jax")
    sc = Scenario().with_overrides(**PRECISE_ENCODERS)
    plain = simulate.run(sc, backend=backend)
    np.testing.assert_array_equal(plain.failure, closed_loop.Failure.COVARIANCE_NOT_PD)
    np.testing.assert_array_equal(plain.failure_step, 0)
    sr = _records(sc.with_overrides(filter={"kind": "srukf"}), backend=backend)
    np.testing.assert_array_equal(sr.result.failure, 0)
    # It still filters: q to the encoders' precision, the rates and a, b, d to well inside their prior.
    err = sr["x_hat"][-1] - np.concatenate([sr["q"][-1], sr["w"][-1], sr.result.true_params], axis=-1)
    assert np.abs(err[:, 0:2]).max() < 1e-7 and np.abs(err[:, 2:4]).max() < 1e-5
    assert np.abs(err[:, 4:7]).max() < 1e-3
    assert np.all(np.isfinite(sr["nees"])) and np.all(sr["P_diag"] > 0)


@pytest.mark.parametrize("backend", ["numpy", "jax"])
def test_srukf_reports_a_forced_failure_for_that_trial_only(backend: str) -> None:
    if backend == "jax":
        pytest.importorskip("jax")
    sc = Scenario().with_overrides(simulation={"duration_s": 1.0, **FULL_COV}, filter={"kind": "srukf"})
    clean = _records(sc, backend=backend)
    forced = _records(sc, backend=backend, force_covariance_failure={1: 20})
    assert list(forced.result.failure) == [0, closed_loop.Failure.COVARIANCE_NOT_PD, 0]
    assert forced.result.failure_step[1] == 20
    np.testing.assert_array_equal(forced["x_hat"][:, [0, 2]], clean["x_hat"][:, [0, 2]])
    # The failed trial keeps its last estimate and a finite covariance.
    assert np.all(forced["x_hat"][20:, 1] == forced["x_hat"][20, 1]) and np.all(np.isfinite(forced["P_diag"]))


@pytest.mark.parametrize("kind", ["ukf", "srukf"])
def test_compiled_step_calls_no_lapack(kind: str) -> None:
    """The JAX step is elementwise: a LAPACK QR inside the loop sharded over two host devices never returned."""
    pytest.importorskip("jax")
    from robustrack.sim.backend_jax import setup

    jax = setup()
    import jax.numpy as jnp

    T = 4
    sc = Scenario().with_overrides(simulation={"trials": T, "duration_s": 0.1}, filter={"kind": kind})
    params = system.loop_params(sc)
    trial = system.trial_params(sc, system.sample_truth(sc))
    carry = {k: jnp.asarray(np.moveaxis(v, 0, -1)) for k, v in closed_loop.init_carry(params, trial).items()}
    trial_last = trial.map(lambda a: jnp.asarray(np.moveaxis(a, 0, -1)), jnp.asarray)
    noise, corrupt = jnp.zeros((4, T)), jnp.zeros(T, dtype=bool)

    def step(c: dict, tr: closed_loop.TrialParams) -> tuple[dict, dict]:
        noises = {closed_loop.noise_key(s.name): tl.TrialsLast(noise[:2]) for s in params.sensors}
        inp = {"k": jnp.asarray(3), **noises, "last": False, "corrupt": tl.TrialsLast(corrupt)}
        new, rec = closed_loop.step(params, tr.map(tl.TrialsLast), {k: tl.TrialsLast(v) for k, v in c.items()}, inp)
        return {k: tl.unwrap(v, T, jnp) for k, v in new.items()}, {k: tl.unwrap(v, T, jnp) for k, v in rec.items()}

    hlo = jax.jit(step).lower(carry, trial_last).as_text()
    assert "custom_call" not in hlo
