"""LMI synthesis and certification against closed forms, and the synth-gain command."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy import signal
from typer.testing import CliRunner

from robustrack.cli.app import app
from robustrack.config.scenario import Scenario, load_scenario
from robustrack.control import gain
from robustrack.model import control_law as control
from robustrack.model.chain import PlanarChain
from robustrack.sim.runner import execute

pytestmark = pytest.mark.unit

PAPER_K = np.asarray(control.PAPER_K)
runner = CliRunner()


@pytest.fixture(scope="module")
def samples() -> gain.UncertaintySamples:
    return gain.sample_uncertainty(Scenario(), n=3000, seed=1)


@pytest.fixture(scope="module")
def default_design() -> dict:
    """The report of the default synthesis (10,000 samples, seed 0): two tests read it, one LMI solve."""
    return gain.design(Scenario())[0]


def test_pole_cloud_equals_cubic_roots_for_scalar_input_gain() -> None:
    """With I~ = lambda I and isotropic K each pole pair solves s^3 - lambda (k2 s^2 + k1 s + k0) = 0."""
    lams = np.array([0.3, 1.0, 1.7])
    poles = gain.pole_cloud(PAPER_K, lams[:, None, None] * np.eye(2))
    k2, k1, k0 = PAPER_K[0, 0], PAPER_K[0, 2], PAPER_K[0, 4]
    for lam, p in zip(lams, poles, strict=True):
        roots = np.roots([1.0, -lam * k2, -lam * k1, -lam * k0])
        np.testing.assert_allclose(
            np.sort_complex(np.round(p, 9)), np.sort_complex(np.round(np.repeat(roots, 2), 9)), atol=1e-8
        )


def test_routh_hurwitz_boundary_of_the_scalar_gain() -> None:
    """The cubic is stable iff lambda k2 k1 > -k0: the cloud's max real part changes sign there."""
    k2, k1, k0 = PAPER_K[0, 0], PAPER_K[0, 2], PAPER_K[0, 4]
    lam_star = -k0 / (k2 * k1)
    below = gain.pole_stats(gain.pole_cloud(PAPER_K, 0.98 * lam_star * np.eye(2)[None]), PAPER_K)
    above = gain.pole_stats(gain.pole_cloud(PAPER_K, 1.02 * lam_star * np.eye(2)[None]), PAPER_K)
    assert below["max_real"] > 0 > above["max_real"]


def _hinf_norm(K: np.ndarray, c: float, rho: float) -> float:
    """sup_w ||rho K (jw - A - c B K)^-1 B|| on a dense grid: the bounded-real-lemma quantity of LMI (15)."""
    A, B = control.error_dynamics_matrices()
    sys = signal.StateSpace(A + c * B @ K, rho * B, K, np.zeros((2, 2)))
    w = np.logspace(-4, 3, 4000)
    H = np.stack([sys.C @ np.linalg.solve(1j * wi * np.eye(6) - sys.A, sys.B) for wi in w])
    return float(np.linalg.norm(H, 2, axis=(1, 2)).max())


@pytest.mark.parametrize("target", [0.8, 1.25])
def test_certificate_is_the_bounded_real_lemma(target: float) -> None:
    """For B = c I + rho F the LMI (15) is feasible iff ||rho K (sI - A - c B0 K)^-1 B0||_inf < 1."""
    c = 1.0
    unit = _hinf_norm(PAPER_K, c, 1.0)
    rho = target / unit  # chosen so that the H-infinity norm is `target`
    cover = gain.NormBoundedCover(
        B0=c * np.eye(2), D=rho * np.eye(2), E=np.eye(2), method="test", coverage=1.0, singular_margin=c / rho
    )
    cert = gain.certify(PAPER_K, cover, bisect=False)
    assert cert["feasible"] is (target < 1.0), (cert, target)


def test_certificate_rejects_a_destabilising_gain() -> None:
    """Samples with lambda down to 0.02 include unstable loops for the paper's K (lambda* = 0.047)."""
    lams = np.linspace(0.02, 1.0, 50)
    cover = gain.fit_cover(lams[:, None, None] * np.eye(2), method="sdp")
    assert gain.pole_stats(gain.pole_cloud(PAPER_K, lams[:, None, None] * np.eye(2)), PAPER_K)["max_real"] > 0
    assert gain.certify(PAPER_K, cover, bisect=False)["feasible"] is False


