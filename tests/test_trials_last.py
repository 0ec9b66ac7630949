"""TrialsLast (the JAX driver's layout) against plain batch-first numpy, run here on numpy arrays."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from robustrack.config.scenario import Scenario
from robustrack.core import primitives
from robustrack.core import trials_last as tl
from robustrack.core.xp import namespace
from robustrack.loop import closed_loop
from robustrack.sim import system

pytestmark = pytest.mark.unit


def _as_batch_first(x: object, T: int) -> np.ndarray:
    return np.moveaxis(tl.unwrap(x, T, np), -1, 0)


def test_array_operations_match_batch_first() -> None:
    rng = np.random.default_rng(0)
    T = 3
    A = rng.normal(size=(T, 4, 5))
    b = rng.normal(size=(5,))  # no trial axis: broadcasts like a shared constant
    a = tl.wrap(A, np)
    xp = namespace(a)
    assert a.shape == (4, 5) and a.ndim == 2 and a.trials == T
    cases = {
        "index": (a[..., 1], A[..., 1]),
        "slice": (a[..., 1:3, None, :], A[..., 1:3, None, :]),
        "leading index": (a[0], A[:, 0]),
        "arith": (2.0 * a - b / (1.0 + a * a), 2.0 * A - b / (1.0 + A * A)),
        "reflected": (b - a, b - A),
        "compare": ((a > b) | ~(a < 0.0), (b < A) | ~(A < 0.0)),
        "stack": (xp.stack([a[..., 0], b[0] + 0.0 * a[..., 1], a[..., 2]], axis=-1), A[..., [0, 1, 2]] * [1, 0, 1]),
        "concat": (xp.concat([a, a[..., :2]], axis=-1), np.concatenate([A, A[..., :2]], axis=-1)),
        "where": (xp.where(a > 0.0, a, b), np.where(A > 0.0, A, b)),
        "sum": (xp.sum(a, axis=-2), A.sum(axis=-2)),
        "all": (xp.all(a > -10.0, axis=(-2, -1)), np.all(A > -10.0, axis=(-2, -1))),
        "transpose": (xp.matrix_transpose(a), np.swapaxes(A, -1, -2)),
        "sqrt abs": (xp.sqrt(xp.abs(a)), np.sqrt(np.abs(A))),
    }
    cases["stack"] = (cases["stack"][0], np.stack([A[..., 0], np.full((T, 4), b[0]), A[..., 2]], axis=-1))
    for name, (got, want) in cases.items():
        np.testing.assert_allclose(_as_batch_first(got, T), want, rtol=0, atol=1e-15, err_msg=name)
    sq = tl.wrap(rng.normal(size=(T, 4, 4)), np)
    np.testing.assert_array_equal(
        _as_batch_first(xp.linalg.diagonal(sq), T), np.diagonal(_as_batch_first(sq, T), axis1=-2, axis2=-1)
    )
    np.testing.assert_array_equal(_as_batch_first(xp.broadcast_to(b, (4, 5)) + 0.0 * a, T), np.broadcast_to(b, A.shape))
    np.testing.assert_array_equal(_as_batch_first(xp.broadcast_to(a[..., :1], (4, 5)), T), np.repeat(A[..., :1], 5, -1))


@pytest.fixture(params=["elementwise", "library"])
def forms(request: pytest.FixtureRequest) -> Iterator[str]:
    """The primitives' forms of XLA CPU (elementwise) and of XLA GPU (library), here on numpy arrays."""
    primitives.configure(f"numpy:{request.param}")
    yield request.param
    primitives.configure()


@pytest.mark.filterwarnings("ignore:invalid value encountered in sqrt")  # the corrupted covariance
@pytest.mark.parametrize("kind", ["ukf", "srukf"])
def test_closed_loop_step_equals_batch_first_run(kind: str, forms: str) -> None:
    sc = Scenario().with_overrides(
        simulation={"trials": 4, "duration_s": 0.5}, sensors={"joint": {"rate_hz": 50.0}}, filter={"kind": kind}
    )
    T = 4
    params = system.loop_params(sc)
    trial = system.trial_params(sc, system.sample_truth(sc))
    ref = closed_loop.init_carry(params, trial)
    last = {k: tl.wrap(v, np) for k, v in ref.items()}
    rng = np.random.default_rng(1)
    for k in range(40):
        noise = rng.standard_normal((T, 4))
        corrupt = np.arange(T) == 2 if k == 25 else np.zeros(T, dtype=bool)
        noises = {closed_loop.noise_key("joint"): noise[:, 0:2], closed_loop.noise_key("position"): noise[:, 2:4]}
        inp = {"k": k, **noises, "last": False, "corrupt": corrupt}
        ref, rec_ref = closed_loop.step(params, trial, ref, inp)
        inp_last = {**inp, **{n: tl.wrap(v, np) for n, v in noises.items()}, "corrupt": tl.wrap(corrupt, np)}
        last, rec_last = closed_loop.step(params, trial.map(lambda a: tl.wrap(a, np)), last, inp_last)
        for name, want in rec_ref.items():
            got = tl.unwrap(rec_last[name], T, np)
            got = got[..., 0] if name in closed_loop.SHARED_RECORDS else np.moveaxis(got, -1, 0)
            # Both runs take the same forms; the layouts sum in different orders, so rounding differs.
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12, err_msg=f"{name} at step {k}")
    np.testing.assert_array_equal(_as_batch_first(last["failure"], T), ref["failure"])
    assert ref["failure"][2] == closed_loop.Failure.COVARIANCE_NOT_PD and ref["failure_step"][2] == 25
