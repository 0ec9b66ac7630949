"""Robust gain K by LMI (docs/equations.md#robust-gain), certification and the Monte Carlo pole cloud.

The only module that imports cvxpy. Pieces, each a pure function:

* :func:`sample_uncertainty`: N samples of ``I~ = J M^-1 M^ J^^-1`` with the
  estimated parameters uniform in the prior's ranges and the elbow over the
  working range (vectorised).
* :func:`fit_cover`: a norm-bounded cover ``B = B0 + D F E``, ``||F|| <= 1``,
  of the samples that excludes singular B (else LMI (15) is infeasible for any K).
* :func:`synthesise`: LMI (15) with options (objective, decay rate, pole
  regions, gain structure, polytopic formulation), solved by Clarabel.
* :func:`certify`: the LMI certificate of a given K, with its margin and the
  largest certified decay rate.
* :func:`pole_cloud` and :func:`pole_stats`: eigenvalues of ``A + B_i K`` over
  every sample, as in the paper's Fig. 2.
* :func:`sample_chain_uncertainty`, :func:`output_similarity`,
  :func:`certify_polytopic` and :func:`design_for_chain`: the same for an n-link
  chain (robustrack/model/chain.py), e.g. the 3-link arm with pose output.

Everything works for any output dimension n_out: samples (N, n_out, n_out),
error state (3 n_out,), ``A = A1 (x) I``, ``B0 = b1 (x) I``, K (n_out, 3 n_out);
n_out = 2 is the paper's (x, y). Polytopes are convex hulls for n_out = 2 and
active sets of samples beyond (docs/gain.md).

Pole regions are Chilali-Gahinet LMI regions ``L (x) S + M (x) (A_cl S) +
M^T (x) (A_cl S)^T < 0``; with the norm-bounded uncertainty each region gets
its own multiplier by Petersen's lemma (sufficient, so conservative).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import cvxpy as cp
import numpy as np
from scipy.spatial import ConvexHull, QhullError

from robustrack.config import build
from robustrack.config.scenario import Scenario
from robustrack.core import interrupt
from robustrack.model import chain
from robustrack.model import control_law as control
from robustrack.model.chain import PlanarChain

__all__ = [
    "THREE_LINK_JOINT_RANGES",
    "CoverError",
    "LMIError",
    "NormBoundedCover",
    "SynthesisOptions",
    "UncertaintySamples",
    "certify",
    "certify_polytopic",
    "design",
    "design_for_chain",
    "fit_cover",
    "hull_vertices",
    "output_similarity",
    "pole_cloud",
    "pole_stats",
    "sample_chain_uncertainty",
    "sample_uncertainty",
    "synthesise",
]

#: Clarabel tolerances; the strictness margin below is 100x above them.
SOLVER_TOL = 1e-8
STRICT = 1e-6
PAPER_POLES = {"slowest": -0.29, "fastest": -4.8, "min_damping": 0.95, "nominal": [-2.9575, -0.4154, -0.3235]}


class CoverError(ValueError):
    """A cover that cannot be used (it contains a singular B, or does not bound the samples)."""


class LMIError(RuntimeError):
    """An infeasible or inaccurate LMI solve; the message names the constraints and what to try."""


@dataclass(frozen=True)
class UncertaintySamples:
    """``I~`` samples (N, n_out, n_out) with the draws behind them."""

    I_tilde: np.ndarray  # (N, n_out, n_out)
    q: np.ndarray  # (N, n) joint angles [rad]
    params_hat: np.ndarray  # (N, 3n - 1) estimated [beta, lengths]; n = 2: [a, b, d, L1, L2]
    seed: int
    elbow_range: tuple[float, float]  # joint 2's range [rad]
    joint_ranges: tuple[tuple[float, float], ...] = ()  # joints 2..n [rad]


def elbow_range(scenario: Scenario) -> tuple[float, float]:
    """Elbow angles [rad] the reference path needs: from its radius range by the law of cosines."""
    ref = scenario.reference
    L1, L2 = scenario.plant.L1_m, scenario.plant.L2_m

    def q2(r: float) -> float:
        return math.acos(max(-1.0, min(1.0, (r * r - L1 * L1 - L2 * L2) / (2 * L1 * L2))))

    return q2(ref.r0_m + ref.r_amp_m), q2(ref.r0_m - ref.r_amp_m)


def estimate_box(scenario: Scenario, box_pct: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half-width (n_model,) of the estimates' box: the prior mean +- std, or the truth +- ``box_pct`` %."""
    if box_pct is not None:
        truth = scenario.true_params()
        return truth, box_pct / 100.0 * np.abs(truth)
    # Every model parameter's estimate varies (one the filter does not estimate sits at its prior mean, inside).
    params = slice(build.layout(scenario).n_joint_state, None)
    return scenario.prior_mean()[params], scenario.prior_std()[params]


def box_description(box_pct: float | None) -> str:
    return "prior mean +- std" if box_pct is None else f"truth +- {box_pct:g} %"


def sample_uncertainty(
    scenario: Scenario, n: int = 10_000, seed: int = 0, random_q1: bool = False, box_pct: float | None = None
) -> UncertaintySamples:
    """N samples of ``I~``: estimates uniform in :func:`estimate_box`, elbow uniform in its working range.

    The true parameters are the plant's. ``random_q1`` draws the shoulder angle
    uniformly in [0, 2 pi) (needed for a K that is not block-isotropic); else q1 = 0.
    """
    rng = np.random.default_rng(seed)
    lay = build.layout(scenario)
    mean, half = estimate_box(scenario, box_pct)
    p_hat = mean + half * rng.uniform(-1.0, 1.0, size=(n, lay.n_model))
    lo, hi = elbow_range(scenario)
    q2 = rng.uniform(lo, hi, size=n)
    q1 = rng.uniform(0.0, 2 * np.pi, size=n) if random_q1 else np.zeros(n)
    q = np.stack([q1, q2], axis=-1)
    p = scenario.true_params()
    dyn, lengths = lay.model_dynamics, lay.model_lengths
    It = control.input_gain_matrix(q, p[dyn], p[lengths], p_hat[:, dyn], p_hat[:, lengths])
    return UncertaintySamples(I_tilde=It, q=q, params_hat=p_hat, seed=seed, elbow_range=(lo, hi))


#: Qhull is used up to this many matrix entries (2x2); beyond (3x3: 9-D, where 1,000 samples take
#: 40 s and the hull has hundreds of vertices) the LMIs are imposed by an active set over the samples.
HULL_MAX_DIM = 4
#: Active set: samples added per round (the most violated first), and the most rounds.
ACTIVE_BATCH = 40
ACTIVE_ROUNDS = 40


