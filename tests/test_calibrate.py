"""robustrack calibrate: the search against a closed-form NEES curve, and a calibrated file that 'robustrack run'
replays to the NEES the search found."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from robustrack.cli.app import app
from robustrack.config.scenario import Scenario, load_scenario
from robustrack.sim import runner
from robustrack.studies import calibrate as cal

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]
cli = CliRunner()
BAND = (8.4, 9.6)


def _closed_form(monkeypatch: pytest.MonkeyPatch, nees: object) -> list[float]:
    """Replace the closed loop by ``nees(scale)``; returns the scales the search asked for."""
    asked: list[float] = []

    def evaluate(sc: Scenario, scale: float, backend: str = "numpy") -> tuple[cal.Point, tuple[float, float]]:
        asked.append(scale)
        return cal.Point(scale, nees(scale), 0.0, 1e-3, 0), BAND  # type: ignore[operator]

    monkeypatch.setattr(cal, "evaluate", evaluate)
    return asked


@pytest.mark.unit
@pytest.mark.parametrize("s0", [3e-3, 0.5, 421.7, 2e5])
def test_the_search_finds_the_walk_of_a_closed_form_nees(monkeypatch: pytest.MonkeyPatch, s0: float) -> None:
    """NEES(s) = 9 (s0 / s)^0.1 falls through 9 at s0: the bracket by decades, then the bisection in log scale, end
    within an eighth of the band's width of 9, so s within a factor (1 + 0.15 / 0.9)^10 of s0."""
    asked = _closed_form(monkeypatch, lambda s: 9.0 * (s0 / s) ** 0.1 if s > 0 else math.inf)
    c = cal.calibrate(Scenario(), budget=30)
    assert c.consistent and abs(c.best.nees - 9.0) <= (BAND[1] - BAND[0]) / 8
    assert abs(math.log10(c.best.scale / s0)) <= 10 * math.log10(1 + 0.15 / 9.0) + 1e-12
    assert asked[0] == 1.0 and len(asked) <= 30 and c.given.scale == 1.0


@pytest.mark.unit
def test_a_filter_conservative_without_any_walk_is_reported_not_calibrated(monkeypatch: pytest.MonkeyPatch) -> None:
    """With no walk in the scenario the given run is at 0; a NEES below the target there cannot be raised."""
    asked = _closed_form(monkeypatch, lambda s: 7.0 - s)
    sc = Scenario().with_param_noise(np.zeros(5))
    c = cal.calibrate(sc, budget=6)
    assert asked == [0.0] and not c.consistent and c.best.scale == 0.0
    np.testing.assert_array_equal(c.unit, np.full(5, cal.UNIT_VAR))


def test_the_calibrated_file_replays_its_nees_and_the_nees_falls_with_the_walk(tmp_path: Path) -> None:
    out = tmp_path / "cal.yaml"
    args = ["calibrate", "--trials", "20", "--duration", "2", "--budget", "10", "--out", str(out), "--json"]
    res = cli.invoke(app, args)
    assert res.exit_code == 0, res.output
    rep = json.loads(res.output)
    assert rep["consistent"] and rep["calibrated_file"] == str(out)
    lo, hi = rep["nees_band_95"]
    assert lo <= rep["calibrated"]["nees_mean"] <= hi < rep["given"]["nees_mean"]
    assert out.read_text().startswith("# robustrack calibrate: NEES ")
    design = load_scenario(out)
    np.testing.assert_allclose(design.param_noise_var(), list(rep["calibrated"]["param_noise_var"].values()))
    # Its truth setting is the input's (fixed); with the truths the search drew, the same NEES.
    assert design.simulation.truth == "fixed"
    again = runner.execute(cal.sampled(design), None)
    assert again["run"]["nees_mean"] == rep["calibrated"]["nees_mean"]
    # Every run of the search: a larger walk, a lower NEES (the property the bisection relies on).
    given, best = rep["given"], rep["calibrated"]
    assert best["walk_scale"] > given["walk_scale"] and best["nees_mean"] < given["nees_mean"]
    # A second calibration at the same --out replaces it; a file robustrack did not write, never.
    mine = tmp_path / "mine.yaml"
    mine.write_text("mode: filter\n")
    res = cli.invoke(app, ["calibrate", "--duration", "1", "--budget", "2", "--out", str(mine)])
    assert res.exit_code == 2 and "is not a robustrack calibrated scenario" in res.output
    assert mine.read_text() == "mode: filter\n"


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
    res = cli.invoke(app, ["calibrate", *args, "--out", str(tmp_path / "c.yaml")])
    assert res.exit_code == code, res.output
    assert message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "c.yaml").exists()