def test_cover_bounds_every_sample_and_excludes_singular(samples: gain.UncertaintySamples) -> None:
    cover = gain.fit_cover(samples.I_tilde)
    F = np.linalg.solve(cover.D, samples.I_tilde - cover.B0) @ np.linalg.inv(cover.E)
    assert np.linalg.norm(F, 2, axis=(1, 2)).max() <= 1.0
    assert cover.excludes_singular and cover.singular_margin > 1.2


@pytest.mark.parametrize("method", ["additive", "multiplicative"])
def test_cover_containing_singular_b_is_refused(method: str) -> None:
    paper_samples = gain.sample_uncertainty(Scenario())  # the paper's 10,000
    with pytest.raises(gain.CoverError, match=r"contains a singular B.*infeasible for every K"):
        gain.fit_cover(paper_samples.I_tilde, method=method)  # type: ignore[arg-type]


def test_input_gain_matrix_is_identity_when_exact_and_rotates_with_q1() -> None:
    p = Scenario().true_params()
    q = np.array([[0.0, 2.0], [1.1, 2.0]])
    It = control.input_gain_matrix(q, p[:3], p[3:], p[:3], p[3:])
    np.testing.assert_allclose(It, np.broadcast_to(np.eye(2), (2, 2, 2)), atol=1e-12)
    ph = p * [1.1, 1.1, 0.9, 0.9, 1.1]
    I0, I1 = control.input_gain_matrix(q, p[:3], p[3:], ph[:3], ph[3:])
    c, s = np.cos(1.1), np.sin(1.1)
    R = np.array([[c, -s], [s, c]])
    np.testing.assert_allclose(I1, R @ I0 @ R.T, atol=1e-12)


def test_paper_gain_certified_with_its_reported_poles(samples: gain.UncertaintySamples) -> None:
    report, poles = gain.design(Scenario(), n=3000, seed=1, given_K=PAPER_K)
    assert report["certificate"]["feasible"] and report["certificate"]["margin"] > 1e-3
    assert report["poles"]["slowest"] == pytest.approx(-0.29, abs=0.01)
    nominal = sorted({round(r, 3) for r, _ in report["poles"]["nominal"]})
    assert nominal == pytest.approx([-2.958, -0.436, -0.322], abs=1e-3)
    assert poles.shape == (3000, 6)


def test_default_synthesis_certified_stable_and_near_the_paper(default_design: dict) -> None:
    report = default_design  # the defaults: 10,000 samples, seed 0
    K = np.asarray(report["K"])
    assert report["certificate"]["feasible"]
    assert report["poles"]["stable_fraction"] == 1.0 and report["poles"]["max_real"] < -0.25 + 1e-3
    ratio = K[0, [0, 2, 4]] / PAPER_K[0, [0, 2, 4]]
    assert np.all(np.abs(ratio - 1) < 0.3), ratio


@pytest.mark.component  # synth-gain through the CLI, files
def test_infeasible_lmi_message_exit_1_and_no_gain_file(tmp_path: Path) -> None:
    out = tmp_path / "g.yaml"
    args = ["synth-gain", "--samples", "500", "--decay", "2", "--max-pole", "2.5", "--out", str(out)]
    res = runner.invoke(app, args)  # no K puts every sample's poles in 2 < |Re s|, |s| < 2.5
    assert res.exit_code == 1
    assert (
        "decay rate 2" in res.output
        and "pole magnitude < 2.5" in res.output
        and "Next: lower --decay" in res.output
        and "No gain file" in res.output
    )
    assert not out.exists()