def uses_hull(n_out: int) -> bool:
    """Whether the polytope of ``I~`` is taken as the samples' convex hull (n_out = 2) or an active set."""
    return n_out * n_out <= HULL_MAX_DIM


def sample_chain_uncertainty(
    arm: PlanarChain,
    task: chain.Task,
    joint_ranges: Sequence[tuple[float, float]],
    n: int = 10_000,
    seed: int = 0,
    pct: float = 0.1,
    hat_center: np.ndarray | None = None,
    hat_half: np.ndarray | None = None,
    true_params: np.ndarray | None = None,
    random_q1: bool = False,
) -> UncertaintySamples:
    """N samples of ``I~ = J(q; L) M(q; beta)^-1 M(q; beta^) J(q; L^)^-1`` for an n-link chain.

    Parameters are ``p = [beta (2n - 1), lengths (n)]``; the truth is ``true_params``
    (default ``arm``'s), the estimates uniform in ``hat_center +- hat_half`` (default
    the truth +- ``pct`` of it). Joints 2..n uniform in ``joint_ranges`` [rad], q1 = 0
    or, with ``random_q1``, uniform in [0, 2 pi). The draws are in the order of
    :func:`sample_uncertainty` (estimates (N, 3n - 1), then joints 2..n, then q1), so
    n = 2 with the scenario's prior and elbow range draws the same numbers.
    """
    truth = np.concatenate([arm.base_parameters(), arm.lengths]) if true_params is None else np.asarray(true_params)
    center = truth if hat_center is None else np.asarray(hat_center, dtype=float)
    half = pct * np.abs(truth) if hat_half is None else np.asarray(hat_half, dtype=float)
    ranges = np.asarray(joint_ranges, dtype=float).reshape(arm.n - 1, 2)
    rng = np.random.default_rng(seed)
    p_hat = center + half * rng.uniform(-1.0, 1.0, size=(n, truth.size))
    q_rest = rng.uniform(ranges[:, 0], ranges[:, 1], size=(n, arm.n - 1))
    q1 = rng.uniform(0.0, 2 * np.pi, size=n) if random_q1 else np.zeros(n)
    q = np.concatenate([q1[:, None], q_rest], axis=-1)
    nb = 2 * arm.n - 1
    It = chain.input_gain_matrix(q, truth[:nb], truth[nb:], p_hat[:, :nb], p_hat[:, nb:], task)
    spans = tuple((float(lo), float(hi)) for lo, hi in ranges)
    return UncertaintySamples(I_tilde=It, q=q, params_hat=p_hat, seed=seed, elbow_range=spans[0], joint_ranges=spans)


def hull_vertices(I_tilde: np.ndarray) -> np.ndarray:
    """Samples (V, n, n) at the vertices of the samples' convex hull in the n^2-D space of n x n matrices."""
    flat = I_tilde.reshape(-1, I_tilde.shape[-1] ** 2)
    try:
        return I_tilde[ConvexHull(flat).vertices]
    except QhullError:  # samples in a lower-dimensional set (e.g. multiples of I): keep them all
        return I_tilde[np.unique(flat, axis=0, return_index=True)[1]]


def _initial_active(I_tilde: np.ndarray) -> np.ndarray:
    """Indices of the samples extreme in some matrix entry: the active set's first round."""
    flat = I_tilde.reshape(I_tilde.shape[0], -1)
    return np.unique(np.concatenate([flat.argmin(axis=0), flat.argmax(axis=0)]))


def _grow(active: np.ndarray, violation: np.ndarray, tol: float) -> np.ndarray | None:
    """``active`` plus the ACTIVE_BATCH most violated other samples (``violation > tol``), or None when none is."""
    v = violation.copy()
    v[active] = -np.inf
    bad = np.flatnonzero(v > tol)
    if bad.size == 0:
        return None
    worst = bad[np.argsort(v[bad])[::-1][:ACTIVE_BATCH]]
    return np.union1d(active, worst)


@dataclass(frozen=True)
class NormBoundedCover:
    """``B_top = B0 + D F E`` with ``||F||_2 <= 1`` covering the samples."""

    B0: np.ndarray  # (2, 2)
    D: np.ndarray  # (2, 2)
    E: np.ndarray  # (2, 2)
    method: str
    coverage: float  # max_i ||D^-1 (I~_i - B0) E^-1||, must be <= 1
    singular_margin: float  # sigma_min(D^-1 B0 E^-1); > 1 excludes singular B

    @property
    def excludes_singular(self) -> bool:
        return self.singular_margin > 1.0

    @property
    def n_out(self) -> int:
        """Output dimension (2 for the paper's (x, y))."""
        return self.B0.shape[0]

    def D_state(self) -> np.ndarray:
        """D of the 3 n_out error dynamics, (3 n_out, n_out): uncertainty enters the e'' rows only."""
        return np.vstack([self.D, np.zeros((2 * self.n_out, self.n_out))])

    def B0_state(self) -> np.ndarray:
        """B0 of the 3 n_out error dynamics, (3 n_out, n_out)."""
        return np.vstack([self.B0, np.zeros((2 * self.n_out, self.n_out))])

    def D6(self) -> np.ndarray:
        """D of the paper's 6-state error dynamics, (6, 2) (:meth:`D_state` for n_out = 2)."""
        return self.D_state()

    def as_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "B0": self.B0.tolist(),
            "D": self.D.tolist(),
            "E": self.E.tolist(),
            "coverage": self.coverage,
            "singular_margin": self.singular_margin,
            "excludes_singular": self.excludes_singular,
        }


CoverMethod = Literal["sdp", "additive", "multiplicative"]


