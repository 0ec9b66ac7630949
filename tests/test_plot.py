"""Figures are made from logs alone, plot what the log holds, and refuse bad files."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from robustrack.cli.app import app
from robustrack.config.scenario import Scenario
from robustrack.io.log import read_log
from robustrack.plot import figures as plot
from robustrack.sim.runner import execute

pytestmark = pytest.mark.e2e  # the plot command on real logs and a gain: every figure file

runner = CliRunner()


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("logs")
    sc = Scenario().with_overrides(simulation={"duration_s": 3.0, "trials": 3})
    execute(sc, d / "both.h5")
    execute(sc.with_overrides(sensors={"position": {"enabled": False}}), d / "joint.h5")
    execute(Scenario(mode="perfect").with_overrides(simulation={"duration_s": 3.0}), d / "perfect.h5")
    res = runner.invoke(app, ["synth-gain", "--samples", "500", "--check", "paper", "--out", str(d / "gain.yaml")])
    assert res.exit_code == 0, res.output
    return {"both": d / "both.h5", "joint": d / "joint.h5", "perfect": d / "perfect.h5", "gain": d / "gain.yaml"}


def test_every_figure_kind_is_written(logs: dict[str, Path], tmp_path: Path) -> None:
    # At 100 dpi: which files are written does not depend on it (test_figures.py checks 300 dpi and --dpi).
    res = runner.invoke(app, ["plot", *map(str, logs.values()), "--dpi", "100", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    names = {p.name for p in tmp_path.iterdir()}
    for stem in ("both", "joint"):
        for kind in ("tracking", "position_errors", "joint_estimation_errors", "parameters", "nees", "spread"):
            assert f"{stem}_{kind}.png" in names
    assert {"perfect_tracking.png", "gain_pole_cloud.png", "comparison.png"} <= names
    assert all((tmp_path / n).stat().st_size > 10_000 for n in names)


@pytest.mark.parametrize("fmt", ["pdf", "svg"])
def test_vector_formats(logs: dict[str, Path], tmp_path: Path, fmt: str) -> None:
    res = runner.invoke(app, ["plot", str(logs["perfect"]), "--format", fmt, "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert (tmp_path / f"perfect_tracking.{fmt}").stat().st_size > 5_000


def test_plotted_lines_equal_the_logged_data(logs: dict[str, Path]) -> None:
    log = read_log(logs["both"])
    s = log.series
    fig = plot.fig_position_errors(log, trial=2)
    ax = fig.axes
    np.testing.assert_array_equal(ax[0].lines[0].get_ydata(), s["z_ref"][:, 0] - s["z"][:, 2, 0])
    np.testing.assert_array_equal(ax[1].lines[1].get_ydata(), s["z_hat"][:, 2, 1] - s["z"][:, 2, 1])
    np.testing.assert_array_equal(ax[0].lines[0].get_xdata(), log.time)
    fig = plot.fig_joint_estimation(log, trial=1)
    err_q2 = s["x_hat"][:, 1, 1] - s["q"][:, 1, 1]
    np.testing.assert_array_equal(fig.axes[1].lines[0].get_ydata(), err_q2)
    np.testing.assert_array_equal(fig.axes[1].lines[1].get_ydata(), 3 * np.sqrt(s["P_diag"][:, 1, 1]))
    fig = plot.fig_parameters(log, trial=0)
    np.testing.assert_array_equal(fig.axes[3].lines[0].get_ydata(), s["x_hat"][:, 0, 7] - log.true_params[0, 3])
    fig = plot.fig_tracking(log, trial=0)
    assert fig.axes[1].lines[0].get_color() == plot.BLUE and fig.axes[1].lines[1].get_color() == plot.RED
    np.testing.assert_array_equal(fig.axes[2].lines[1].get_ydata(), s["u"][:, 0, 1])
    fig = plot.fig_nees(log)
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), np.nanmean(s["nees"], axis=1))


def test_pole_cloud_plots_the_stored_poles(logs: dict[str, Path]) -> None:
    from robustrack.io.log import read_pole_cloud

    poles, report = read_pole_cloud(logs["gain"].with_name("gain.poles.h5"))
    fig = plot.fig_pole_cloud(poles, report)
    np.testing.assert_array_equal(fig.axes[0].lines[0].get_xdata(), poles.ravel().real)


def test_bad_inputs(tmp_path: Path, logs: dict[str, Path]) -> None:
    (tmp_path / "x.h5").write_text("not hdf5")
    with h5py.File(tmp_path / "foreign.h5", "w") as f:
        f["data"] = np.zeros(3)
    with h5py.File(tmp_path / "old.h5", "w") as f:
        f.attrs["robustrack_schema"] = 0
        f.attrs["complete"] = True
    with h5py.File(tmp_path / "unfinished.h5", "w") as f:
        f.attrs["robustrack_schema"] = 1
        f.attrs["complete"] = False
    cases = {
        "missing.h5": "no such file",
        "x.h5": "not an HDF5 file",
        "foreign.h5": "not a robustrack log",
        "old.h5": "schema version 0",
        "unfinished.h5": "unfinished",
    }
    for name, msg in cases.items():
        res = runner.invoke(app, ["plot", str(tmp_path / name), "--out", str(tmp_path / "out")])
        assert res.exit_code == 2, (name, res.output)
        assert name in res.output and msg in res.output, res.output
    res = runner.invoke(app, ["plot", str(logs["both"]), "--trial", "7", "--out", str(tmp_path / "out")])
    assert res.exit_code == 2 and "out of range" in res.output