@pytest.mark.component  # synth-gain through the CLI, files
def test_gain_file_round_trip_into_run(tmp_path: Path) -> None:
    out = tmp_path / "gain.yaml"
    res = runner.invoke(app, ["synth-gain", "--samples", "2000", "--out", str(out)])
    assert res.exit_code == 0, res.output
    K_file = np.asarray(yaml.safe_load(out.read_text())["K"])
    (tmp_path / "sc.yaml").write_text(
        "mode: perfect\ncontroller: {gain_file: gain.yaml}\nsimulation: {duration_s: 1}\n"
    )
    sc = load_scenario(tmp_path / "sc.yaml")
    np.testing.assert_array_equal(np.asarray(sc.controller.K), K_file)
    report = execute(sc, tmp_path / "run.h5")
    assert report["per_trial"][0]["status"] == "ok"
    # The log's resolved scenario carries the K actually used.
    from robustrack.io.log import read_log

    logged = yaml.safe_load(read_log(tmp_path / "run.h5").scenario_yaml)
    np.testing.assert_array_equal(np.asarray(logged["controller"]["K"]), K_file)
    (tmp_path / "bad.yaml").write_text("robustrack_gain: 1\nK: [[1, 2]]\n")
    (tmp_path / "sc2.yaml").write_text("controller: {gain_file: bad.yaml}\n")
    res = runner.invoke(app, ["run", str(tmp_path / "sc2.yaml")])
    assert res.exit_code == 2 and "2x6 matrix" in res.output


def test_full_gain_is_designed_over_random_shoulder_angles() -> None:
    """A full 2x6 K is not the same at every q1: designed at q1 = 0 only it would lose its decay rate."""
    report, _ = gain.design(Scenario(), n=3000, seed=2, options=gain.SynthesisOptions(structure="full"))
    assert not report["block_isotropic"] and report["samples"]["random_q1"]
    assert report["poles_random_q1"]["max_real"] < -0.25 + 1e-3


# ----------------------------------------------------------------------------- any output dimension, n-link chains

#: The default synthesis before the n-output generalisation (commit 13e3e53, 10,000 samples, seed 0).
TODAY_DEFAULT = {"K": (-3.948227397204022, -1.9741139922471866, -0.3290190195409312), "margin": 0.014558246341212241}