def _sdp_cover(V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(B0, D)`` minimising trace(D D^T) with ``(V_i - B0)(V_i - B0)^T <= D D^T`` for every V_i (V, n, n)."""
    n = V.shape[-1]
    eye = np.eye(n)
    X = cp.Variable((n, n), symmetric=True, name="X")
    B0v = cp.Variable((n, n), name="B0")
    cons = [cp.bmat([[X, Vi - B0v], [(Vi - B0v).T, eye]]) >> 0 for Vi in V]
    prob = cp.Problem(cp.Minimize(cp.trace(X)), cons)
    # An inaccurate optimum is good enough: D is scaled afterwards until the cover bounds every sample.
    _solve(
        prob,
        "the cover fit (trace X subject to (I~_v - B0)(I~_v - B0)^T <= X at the hull vertices)",
        accept_inaccurate=True,
    )
    Xs = 0.5 * (X.value + X.value.T)
    D = np.linalg.cholesky(Xs + max(0.0, -float(np.linalg.eigvalsh(Xs).min())) * eye + 1e-12 * eye)
    return np.asarray(B0v.value), D


def _cover_stats(I_tilde: np.ndarray, B0: np.ndarray, D: np.ndarray, E: np.ndarray) -> tuple[float, float]:
    F = np.linalg.solve(D, I_tilde - B0) @ np.linalg.inv(E)
    coverage = float(np.linalg.norm(F, 2, axis=(-2, -1)).max())
    margin = float(np.linalg.svd(np.linalg.solve(D, B0) @ np.linalg.inv(E), compute_uv=False).min())
    return coverage, margin


def _state_B(I_tilde: np.ndarray) -> np.ndarray:
    """``B_i = [I~_i; 0; 0]`` (..., 3 n_out, n_out) of the error dynamics."""
    n = I_tilde.shape[-1]
    return np.concatenate([I_tilde, np.zeros((*I_tilde.shape[:-2], 2 * n, n))], axis=-2)


def fit_cover(I_tilde: np.ndarray, method: CoverMethod = "sdp", check: bool = True) -> NormBoundedCover:
    """Fit a norm-bounded cover of the samples ``I_tilde`` (N, n, n), n = n_out.

    * ``sdp`` (default): ``E = I`` and ``(B0, X = D D^T)`` minimising trace X
      subject to ``(I~_v - B0)(I~_v - B0)^T <= X`` at every hull vertex v (a
      Schur-complement LMI; convexity makes the vertices enough). For n > 2
      (no practical hull in n^2 > 4 dimensions) the constraint is imposed on an
      active set of samples, grown by the unbounded ones until none is left
      (at most ACTIVE_ROUNDS rounds). D is then scaled so that the cover bounds
      every sample.
    * ``additive``: ``B0 = I``, ``D = rho I``, ``E = I``, rho = max ||I~ - I||.
    * ``multiplicative``: ``B0 = c I``, ``D = rho c I``, ``E = I`` with c the
      scalar minimising rho = max ||I~ / c - I||.

    With ``check``, a cover that contains a singular B raises :class:`CoverError`.
    """
    n = I_tilde.shape[-1]
    eye = np.eye(n)
    if method == "additive":
        rho = float(np.linalg.norm(I_tilde - eye, 2, axis=(-2, -1)).max())
        B0, D, E = eye, rho * eye, eye
    elif method == "multiplicative":
        cs = np.linspace(0.5, 2.0, 301)
        rhos = [np.linalg.norm(I_tilde / c - eye, 2, axis=(-2, -1)).max() for c in cs]
        c = float(cs[int(np.argmin(rhos))])
        rho = float(np.min(rhos))
        B0, D, E = c * eye, rho * c * eye, eye
    elif method == "sdp":
        if uses_hull(n):
            B0, D = _sdp_cover(hull_vertices(I_tilde))
        else:  # active set: the cover of a subset, grown by the samples it does not bound
            active = _initial_active(I_tilde)
            for _ in range(ACTIVE_ROUNDS):
                B0, D = _sdp_cover(I_tilde[active])
                r = np.linalg.norm(np.linalg.solve(D, I_tilde - B0), 2, axis=(-2, -1))
                grown = _grow(active, r, 1.0 + 1e-6)
                if grown is None:
                    break
                active = grown
        E = eye
        coverage, _ = _cover_stats(I_tilde, B0, D, E)
        D = D * max(1.0, coverage) * (1.0 + 1e-6)  # bound every sample despite solver tolerance
    else:
        raise ValueError(f"unknown cover method {method!r}: use sdp, additive or multiplicative")
    coverage, margin = _cover_stats(I_tilde, B0, D, E)
    cover = NormBoundedCover(B0=B0, D=D, E=E, method=method, coverage=coverage, singular_margin=margin)
    if check:
        if coverage > 1.0 + 1e-9:
            raise CoverError(f"the {method} cover does not bound the samples: max ||F_i|| = {coverage:.4g} > 1")
        if not cover.excludes_singular:
            raise CoverError(
                f"the {method} cover B0 + D F E (||F|| <= 1) contains a singular B: sigma_min(D^-1 B0 E^-1) = "
                f"{margin:.3g} <= 1. With a singular B in the set no K can stabilise every member, so LMI (15) "
                "would be infeasible for every K; use the 'sdp' cover, which excludes singular B"
            )
    return cover


@dataclass(frozen=True)
class SynthesisOptions:
    """What LMI (15) is solved with; defaults give gains near the paper's."""

    objective: Literal["min-gain", "feasibility"] = "min-gain"
    decay: float = 0.25  # A + B K + decay I stable for every B of the set [1/s]
    structure: Literal["isotropic", "full"] = "isotropic"
    # One common S over the hull vertices: less conservative than the norm-bounded cover (docs/gain.md).
    polytopic: bool = True
    max_pole_magnitude: float | None = None  # disk |s| < r [1/s]
    min_damping: float | None = None  # sector: damping >= zeta [-]

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class SynthesisResult:
    K: np.ndarray  # (2, 6)
    options: SynthesisOptions
    status: str
    solve_time_s: float
    n_constraints: int
    extras: dict[str, Any] = field(default_factory=dict)


def _solve(prob: cp.Problem, what: str, hint: str = "", accept_inaccurate: bool = False) -> float:
    interrupt.checkpoint()  # between solves: a Clarabel solve itself is not interruptible
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "may be inaccurate": the status is checked below
            prob.solve(
                solver=cp.CLARABEL, tol_gap_abs=SOLVER_TOL, tol_gap_rel=SOLVER_TOL, tol_feas=SOLVER_TOL, max_iter=500
            )
    except cp.error.SolverError as exc:
        raise LMIError(f"{what}: the solver failed ({exc}). {hint}".strip()) from None
    accepted = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) if accept_inaccurate else (cp.OPTIMAL,)
    if prob.status not in accepted:
        raise LMIError(f"{what}: solver status '{prob.status}'. {hint}".strip())
    return time.perf_counter() - t0


