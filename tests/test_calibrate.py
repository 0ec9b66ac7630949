"""robustrack calibrate: the search against closed-form NEES curves, and a calibrated file that 'robustrack run'
replays to the NEES the search found."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import cli

from robustrack.config.scenario import Scenario, load_scenario
from robustrack.sim import runner
from robustrack.studies import calibrate as cal

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]
#: 200 trials of the paper's 9 states: the band 8.42..9.60, the stopping rule's tolerance 0.147.
SC200 = Scenario().with_overrides(simulation={"trials": 200})


def _closed_form(monkeypatch: pytest.MonkeyPatch, nees: Callable[[float], float]) -> list[float]:
    """Replace the closed loop by ``nees(scale)``; returns the scales the search asked for."""
    asked: list[float] = []

    def evaluate(sc: Scenario, scale: float, backend: str = "numpy") -> cal.Point:
        asked.append(scale)
        return cal.Point(scale, nees(scale), 0.0, 1e-3, 0)

    monkeypatch.setattr(cal, "evaluate", evaluate)
    return asked


@pytest.mark.unit
@pytest.mark.parametrize("s0", [3e-3, 0.5, 421.7, 2e5])
def test_the_search_finds_the_walk_of_a_closed_form_nees(monkeypatch: pytest.MonkeyPatch, s0: float) -> None:
    """NEES(s) = 9 (s0 / s)^0.1 falls through 9 at s0: the bracket by decades, then the bisection in log scale,
    stop within an eighth of the band's width of 9 (0.147), so s within 10 log10(1 + 0.147 / 9) decades of s0,
    and in at most 13 runs (decades to the crossing, then about 4 halvings of one decade)."""
    asked = _closed_form(monkeypatch, lambda s: 9.0 * (s0 / s) ** 0.1 if s > 0 else math.inf)
    c = cal.calibrate(SC200, budget=30)
    lo, hi = c.band
    assert c.consistent and abs(c.best.nees - 9.0) <= (hi - lo) / 8 and not c.at_limit
    assert abs(math.log10(c.best.scale / s0)) <= 10 * math.log10(1 + (hi - lo) / 8 / 9.0) + 1e-12
    assert asked[0] == 1.0 and len(asked) <= 13 and c.given.scale == 1.0


@pytest.mark.unit
def test_a_walk_at_which_every_trial_fails_bounds_the_bracket(monkeypatch: pytest.MonkeyPatch) -> None:
    """Above 50 x the walk every trial fails (no NEES): that run is too much walk, and the search bisects below it."""
    _closed_form(monkeypatch, lambda s: 9.0 * (30.0 / s) ** 0.1 if s < 50.0 else math.nan)
    c = cal.calibrate(SC200, budget=20)
    assert c.consistent and 10.0 < c.best.scale < 50.0 and abs(c.best.nees - 9.0) <= 0.15


@pytest.mark.unit
def test_the_best_run_is_one_inside_the_band_before_any_outside() -> None:
    """The 4-trial band 5.33..13.61 is skewed: 13.7 (outside) is nearer 9 in ratio than 5.5 (inside), not in
    distance; the run inside wins either way."""
    runs = [cal.Point(s, v, 0.0, 1e-3, 0) for s, v in ((1.0, 20.0), (10.0, 13.7), (100.0, 5.5))]
    assert cal._best(runs, 9.0, (5.33, 13.61)).scale == 100.0
    assert cal._best([cal.Point(1.0, math.nan, 0.0, math.nan, 4)], 9.0, (5.33, 13.61)).scale == 1.0


def test_a_walk_at_the_end_of_the_range_is_written_with_a_note(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """NEES(s) = 9 (4e6 / s)^0.1 crosses 9 beyond 1e6 x the walk: the last decade's run is kept, and said to be."""
    _closed_form(monkeypatch, lambda s: 9.0 * (4e6 / s) ** 0.1)
    out = tmp_path / "c.yaml"
    res = cli("calibrate", "--out", str(out))  # one trial: the band 2.70..19.0
    assert res.exit_code == 0, res.output
    assert "1e+06 x the walk is an end of the range searched" in res.output and out.exists()