def _error_dynamics_by_hand(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A (3n, 3n) and B0 (3n, n) written out: e'' integrates the input, e' integrates e'', e integrates e'."""
    A = np.zeros((3 * n, 3 * n))
    B0 = np.zeros((3 * n, n))
    for i in range(n):
        A[n + i, i] = A[2 * n + i, n + i] = 1.0
        B0[i, i] = 1.0
    return A, B0


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_error_dynamics_kron_structure(n: int) -> None:
    A, B0 = control.error_dynamics_matrices(n)
    A_ref, B_ref = _error_dynamics_by_hand(n)
    np.testing.assert_array_equal(A, A_ref)
    np.testing.assert_array_equal(B0, B_ref)


def test_two_output_design_equals_todays(default_design: dict) -> None:
    """The generic n-output code at n_out = 2 gives the gain and certificate of the 2-output code it replaced."""
    report = default_design
    K = np.asarray(report["K"])
    assert K.shape == (2, 6)
    np.testing.assert_allclose(K[0, [0, 2, 4]], TODAY_DEFAULT["K"], rtol=1e-6)
    np.testing.assert_allclose(K[1, [1, 3, 5]], TODAY_DEFAULT["K"], rtol=1e-6)
    assert report["certificate"]["margin"] == pytest.approx(TODAY_DEFAULT["margin"], rel=1e-4)


def test_active_set_equals_the_hull_for_two_outputs(samples: gain.UncertaintySamples, monkeypatch) -> None:
    """The active-set route (used for n_out > 2) reaches the hull route's cover and gain to solver tolerance."""
    hull_cover = gain.fit_cover(samples.I_tilde)
    opts = gain.SynthesisOptions()
    hull_K = gain.synthesise(hull_cover, opts, gain.hull_vertices(samples.I_tilde)).K
    monkeypatch.setattr(gain, "HULL_MAX_DIM", 0)
    assert not gain.uses_hull(2)
    cover = gain.fit_cover(samples.I_tilde)
    res = gain.synthesise(cover, opts, samples=samples.I_tilde)
    np.testing.assert_allclose(cover.B0, hull_cover.B0, atol=1e-4)
    np.testing.assert_allclose(cover.D @ cover.D.T, hull_cover.D @ hull_cover.D.T, atol=1e-4)
    np.testing.assert_allclose(res.K, hull_K, rtol=1e-4, atol=1e-6)
    assert res.extras["active_samples"] < len(gain.hull_vertices(samples.I_tilde))


def _chain_like_scenario(sc: Scenario, n: int, seed: int) -> gain.UncertaintySamples:
    return gain.sample_chain_uncertainty(
        sc.spec().chain(),
        "position",
        [gain.elbow_range(sc)],
        n,
        seed,
        hat_center=sc.prior_mean()[4:],
        hat_half=sc.prior_std()[4:],
        true_params=sc.true_params(),
    )


def test_chain_samples_equal_todays_for_two_links(samples: gain.UncertaintySamples) -> None:
    """chain.py's I~ with the scenario's prior and elbow range: the same draws, samples to 1e-12, the same cover."""
    sc = Scenario()
    generic = _chain_like_scenario(sc, 3000, 1)
    np.testing.assert_array_equal(generic.params_hat, samples.params_hat)
    np.testing.assert_array_equal(generic.q, samples.q)
    np.testing.assert_allclose(generic.I_tilde, samples.I_tilde, rtol=0, atol=1e-12)
    # The arm's own base parameters (from masses, lengths, inertias) are the scenario's truth.
    own = gain.sample_chain_uncertainty(
        sc.spec().chain(),
        "position",
        [gain.elbow_range(sc)],
        3000,
        1,
        hat_center=sc.prior_mean()[4:],
        hat_half=sc.prior_std()[4:],
    )
    np.testing.assert_allclose(own.I_tilde, samples.I_tilde, rtol=0, atol=1e-12)
    a, b = gain.fit_cover(generic.I_tilde), gain.fit_cover(samples.I_tilde)
    np.testing.assert_allclose(a.B0, b.B0, atol=1e-6)
    np.testing.assert_allclose(a.D, b.D, atol=1e-6)


def _independent_I_tilde(arm: PlanarChain, s: gain.UncertaintySamples) -> np.ndarray:
    """J M^-1 M^ J^^-1 by explicit inverses, from the sampled joints and estimates."""
    from robustrack.model import chain

    beta, L = arm.base_parameters(), np.asarray(arm.lengths)
    J = chain.jacobian(s.q, L, "pose")
    Jh = chain.jacobian(s.q, s.params_hat[:, 5:], "pose")
    M = chain.mass_matrix(s.q, beta, L)
    Mh = chain.mass_matrix(s.q, s.params_hat[:, :5], s.params_hat[:, 5:])
    return J @ np.linalg.inv(M) @ Mh @ np.linalg.inv(Jh)


@pytest.fixture(scope="module")
def three_link() -> tuple[dict, np.ndarray]:
    return gain.design_for_chain(PlanarChain.three_link(), "pose", 0.1, n=3000, seed=3)


def test_three_link_gain_is_certified_and_every_sample_hurwitz(three_link: tuple[dict, np.ndarray]) -> None:
    report, _ = three_link
    K = np.asarray(report["K"])
    assert K.shape == (3, 9) and report["block_isotropic"]
    cert = report["certificate"]
    assert cert["feasible"] and cert["margin"] > gain.STRICT
    assert cert["max_certified_decay"] > 0.09
    arm = PlanarChain.three_link()
    s = gain.sample_chain_uncertainty(arm, "pose", gain.THREE_LINK_JOINT_RANGES, 3000, 3, 0.1)
    It = _independent_I_tilde(arm, s)
    assert np.abs(np.linalg.eigvals(It).imag).max() > 0.05  # complex eigenvalues: more than the 2-link case
    A, _ = _error_dynamics_by_hand(3)
    B = np.zeros((len(It), 9, 3))
    B[:, :3, :] = It
    poles = np.linalg.eigvals(A + B @ K)
    assert poles.real.max() < -0.1 * (1 - 1e-3)  # the design's decay rate, at every sample
    assert poles.real.max() == pytest.approx(report["poles"]["slowest"], rel=1e-9)


def test_three_link_nominal_poles_are_the_per_axis_cubic(three_link: tuple[dict, np.ndarray]) -> None:
    """With I~ = I (exact estimates) and K = k (x) I, each output's loop is s^3 - k2 s^2 - k1 s - k0."""
    report, _ = three_link
    K = np.asarray(report["K"])
    arm = PlanarChain.three_link()
    from robustrack.model import chain

    beta, L = arm.base_parameters(), np.asarray(arm.lengths)
    q = np.array([0.0, 1.5, 0.3])
    It = chain.input_gain_matrix(q, beta, L, beta, L, "pose")
    np.testing.assert_allclose(It, np.eye(3), atol=1e-12)
    A, B0 = _error_dynamics_by_hand(3)
    poles = np.linalg.eigvals(A + B0 @ It @ K)
    k2, k1, k0 = K[0, 0], K[0, 3], K[0, 6]
    roots = np.repeat(np.roots([1.0, -k2, -k1, -k0]), 3)
    np.testing.assert_allclose(np.sort_complex(np.round(poles, 7)), np.sort_complex(np.round(roots, 7)), atol=1e-6)
    nominal = np.array([complex(*p) for p in report["poles"]["nominal"]])
    np.testing.assert_allclose(np.sort_complex(np.round(nominal, 7)), np.sort_complex(np.round(roots, 7)), atol=1e-6)


def test_output_similarity_makes_every_symmetric_part_positive() -> None:
    arm = PlanarChain.three_link()
    s = gain.sample_chain_uncertainty(arm, "pose", gain.THREE_LINK_JOINT_RANGES, 2000, 4, 0.1)
    X = s.I_tilde + np.swapaxes(s.I_tilde, -1, -2)
    assert np.linalg.eigvalsh(X)[:, 0].min() < 0  # untransformed: some symmetric parts indefinite
    T, delta = gain.output_similarity(s.I_tilde)
    assert delta > 0
    Y = T @ s.I_tilde @ np.linalg.inv(T)
    assert 0.5 * np.linalg.eigvalsh(Y + np.swapaxes(Y, -1, -2))[:, 0].min() >= delta - 1e-6
    # A K of identical blocks has the same poles on the transformed samples.
    K = np.kron(PAPER_K[:1, ::2], np.eye(3))
    np.testing.assert_allclose(
        np.sort(gain.pole_cloud(K, Y[:50]).real, axis=-1),
        np.sort(gain.pole_cloud(K, s.I_tilde[:50]).real, axis=-1),
        atol=1e-8,
    )


def test_the_largest_certified_decay_of_one_sample_is_its_slowest_pole(samples: gain.UncertaintySamples) -> None:
    """One system has a quadratic Lyapunov function with decay alpha exactly when every pole has Re s < -alpha: the
    bisection of certify_polytopic ends within its step (5/1024 over [0, 5]) below the slowest pole's -Re s."""
    K3 = np.kron(PAPER_K[:1, ::2], np.eye(3))
    for K, one in ((PAPER_K, samples.I_tilde[:1]), (PAPER_K, samples.I_tilde[7:8]), (K3, 0.6 * np.eye(3)[None])):
        slowest = -gain.pole_cloud(K, one).real.max()
        found = gain.certify_polytopic(K, one)["max_certified_decay"]
        assert slowest - 5 / 1024 <= found <= slowest, (found, slowest)


def test_polytopic_certificate_rejects_a_destabilising_gain_and_accepts_the_papers(
    samples: gain.UncertaintySamples,
) -> None:
    """Three outputs with I~ = lambda I down to 0.02: the paper's K (as k (x) I) is unstable there (lambda* = 0.047)."""
    K3 = np.kron(PAPER_K[:1, ::2], np.eye(3))
    lams = np.linspace(0.02, 1.0, 50)[:, None, None] * np.eye(3)
    assert gain.pole_cloud(K3, lams).real.max() > 0
    assert gain.certify_polytopic(K3, lams, bisect=False)["feasible"] is False
    assert gain.certify_polytopic(K3, lams[10:], bisect=False)["feasible"] is True  # lambda >= 0.22
    assert gain.certify_polytopic(PAPER_K, samples.I_tilde, bisect=False)["feasible"] is True