def _regions(decay: float, r: float | None, zeta: float | None) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, L, M) of each LMI region: Re s < -decay, |s| < r, damping >= zeta."""
    regions = [(f"decay rate {decay:g} (Re s < -{decay:g})", np.array([[2.0 * decay]]), np.array([[1.0]]))]
    if r is not None:
        regions.append((f"pole magnitude < {r:g}", -r * np.eye(2), np.array([[0.0, 1.0], [0.0, 0.0]])))
    if zeta is not None:
        th = math.acos(zeta)
        s, c = math.sin(th), math.cos(th)
        regions.append((f"damping >= {zeta:g}", np.zeros((2, 2)), np.array([[s, c], [-c, s]])))
    return regions


def _region_constraints(
    L: np.ndarray,
    M: np.ndarray,
    S: cp.Expression,
    W: cp.Expression,
    cover: NormBoundedCover,
    vertices: np.ndarray | None,
) -> list[cp.Constraint]:
    n = cover.n_out
    A, _ = control.error_dynamics_matrices(n)
    k = L.shape[0]

    def lmi(Bv: np.ndarray) -> cp.Expression:
        AS = A @ S + Bv @ W
        return np.kron(L, np.eye(3 * n)) @ cp.kron(np.eye(k), S) + cp.kron(M, AS) + cp.kron(M.T, AS.T)

    def sym(X: cp.Expression) -> cp.Expression:
        return 0.5 * (X + X.T)

    if vertices is not None:  # polytopic: every hull vertex with the common S
        out = []
        for Vi in vertices:
            X = lmi(_state_B(Vi))
            out.append(sym(X) << -STRICT * np.eye(3 * n * k))
        return out
    B0 = cover.B0_state()
    D = cover.D_state()
    eps = cp.Variable(nonneg=True)
    MD = np.kron(M, D)
    EW = cp.kron(np.eye(k), cover.E @ W)
    big = cp.bmat([[lmi(B0) + eps * (MD @ MD.T), EW.T], [EW, -eps * np.eye(n * k)]])
    return [sym(big) << -STRICT * np.eye(4 * n * k)]


def _region_violation(L: np.ndarray, M: np.ndarray, S: np.ndarray, W: np.ndarray, I_tilde: np.ndarray) -> np.ndarray:
    """Largest eigenvalue (N,) of the region's LMI at each sample for numeric (S, W): < 0 where it holds."""
    n = I_tilde.shape[-1]
    A, _ = control.error_dynamics_matrices(n)
    AS = A @ S + _state_B(I_tilde) @ W  # (N, 3n, 3n)
    ASt = np.swapaxes(AS, -1, -2)
    k = L.shape[0]
    rows = [[L[p, q] * S + M[p, q] * AS + M[q, p] * ASt for q in range(k)] for p in range(k)]
    X = np.concatenate([np.concatenate(r, axis=-1) for r in rows], axis=-2)
    return np.linalg.eigvalsh(0.5 * (X + np.swapaxes(X, -1, -2)))[..., -1]


def _solve_lmi(
    cover: NormBoundedCover, options: SynthesisOptions, vertices: np.ndarray | None, accept_inaccurate: bool = False
) -> tuple[SynthesisResult, np.ndarray, np.ndarray]:
    """One solve of LMI (15) and the regions; the result with its numeric S (3n, 3n) and W (n, 3n)."""
    n = cover.n_out
    eye = np.eye(n)
    if options.structure == "isotropic":
        S3 = cp.Variable((3, 3), symmetric=True, name="S")
        w = cp.Variable((1, 3), name="W")
        S = cp.kron(S3, eye)
        W = cp.kron(w, eye)
    else:
        S = cp.Variable((3 * n, 3 * n), symmetric=True, name="S")
        W = cp.Variable((n, 3 * n), name="W")
    cons: list[cp.Constraint] = [S >> np.eye(3 * n)]  # LMI (15) is homogeneous: fix the scale of S
    regions = _regions(options.decay, options.max_pole_magnitude, options.min_damping)
    for _, L, M in regions:
        cons += _region_constraints(L, M, S, W, cover, vertices if options.polytopic else None)
    if options.objective == "min-gain":
        kappa = cp.Variable(name="kappa")
        cons.append(cp.bmat([[kappa * eye, W], [W.T, S]]) >> 0)  # K S K^T <= kappa I, S >= I: ||K||^2 <= kappa
        objective = cp.Minimize(kappa)
    else:
        objective = cp.Minimize(0)
    prob = cp.Problem(objective, cons)
    names = ", ".join(name for name, _, _ in regions)
    points = "samples (active set)" if accept_inaccurate else "hull vertices"
    form = (
        f"polytopic over {len(vertices)} {points}"
        if options.polytopic and vertices is not None
        else (f"norm-bounded ({cover.method} cover)")
    )
    hint = (
        "Next: lower --decay, drop the pole-region constraints"
        + ("" if options.polytopic else ", or try --polytopic (less conservative)")
        + "."
    )
    if options.min_damping is not None:
        hint += (
            " Damping-sector constraints are very conservative for this plant: I~ has real eigenvalues but is "
            "strongly non-normal (singular values about 0.44 to 2.3), so one S for every sample rarely exists; "
            "check the damping of the pole cloud instead."
        )
    seconds = _solve(prob, f"LMI (15) with {names}, {form}", hint, accept_inaccurate)
    Sv = np.asarray(S.value)
    Wv = np.asarray(W.value)
    K = np.linalg.solve(Sv.T, Wv.T).T  # W S^-1
    res = SynthesisResult(K=K, options=options, status=prob.status, solve_time_s=seconds, n_constraints=len(cons))
    return res, Sv, Wv


def synthesise(
    cover: NormBoundedCover,
    options: SynthesisOptions,
    vertices: np.ndarray | None = None,
    samples: np.ndarray | None = None,
) -> SynthesisResult:
    """Solve LMI (15) (and the optional pole regions) for K = W S^-1, K (n_out, 3 n_out).

    With ``options.polytopic`` the LMIs hold with one S at ``vertices`` (V, n, n),
    the samples' hull vertices; or, given ``samples`` (N, n, n) instead, at an
    active set of samples grown by the violated ones until every sample's LMI
    holds (for n > 2, where the hull is impractical; ``extras`` holds the set's
    size and the rounds). Raises :class:`LMIError` when the problem is
    infeasible or the solve inaccurate.
    """
    if not options.polytopic or vertices is not None:
        return _solve_lmi(cover, options, vertices)[0]
    if samples is None:
        raise ValueError("the polytopic formulation needs the hull vertices (or the samples)")
    regions = _regions(options.decay, options.max_pole_magnitude, options.min_damping)
    active = _initial_active(samples)
    seconds = 0.0
    rounds = 0
    while True:
        rounds += 1
        # An inaccurate optimum is accepted when every sample's LMI holds with it (checked here).
        res, S, W = _solve_lmi(cover, options, samples[active], accept_inaccurate=True)
        seconds += res.solve_time_s
        violation = np.max([_region_violation(L, M, S, W, samples) for _, L, M in regions], axis=0)
        if np.any(violation[active] > -0.5 * STRICT):
            raise LMIError(
                f"LMI (15), polytopic over an active set of {len(active)} samples: the solver's status "
                f"'{res.status}' and its S, W miss the LMI at some of them. Next: lower --decay."
            )
        grown = _grow(active, violation, -0.5 * STRICT)
        if grown is None:
            break
        if rounds == ACTIVE_ROUNDS:
            raise LMIError(
                f"LMI (15), polytopic over an active set: {len(active)} samples after {ACTIVE_ROUNDS} rounds and "
                f"{int(np.sum(violation > -0.5 * STRICT))} samples still violate it. Next: lower --decay."
            )
        active = grown
    res.solve_time_s = seconds
    res.extras = {"active_samples": len(active), "rounds": rounds}
    return res