@pytest.mark.unit
def test_a_filter_conservative_without_any_walk_is_reported_not_calibrated(monkeypatch: pytest.MonkeyPatch) -> None:
    """With no walk in the scenario the given run is at 0; a NEES below the target there cannot be raised."""
    asked = _closed_form(monkeypatch, lambda s: 7.0 - s)
    sc = SC200.with_param_noise(np.zeros(5))
    c = cal.calibrate(sc, budget=6)
    assert asked == [0.0] and not c.consistent and c.best.scale == 0.0
    np.testing.assert_array_equal(c.unit, np.full(5, cal.UNIT_VAR))


def test_the_calibrated_file_replays_its_nees_and_the_nees_falls_with_the_walk(tmp_path: Path) -> None:
    """The arm known to start at rest, 10 trials x 2 s: the decades 1..1e6 bracket the NEES's crossing of 9."""
    rest = tmp_path / "rest.yaml"
    rest.write_text("prior:\n  w_rad_s: [0.0, 0.0]\n")
    out = tmp_path / "cal.yaml"
    args = ["calibrate", str(rest), "--trials", "10", "--duration", "2", "--budget", "8", "--out", str(out), "--json"]
    res = cli(*args)
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert rep["consistent"] and not rep["at_limit"] and rep["calibrated_file"] == str(out)
    lo, hi = rep["nees_band_95"]
    assert lo <= rep["calibrated"]["nees_mean"] <= hi and abs(rep["calibrated"]["nees_mean"] - 9) <= (hi - lo) / 8
    assert out.read_text().startswith("# robustrack calibrate: NEES ")
    design = load_scenario(out)
    np.testing.assert_allclose(design.param_noise_var(), list(rep["calibrated"]["param_noise_var"].values()))
    # The file runs what was calibrated (sampled truths): 'robustrack run' of it gives the reported NEES.
    assert design.simulation.truth == "sampled"
    assert runner.execute(design, None)["run"]["nees_mean"] == rep["calibrated"]["nees_mean"]
    given, best = rep["given"], rep["calibrated"]
    assert best["walk_scale"] > given["walk_scale"] and best["nees_mean"] < given["nees_mean"]
    # A file robustrack did not write is never replaced, and is refused before any run.
    mine = tmp_path / "mine.yaml"
    mine.write_text("mode: filter\n")
    res = cli("calibrate", "--duration", "1", "--budget", "2", "--out", str(mine))
    assert res.exit_code == 2 and "is not a robustrack calibrated scenario" in res.output
    assert mine.read_text() == "mode: filter\n"


def test_an_output_path_that_cannot_be_written_is_refused_before_any_run(tmp_path: Path) -> None:
    """The path is claimed (its partial file locked) before the search: a directory, or a folder the file cannot
    be made in, is exit 2 with no run (a search of 100 trials x 100 s would take minutes)."""
    (tmp_path / "f").write_text("x")
    for out, message in ((tmp_path, "is a directory"), (tmp_path / "f" / "c.yaml", "is a file, not a directory")):
        res = cli("calibrate", "--trials", "100", "--duration", "100", "--out", str(out))
        assert res.exit_code == 2 and message in res.output, res.output


@pytest.mark.parametrize(
    ("args", "message", "code"),
    [
        (["configs/perfect.yaml"], "mode 'perfect' runs no filter", 2),
        (["--backend", "gpu"], "--backend: 'gpu' is not one of auto, numpy, jax", 2),
        (["--trials", "0"], "simulation.trials", 2),
        (["--budget", "1"], "--budget", 2),
        (["--trials", "10", "--duration", "2", "--budget", "2"], "no random walk puts the NEES mean in its band", 1),
    ],
)
def test_calibrate_refuses_bad_input_with_one_line(
    args: list[str], message: str, code: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(ROOT)
    res = cli("calibrate", *args, "--out", str(tmp_path / "c.yaml"))
    assert res.exit_code == code, res.output
    assert message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "c.yaml").exists()
