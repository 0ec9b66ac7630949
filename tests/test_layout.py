"""The state layout: the paper's 9 states unchanged, a chosen subset of parameters, names in logs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import Collect

from robustrack.config import build
from robustrack.config.scenario import STATE_NAMES, Scenario
from robustrack.io.log import read_log
from robustrack.model.layout import StateLayout
from robustrack.sim import simulate, system
from robustrack.sim.runner import execute

pytestmark = pytest.mark.unit


def test_default_layout_is_the_papers_nine_states() -> None:
    lay = build.layout(Scenario())
    assert lay == StateLayout()
    assert lay.names == STATE_NAMES == ("q1", "q2", "w1", "w2", "a", "b", "d", "L1", "L2")
    assert (lay.n_state, lay.n_sigma, lay.n_model, lay.n_joint_state) == (9, 19, 5, 4)
    assert (lay.q, lay.w, lay.p, lay.joint) == (slice(0, 2), slice(2, 4), slice(4, 9), slice(0, 4))
    assert (lay.model_dynamics, lay.model_lengths) == (slice(0, 3), slice(3, 5))
    assert [lay.index(n) for n in STATE_NAMES] == list(range(9))
    assert StateLayout.from_names(list(lay.names)) == lay


def test_subset_layout_places_and_fills_parameters() -> None:
    lay = StateLayout(params=("d", "L1"))
    assert lay.names == ("q1", "q2", "w1", "w2", "d", "L1") and lay.n_state == 6
    x = np.array([[1.0, 2.0, 3.0, 4.0, 30.0, 40.0]])
    nominal = np.array([10.0, 20.0, 0.0, 0.0, 50.0])
    np.testing.assert_array_equal(lay.model_vector(x, nominal), [[10.0, 20.0, 30.0, 40.0, 50.0]])
    model = np.array([[0.6, 0.1, 0.15, 0.5, 0.45]])
    np.testing.assert_array_equal(lay.augment(x[:, :4], model), [[1.0, 2.0, 3.0, 4.0, 0.15, 0.5]])
    np.testing.assert_array_equal(lay.from_full(np.arange(9.0)), [0.0, 1.0, 2.0, 3.0, 6.0, 7.0])
    with pytest.raises(ValueError, match="distinct names"):
        StateLayout(params=("a", "a"))
    with pytest.raises(ValueError, match="distinct names"):
        StateLayout(params=("m1",))


def test_known_lengths_equal_nine_states_with_the_lengths_pinned() -> None:
    """Estimating a, b, d with L1, L2 known (7 states) equals the 9-state filter whose L1, L2 prior is a point.

    The 9-state run's lengths start at the truth with std 1e-9 m and no random walk. With alpha = 1 the
    unscented transform of n states puts its sigma points at sqrt(n + kappa) and weights 1 / (2 (n + kappa));
    kappa = 0 for 9 states and 2 for 7 give the same spread, and the 9-state run's four sigma points along
    L1, L2 sit (to 1e-9) on the centre, carrying the 7-state centre weight kappa / (n + kappa) = 2 / 9. So in
    exact arithmetic the two filters agree up to the 1e-9 m spread of the lengths.
    """
    exact = {"L1": {"estimate": 0.5, "std": 1e-9}, "L2": {"estimate": 0.5, "std": 1e-9}}
    base = Scenario().with_overrides(
        simulation={"trials": 2, "duration_s": 3.0},
        prior=exact,
        filter={"param_noise_var": {"L1": 0.0, "L2": 0.0}, "kappa": 0.0},
    )
    seven = base.with_overrides(filter={"estimated_params": ["a", "b", "d"], "kappa": 2.0})
    assert build.layout(seven).n_state == 7
    a, b = Collect(), Collect()
    simulate.run(base, [a])
    simulate.run(seven, [b])
    assert b["x_hat"].shape[-1] == 7
    np.testing.assert_allclose(b["x_hat"], a["x_hat"][..., :7], rtol=0, atol=1e-12)  # measured 2.2e-14
    np.testing.assert_allclose(b["u"], a["u"], rtol=0, atol=1e-12)
    assert (
        np.abs(b["x_hat"][-1, :, 4:7] - base.true_params()[:3]).max()
        < np.abs(b["x_hat"][0, :, 4:7] - base.true_params()[:3]).max()
    )


def test_a_log_names_its_states_and_metrics_skip_unestimated_parameters(tmp_path) -> None:
    sc = Scenario().with_overrides(
        simulation={"trials": 1, "duration_s": 1.0}, filter={"estimated_params": ["a", "L2"]}
    )
    report = execute(sc, tmp_path / "run.h5")
    log = read_log(tmp_path / "run.h5")
    assert json.loads(log.attrs["state_names"]) == ["q1", "q2", "w1", "w2", "a", "L2"]
    assert log.layout.n_state == 6 and log.series["x_hat"].shape[-1] == 6 and log.series["P_diag"].shape[-1] == 6
    errs = report["per_trial"][0]["param_error_final"]
    assert errs["b"] is None and errs["L1"] is None and errs["a"] is not None and errs["L2"] is not None
    assert system.loop_params(sc).Q.shape == (6, 6)