def certify(K: np.ndarray, cover: NormBoundedCover, bisect: bool = True) -> dict[str, Any]:
    """LMI (15) certificate of a given K (n_out, 3 n_out) over the norm-bounded cover, with its margin.

    With ``W = K S`` the LMI is linear in (S, eps): maximise t with
    ``LMI <= -t I`` and ``trace S = 1``; t > 0 certifies that ``A + B K`` is
    stable for every B of the cover. With ``bisect``, also the largest decay
    rate alpha for which ``A + alpha I + B K`` is certified (14 more solves).
    """
    K = np.asarray(K, dtype=float)
    n = cover.n_out
    A, _ = control.error_dynamics_matrices(n)
    D = cover.D_state()
    B0 = cover.B0_state()

    def margin(alpha: float) -> float:
        S = cp.Variable((3 * n, 3 * n), symmetric=True, name="S")
        t = cp.Variable(name="t")
        eps = cp.Variable(nonneg=True, name="eps")
        W = K @ S
        X = (A + alpha * np.eye(3 * n)) @ S + B0 @ W
        EW = cover.E @ W
        big = cp.bmat([[X + X.T + eps * (D @ D.T), EW.T], [EW, -eps * np.eye(n)]])
        cons = [S >> 0, cp.trace(S) == 1, eps <= 1e3, 0.5 * (big + big.T) << -t * np.eye(4 * n)]
        prob = cp.Problem(cp.Maximize(t), cons)
        _solve(prob, "the LMI (15) certificate of K")
        return float(t.value)

    form = f"LMI (15), norm-bounded ({cover.method} cover)"
    try:
        m0 = margin(0.0)
    except LMIError as exc:
        return {"formulation": form, "feasible": False, "margin": None, "note": str(exc)}
    result: dict[str, Any] = {"formulation": form, "feasible": m0 > STRICT, "margin": m0}
    if result["feasible"] and bisect:
        result["max_certified_decay"] = _largest_certified_decay(margin, 0.0, steps=14)
    return result


def _scaling_lmi(V: np.ndarray) -> tuple[cp.Problem, cp.Variable, cp.Parameter]:
    """Minimise kappa with ``I <= Q <= kappa I`` and ``V_i Q + Q V_i^T >= 2 delta Q`` for every ``V_i`` of ``V``
    (m, n, n); delta a parameter (DPP: compiled once, re-solved at every delta). The problem, its Q and delta."""
    n = V.shape[-1]
    Q = cp.Variable((n, n), symmetric=True, name="Q")
    kappa = cp.Variable(name="kappa")
    delta = cp.Parameter(name="delta")
    cons = [Q >> np.eye(n), Q << kappa * np.eye(n)]
    cons += [0.5 * ((Vi @ Q + Q @ Vi.T) + (Vi @ Q + Q @ Vi.T).T) >> 2 * delta * Q for Vi in V]
    return cp.Problem(cp.Minimize(kappa), cons), Q, delta


def _positive_real_scaling(
    I_tilde: np.ndarray, delta: float, lmis: dict[tuple[int, ...], Any] | None = None
) -> np.ndarray | None:
    """Q (n, n), I <= Q <= kappa I with kappa least, and ``I~_i Q + Q I~_i^T >= 2 delta Q`` at every sample, or None.

    ``lmis``: the problems of earlier calls on the same samples, by active set (a bisection over delta
    re-solves them instead of compiling each anew).
    """
    lmis = {} if lmis is None else lmis
    active = _initial_active(I_tilde)
    for _ in range(ACTIVE_ROUNDS):
        rows = tuple(int(i) for i in active)
        if rows not in lmis:
            lmis[rows] = _scaling_lmi(I_tilde[active])
        prob, Q, d = lmis[rows]
        d.value = delta
        try:
            _solve(prob, "the output scaling", accept_inaccurate=True)  # checked at every sample below
        except LMIError:
            return None
        Qv = 0.5 * (Q.value + Q.value.T)
        T, Ti = _similarity(Qv)
        X = T @ I_tilde @ Ti
        lam = 0.5 * np.linalg.eigvalsh(X + np.swapaxes(X, -1, -2))[:, 0]
        if np.any(lam[active] < delta - 1e-7):  # an inaccurate solve that misses its own constraints
            return None
        grown = _grow(active, delta - lam, 1e-7)
        if grown is None:
            return Qv
        active = grown
    return None


