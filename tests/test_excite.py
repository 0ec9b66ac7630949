"""robustrack excite: the criteria's closed forms, the design's harmonics, a search that improves the bound within
the limits, and a design file that 'robustrack run' replays to the same trajectory."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import Collect, cli

from robustrack.config.scenario import Scenario, load_scenario
from robustrack.sim import simulate
from robustrack.studies import excite
from robustrack.studies.identify import identify

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.unit
def test_the_criteria_are_trace_log_determinant_and_largest_eigenvalue_in_relative_units() -> None:
    nominal = np.array([2.0, 0.5])
    S = np.array([[0.04, 0.01], [0.01, 0.09]])  # relative covariance
    B = S * np.outer(nominal, nominal)
    assert excite.criterion(B, nominal, "A") == pytest.approx(0.13, rel=1e-14)
    assert excite.criterion(B, nominal, "D") == pytest.approx(np.log(0.04 * 0.09 - 0.01**2), rel=1e-14)
    assert excite.criterion(B, nominal, "E") == pytest.approx(np.linalg.eigvalsh(S)[-1], rel=1e-14)


def test_coefficients_go_to_their_fields_and_zero_is_the_papers_path() -> None:
    d = excite.Design(duration_s=2.0, harmonics=2, rate_rad_s=0.7)
    sc = Scenario()
    assert excite.with_harmonics(sc, np.zeros(4), d).reference == sc.reference
    ref = excite.with_harmonics(sc, np.array([0.01, 0.02, 0.3, -0.1]), d, duration_s=5.0)
    assert ref.reference.kind == "fourier" and ref.reference.excite_s == 2.0 and ref.simulation.duration_s == 5.0
    assert ref.reference.r_harmonics_m == (0.01, 0.02) and ref.reference.phi_harmonics_rad == (0.3, -0.1)
    assert ref.reference.harmonics_rate_rad_s == 0.7 and excite.Design(duration_s=20.0).rate == pytest.approx(np.pi / 5)
    three = load_scenario(ROOT / "configs" / "three_link.yaml")
    assert excite.coordinates(three)[-1] == "theta_harmonics_rad"


def test_the_search_lowers_the_criterion_within_the_limits() -> None:
    sc = Scenario()
    d = excite.Design("D", duration_s=1.0, harmonics=1, rate_rad_s=3.0, budget=8)
    limits = excite.Limits(torque_Nm=0.6, rate_rad_s=1.0)
    paper, best, evaluations = excite.design(sc, d, limits)
    assert paper.feasible and np.all(paper.x == 0) and len(evaluations) <= d.budget + 1
    assert best.feasible and best.value < paper.value - 0.3, (paper.value, best.value)
    assert best.peak_torque <= 0.6 and best.peak_rate <= 1.0
    assert all(e.value >= best.value for e in evaluations if e.feasible)
    # Below the paper's own peak torque (its start, 0.24 N m) nothing is feasible, and the search says so.
    _, none, _ = excite.design(sc, excite.Design(duration_s=1.0, harmonics=1, budget=3), excite.Limits(torque_Nm=0.1))
    assert not none.feasible and "peak torque" in none.why


def test_the_design_file_replays_the_designed_trajectory(tmp_path: Path) -> None:
    out = tmp_path / "design.yaml"
    args = [
        "excite",
        "--duration",
        "1",
        "--harmonics",
        "1",
        "--rate",
        "3",
        "--budget",
        "5",
        "--trials",
        "2",
        "--out",
        str(out),
        "--json",
    ]
    res = cli(*args)
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert out.read_text().startswith("# robustrack excite: criterion D at T = 1 s")
    design = load_scenario(out)
    assert design.reference.kind == "fourier" and design.simulation.duration_s == Scenario().simulation.duration_s
    assert design.simulation.trials == 2  # scored on two trials: the peaks their largest, the bound their mean
    # Its first T seconds are the trajectories the search scored: the same peaks and bound.
    first = design.with_overrides(simulation={"duration_s": 1.0})
    records = Collect()
    simulate.run(first, [records])
    assert np.abs(records["u"]).max() == rep["design"]["peak_torque_Nm"]
    r = identify(first)
    got = r.bound_std[-1, [r.state_names.index(n) for n in ("a", "L1")]]
    np.testing.assert_allclose(got, [rep["design"]["bound_std"]["a"], rep["design"]["bound_std"]["L1"]], rtol=1e-12)
    assert rep["design"]["criterion"] < rep["paper"]["criterion"]
    # A second design at the same --out replaces it; a file robustrack did not write, never.
    assert cli(*args).exit_code == 0
    mine = tmp_path / "mine.yaml"
    mine.write_text("mode: filter\n")
    res = cli("excite", "--duration", "1", "--budget", "1", "--out", str(mine))
    assert (
        res.exit_code == 2
        and "is not a robustrack excite design" in res.output
        and mine.read_text() == "mode: filter\n"
    )


@pytest.mark.parametrize(
    ("args", "message", "code"),
    [
        (["--criterion", "F"], "--criterion: 'F' is not one of A, D, E", 2),
        (["--duration", "0"], "--duration: give a positive finite number", 2),
        (["--duration", "1.005"], "--duration", 2),
        (["configs/perfect.yaml"], "mode 'perfect' runs no filter", 2),
        (["--trials", "0"], "simulation.trials", 2),
        (["--duration", "0.5", "--budget", "2", "--max-torque", "0.05"], "no path within the limits", 1),
    ],
)
def test_excite_refuses_bad_input_with_one_line(
    args: list[str], message: str, code: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(ROOT)
    res = cli("excite", *args, "--out", str(tmp_path / "d.yaml"))
    assert res.exit_code == code, res.output
    assert message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "d.yaml").exists()


def test_an_exciting_path_runs_the_same_on_jax() -> None:
    pytest.importorskip("jax")
    sc = excite.with_harmonics(  # the paper's arm: the 3-link arm's compilation takes half a minute
        Scenario().with_overrides(simulation={"trials": 2}),
        np.array([0.02, 0.0, 0.2, 0.1]),
        excite.Design(duration_s=1.0, harmonics=2, rate_rad_s=3.0),
        duration_s=1.5,
    )
    a, b = Collect(), Collect()
    simulate.run(sc, [a])
    simulate.run(sc, [b], backend="jax")
    for name in ("z_ref", "ddz_ref", "u", "x_hat"):
        np.testing.assert_allclose(b[name], a[name], rtol=1e-10, atol=1e-12, err_msg=name)