def _similarity(Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``T = Q^-1/2`` and its inverse (symmetric square roots by eigendecomposition)."""
    w, V = np.linalg.eigh(Q)
    return (V / np.sqrt(w)) @ V.T, (V * np.sqrt(w)) @ V.T


def output_similarity(I_tilde: np.ndarray, fraction: float = 0.8, steps: int = 10) -> tuple[np.ndarray, float]:
    """An output change ``z' = T z`` (T (n, n)) after which every ``T I~_i T^-1`` has a positive symmetric part.

    For a K of identical blocks (``K = k (x) I``) the loop ``A + B_i K`` is similar to its
    transform by ``I (x) T``: same poles, and a certificate over the transformed samples
    holds for the original ones. ``T = Q^-1/2`` with Q from the LMIs
    ``I~_i Q + Q I~_i^T >= 2 delta Q``: delta is bisected to its largest feasible value
    delta* (the transformed symmetric parts are then >= delta*), and Q is taken at
    ``fraction * delta*`` with the least condition number. Returns ``(T, delta)``; T = I
    when even delta -> 0 is infeasible (no such T exists).
    """
    lo, hi = 0.0, 1.0
    lmis: dict[tuple[int, ...], Any] = {}
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _positive_real_scaling(I_tilde, mid, lmis) is not None else (lo, mid)
    Q = _positive_real_scaling(I_tilde, fraction * lo, lmis) if lo > 0 else None
    if Q is None:
        return np.eye(I_tilde.shape[-1]), 0.0
    return _similarity(Q)[0], fraction * lo


def certify_polytopic(K: np.ndarray, I_tilde: np.ndarray, decay: float = 0.0, bisect: bool = True) -> dict[str, Any]:
    """Polytopic LMI certificate of K over the convex hull of the samples (N, n, n).

    With ``W = K S``: maximise t with ``(A + alpha I + B_i K) S + S (...)^T <= -t I`` at an
    active set of samples grown until every sample satisfies it, ``trace S = 1``. The
    margin is checked with numpy on the solver's S (S > 0, and the largest eigenvalue
    over all samples): > 0 certifies one quadratic Lyapunov function for every B in
    the hull (the LMI is affine in B; so also for time-varying B there). With ``bisect``,
    also the largest such alpha (10 more solves).
    """
    K = np.asarray(K, dtype=float)
    n = I_tilde.shape[-1]
    A, _ = control.error_dynamics_matrices(n)
    B = _state_B(I_tilde)
    lmis: dict[tuple[int, ...], tuple[cp.Problem, cp.Variable, cp.Variable, cp.Parameter]] = {}
    start = _initial_active(I_tilde)

    def lmi(active: np.ndarray) -> tuple[cp.Problem, cp.Variable, cp.Variable, cp.Parameter]:
        """The LMI at ``active``: compiled once, re-solved at every alpha of the bisection."""
        key = tuple(int(i) for i in active)
        if key not in lmis:
            lmis[key] = _polytopic_lmi(A, B[active], K)
        return lmis[key]

    def margin(alpha: float) -> tuple[float, int]:
        nonlocal start
        active = start
        for _ in range(ACTIVE_ROUNDS):
            prob, S, t, a = lmi(active)
            a.value = alpha
            # Any S will do: the margin returned is the one checked here, whatever the solver's status.
            _solve(prob, "the polytopic LMI certificate of K", accept_inaccurate=True)
            Sv = 0.5 * (S.value + S.value.T)
            Sv = Sv / np.trace(Sv)
            if np.linalg.eigvalsh(Sv)[0] <= 0.0:
                return -np.inf, len(active)
            X = (A + alpha * np.eye(3 * n) + B @ K) @ Sv
            worst = np.linalg.eigvalsh(X + np.swapaxes(X, -1, -2))[:, -1]
            grown = _grow(active, worst, max(-float(t.value), -float(worst[active].max())) + 1e-9)
            if grown is None:
                start = active  # the next alpha starts from this set: most of the bisection then grows none
                return -float(worst.max()), len(active)
            active = grown
        return -np.inf, len(active)

    form = "LMI (15), polytopic over the samples' hull (active set)"
    try:
        m0, size = margin(decay)
    except LMIError as exc:
        return {"formulation": form, "feasible": False, "margin": None, "note": str(exc)}
    result: dict[str, Any] = {"formulation": form, "feasible": m0 > STRICT, "margin": m0, "active_samples": size}
    if result["feasible"] and bisect:
        result["max_certified_decay"] = _largest_certified_decay(lambda alpha: margin(alpha)[0], decay)
    return result


def _polytopic_lmi(
    A: np.ndarray, B: np.ndarray, K: np.ndarray
) -> tuple[cp.Problem, cp.Variable, cp.Variable, cp.Parameter]:
    """Maximise t with ``(A + alpha I + B_i K) S + S (...)^T <= -t I`` for every ``B_i`` of ``B`` (m, 3n, n),
    ``S >> 0``, ``trace S = 1``; alpha a parameter. The problem and its S, t and alpha."""
    size = A.shape[0]
    S = cp.Variable((size, size), symmetric=True, name="S")
    t = cp.Variable(name="t")
    a = cp.Parameter(name="alpha")
    cons = [S >> 0, cp.trace(S) == 1]
    for Bi in B:
        X = (A + Bi @ K) @ S + a * S
        cons.append(0.5 * ((X + X.T) + (X + X.T).T) << -t * np.eye(size))
    return cp.Problem(cp.Maximize(t), cons), S, t, a


def _largest_certified_decay(
    margin: Callable[[float], float], decay: float, high: float = 5.0, steps: int = 10
) -> float:
    """The largest decay rate alpha in [decay, high] whose ``margin(alpha)`` certifies (> STRICT): ``steps``
    bisections from a certified ``decay``; a solver failure counts as not certified."""
    lo, hi = decay, high
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        try:
            ok = margin(mid) > STRICT
        except LMIError:
            ok = False
        lo, hi = (mid, hi) if ok else (lo, mid)
    return lo


def pole_cloud(K: np.ndarray, I_tilde: np.ndarray) -> np.ndarray:
    """Eigenvalues (N, 3 n_out) of ``A + B_i K`` with ``B_i = [I~_i; 0; 0]`` for every sample (N, n_out, n_out)."""
    A, _ = control.error_dynamics_matrices(I_tilde.shape[-1])
    return np.linalg.eigvals(A + _state_B(I_tilde) @ np.asarray(K))


def is_block_isotropic(K: np.ndarray, tol: float = 1e-9) -> bool:
    """Whether each n_out x n_out block of K is a multiple of I (then the loop is the same at every q1)."""
    K = np.asarray(K)
    n = K.shape[0]
    blocks = [K[:, n * j : n * j + n] for j in range(3)]
    return all(np.abs(b - b[0, 0] * np.eye(n)).max() < tol for b in blocks)


def pole_stats(poles: np.ndarray, K: np.ndarray) -> dict[str, Any]:
    """Slowest and fastest pole (real parts), minimum damping, nominal poles (B = I)."""
    A, B0 = control.error_dynamics_matrices(np.shape(K)[0])
    nominal = np.linalg.eigvals(A + B0 @ np.asarray(K))
    nominal = nominal[np.argsort(nominal.real)]
    magnitude = np.abs(poles)
    # A pole at 0 (a zero gain) has no damping ratio: counted as 0, the least damped there is.
    damping = np.divide(-poles.real, magnitude, out=np.zeros_like(magnitude), where=magnitude > 0)
    return {
        "max_real": float(poles.real.max()),
        "slowest": float(poles.real.max()),
        "fastest": float(poles.real.min()),
        "min_damping": float(damping.min()),
        "max_magnitude": float(np.abs(poles).max()),
        "stable_fraction": float(np.mean(np.all(poles.real < 0, axis=-1))),
        "nominal": [[float(p.real), float(p.imag)] for p in nominal],
    }


def random_q1_samples(samples: UncertaintySamples, seed: int) -> np.ndarray:
    """``I~`` at random shoulder angles: ``I~(q1) = R(q1) I~(0) R(q1)^T`` since J(q1, ...) = R(q1) J(0, ...).

    R rotates (x, y) and leaves an orientation output phi alone (task "pose").
    """
    q1 = np.random.default_rng(seed).uniform(0.0, 2 * np.pi, size=samples.I_tilde.shape[0])
    c, s = np.cos(q1), np.sin(q1)
    R = np.broadcast_to(np.eye(samples.I_tilde.shape[-1]), samples.I_tilde.shape).copy()
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = c, -s, s, c
    return R @ samples.I_tilde @ np.swapaxes(R, -1, -2)


def _design_from_samples(
    samples: UncertaintySamples,
    options: SynthesisOptions,
    given_K: np.ndarray | None,
    cover_method: CoverMethod,
    full_design: bool,
    t0: float,
    extra: dict[str, Any],
) -> tuple[dict[str, Any], np.ndarray]:
    """The cover, the synthesis (or the given K), its certificate and pole cloud: :func:`design`'s report."""
    cover = fit_cover(samples.I_tilde, cover_method)
    hull = uses_hull(cover.n_out)
    vertices = hull_vertices(samples.I_tilde) if hull else None
    extras: dict[str, Any] = {}
    if given_K is None:
        res = synthesise(cover, options, vertices, samples.I_tilde)
        K = res.K
        extras = res.extras
        method: dict[str, Any] = {"kind": "synthesised", **options.as_dict(), "solve_time_s": res.solve_time_s}
    else:
        K = np.asarray(given_K, dtype=float)
        method = {"kind": "given"}
    synth_s = time.perf_counter() - t0
    certificate = certify(K, cover)
    poles = pole_cloud(K, samples.I_tilde)
    stats = pole_stats(poles, K)
    eig = np.linalg.eigvals(samples.I_tilde)
    report: dict[str, Any] = {
        "K": K.tolist(),
        "method": method,
        "cover": cover.as_dict(),
        "hull_vertices": len(vertices) if vertices is not None else None,
        "certificate": certificate,
        "poles": stats,
        "block_isotropic": is_block_isotropic(K),
        "samples": {
            "n": samples.I_tilde.shape[0],
            "seed": samples.seed,
            "random_q1": full_design,
            "elbow_range_rad": list(samples.elbow_range),
            "I_tilde_eig_range": [float(eig.real.min()), float(eig.real.max())],
        },
        **extra,
        "time_s": {"sampling_and_synthesis": synth_s, "total": time.perf_counter() - t0},
    }
    if extras:
        report["method"]["active_set"] = extras
    if not report["block_isotropic"]:
        report["poles_random_q1"] = pole_stats(pole_cloud(K, random_q1_samples(samples, samples.seed + 1)), K)
    report["time_s"]["total"] = time.perf_counter() - t0
    return report, poles


def design(
    scenario: Scenario,
    n: int = 10_000,
    seed: int = 0,
    options: SynthesisOptions | None = None,
    given_K: np.ndarray | None = None,
    cover_method: CoverMethod = "sdp",
    box_pct: float | None = None,
) -> tuple[dict[str, Any], np.ndarray]:
    """Synthesise (or, with ``given_K``, only check) a gain; return its report and pole cloud (N, 6).

    The report holds K, the method and options, the cover, the LMI certificate,
    the pole statistics (also at random q1 when K is not block-isotropic), the
    samples' seed and N, and timings. Raises CoverError or LMIError.
    """
    options = options or SynthesisOptions()
    t0 = time.perf_counter()
    # A full K behaves differently at every q1 (I~(q1) = R I~(0) R^T): design it over random q1.
    full_design = given_K is None and options.structure == "full"
    samples = sample_uncertainty(scenario, n, seed, random_q1=full_design, box_pct=box_pct)
    extra = {"paper": PAPER_POLES, "estimates": box_description(box_pct)}
    return _design_from_samples(samples, options, given_K, cover_method, full_design, t0, extra)


#: Joints 2 and 3 of :meth:`PlanarChain.three_link` [rad]: sin q2 >= 0.56 keeps the pose Jacobian
#: (det J = l1 l2 sin q2) well-conditioned; q3 spans a wrist range of +- 1 rad.
THREE_LINK_JOINT_RANGES: tuple[tuple[float, float], ...] = ((0.6, 2.4), (-1.0, 1.0))
#: Default decay rate of a chain design [1/s] (0.25, the paper's, is infeasible for the 3-link arm at +- 10 %).
CHAIN_DECAY = 0.1


def design_for_chain(
    arm: PlanarChain,
    task: chain.Task = "pose",
    pct: float = 0.1,
    joint_ranges: Sequence[tuple[float, float]] | None = None,
    n: int = 10_000,
    seed: int = 0,
    options: SynthesisOptions | None = None,
    given_K: np.ndarray | None = None,
    cover_method: CoverMethod = "sdp",
    hat_center: np.ndarray | None = None,
    hat_half: np.ndarray | None = None,
) -> tuple[dict[str, Any], np.ndarray]:
    """Synthesise (or check) K (n_out, 3 n_out) for an n-link chain; its report and pole cloud (N, 3 n_out).

    Samples of :func:`sample_chain_uncertainty` (estimates +- ``pct`` of ``arm``'s base
    parameters and lengths, joints 2..n in ``joint_ranges``, default
    :data:`THREE_LINK_JOINT_RANGES` for 3 links). For a K of identical blocks the
    design runs on the samples transformed by :func:`output_similarity` (same poles,
    and the certificate carries over); the certificate is :func:`certify_polytopic`
    on the original or the transformed samples, whichever solve gives the larger
    margin, and the norm-bounded LMI (15) over the cover is reported as well. The pole cloud
    is of the untransformed samples. Raises LMIError.
    """
    options = options or SynthesisOptions(decay=CHAIN_DECAY)
    if joint_ranges is None:
        if arm.n != 3:
            raise ValueError("joint_ranges are needed for an arm that is not 3-link")
        joint_ranges = THREE_LINK_JOINT_RANGES
    t0 = time.perf_counter()
    full_design = given_K is None and options.structure == "full"
    samples = sample_chain_uncertainty(
        arm, task, joint_ranges, n, seed, pct, hat_center, hat_half, random_q1=full_design
    )
    n_out = samples.I_tilde.shape[-1]
    isotropic = is_block_isotropic(given_K) if given_K is not None else options.structure == "isotropic"
    T, delta = output_similarity(samples.I_tilde) if isotropic else (np.eye(n_out), 0.0)
    It = T @ samples.I_tilde @ np.linalg.inv(T)
    cover = fit_cover(It, cover_method, check=False)
    vertices = hull_vertices(It) if uses_hull(n_out) else None
    K, method = _chain_K(cover, options, vertices, It, given_K)
    synth_s = time.perf_counter() - t0
    certificate, norm_bounded = _chain_certificates(K, samples.I_tilde, It if isotropic else None, cover)
    poles = pole_cloud(K, samples.I_tilde)
    report: dict[str, Any] = {
        "K": K.tolist(),
        "method": method,
        "output_similarity": {"T": T.tolist(), "delta": delta},
        "cover": cover.as_dict(),
        "certificate": certificate,
        "norm_bounded_certificate": norm_bounded,
        "poles": pole_stats(poles, K),
        "block_isotropic": is_block_isotropic(K),
        "samples": {"n": n, "seed": seed, "random_q1": full_design, **_sample_ranges(samples.I_tilde)},
        "arm": _arm_section(arm, task, pct, samples.joint_ranges),
        "time_s": {"sampling_and_synthesis": synth_s, "total": time.perf_counter() - t0},
    }
    if not report["block_isotropic"]:
        report["poles_random_q1"] = pole_stats(pole_cloud(K, random_q1_samples(samples, seed + 1)), K)
    return report, poles


def _chain_K(
    cover: NormBoundedCover,
    options: SynthesisOptions,
    vertices: np.ndarray | None,
    I_tilde: np.ndarray,
    given_K: np.ndarray | None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """The synthesised K (or ``given_K``) and how it was made, for the report's ``method``."""
    if given_K is not None:
        return np.asarray(given_K, dtype=float), {"kind": "given"}
    res = synthesise(cover, options, vertices, I_tilde)
    method: dict[str, Any] = {"kind": "synthesised", **options.as_dict(), "solve_time_s": res.solve_time_s}
    if res.extras:
        method["active_set"] = res.extras
    return res.K, method


def _chain_certificates(
    K: np.ndarray, I_tilde: np.ndarray, transformed: np.ndarray | None, cover: NormBoundedCover
) -> tuple[dict[str, Any], dict[str, Any]]:
    """A chain design's polytopic certificate (on the original samples ``I_tilde`` or the ``transformed`` ones,
    whichever solve gives the larger margin) and the norm-bounded LMI (15) over the cover."""
    # Either set's certificate holds for the other when K has identical blocks; they differ only numerically.
    candidates = {"original": I_tilde} if transformed is None else {"original": I_tilde, "transformed": transformed}
    margins = {k: certify_polytopic(K, v, bisect=False)["margin"] for k, v in candidates.items()}
    best = max(margins, key=lambda k: -np.inf if margins[k] is None else margins[k])
    certificate = {**certify_polytopic(K, candidates[best]), "samples": best}
    norm_bounded = (
        certify(K, cover, bisect=False)
        if cover.excludes_singular
        else {"feasible": False, "note": "the cover contains a singular B: no K can be certified by it"}
    )
    return certificate, norm_bounded


def _sample_ranges(I_tilde: np.ndarray) -> dict[str, Any]:
    """The samples' eigenvalue and singular-value ranges, for the report."""
    eig = np.linalg.eigvals(I_tilde)
    sv = np.linalg.svd(I_tilde, compute_uv=False)
    return {
        "I_tilde_eig_real_range": [float(eig.real.min()), float(eig.real.max())],
        "I_tilde_eig_max_imag": float(np.abs(eig.imag).max()),
        "I_tilde_singular_value_range": [float(sv.min()), float(sv.max())],
    }


def _arm_section(arm: PlanarChain, task: str, pct: float, joint_ranges: Sequence[Sequence[float]]) -> dict[str, Any]:
    """The designed arm, for the report."""
    return {
        "masses_kg": list(arm.masses),
        "lengths_m": list(arm.lengths),
        "com_m": list(arm.com),
        "inertias_kgm2": list(arm.inertias),
        "base_parameters": arm.base_parameters().tolist(),
        "task": task,
        "pct": pct,
        "joint_ranges_rad": [list(r) for r in joint_ranges],
    }


def path_joint_ranges(scenario: Scenario, margin: float = 0.1) -> tuple[tuple[float, float], ...]:
    """Ranges [rad] of joints 2..n over the scenario's path (inverse kinematics at the true lengths), +- ``margin``.

    The elbow branch is the initial state's (the sign of q2). For 3 links (the pose) the wrist is the end
    effector less the last link along theta, and q3 = theta - q1 - q2, wrapped to (-pi, pi].
    """
    from robustrack.model import reference

    n, sim = scenario.n_joints, scenario.simulation
    L = scenario.true_params()[-n:]
    t = np.linspace(0.0, sim.duration_s, min(sim.n_steps + 1, 20_001))
    path = scenario.reference.path()
    theta = reference.orientation(t, path)[0]
    wrist = reference.wrist(t, path, L[2]) if n == 3 else reference.reference(t, path)[0]
    c2 = (np.sum(wrist**2, axis=-1) - L[0] ** 2 - L[1] ** 2) / (2 * L[0] * L[1])
    q2 = np.sign(scenario.initial_state()[1] or 1.0) * np.arccos(np.clip(c2, -1.0, 1.0))
    ranges = [(float(q2.min()) - margin, float(q2.max()) + margin)]
    if n == 3:
        q1 = np.arctan2(wrist[:, 1], wrist[:, 0]) - np.arctan2(L[1] * np.sin(q2), L[0] + L[1] * np.cos(q2))
        q3 = np.angle(np.exp(1j * (theta - q1 - q2)))
        ranges.append((max(-np.pi, float(q3.min()) - margin), min(np.pi, float(q3.max()) + margin)))
    return tuple(ranges)


def design_for_scenario_arm(
    scenario: Scenario,
    n: int = 10_000,
    seed: int = 0,
    options: SynthesisOptions | None = None,
    given_K: np.ndarray | None = None,
    box_pct: float | None = None,
) -> tuple[dict[str, Any], np.ndarray]:
    """:func:`design_for_chain` for a scenario's ``arm``: the estimates in :func:`estimate_box`, joints 2..n
    over the path (:func:`path_joint_ranges`)."""
    spec = scenario.spec()
    if spec.form != "chain":
        raise ValueError("the scenario has no arm section: use design()")
    center, half = estimate_box(scenario, box_pct)
    ranges = path_joint_ranges(scenario)
    task = build.arm_model(scenario).task  # the model's task (3 links: the pose), as the loop's
    report, poles = design_for_chain(
        spec.chain(),
        task,
        joint_ranges=ranges,
        n=n,
        seed=seed,
        options=options,
        given_K=given_K,
        hat_center=center,
        hat_half=half,
    )
    report["estimates"] = box_description(box_pct)
    report["arm"].pop("pct")
    return report, poles


def uncertified_reason(report: dict[str, Any]) -> str | None:
    """Why the K of a :func:`design` report must not be written as a certified gain, or None when it may."""
    cert, p = report["certificate"], report["poles"]
    if not cert["feasible"]:
        detail = cert.get("note") or f"margin {cert['margin']:.3g} <= {STRICT:g}"
        return f"LMI (15) does not certify this K over the uncertainty cover ({detail})"
    if p["stable_fraction"] < 1.0:
        return (
            f"this K leaves {100 * (1 - p['stable_fraction']):.2f} % of the Monte Carlo samples unstable "
            f"(slowest pole {p['slowest']:.3g} 1/s)"
        )
    return None
