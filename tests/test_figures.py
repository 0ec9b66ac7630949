"""Figures fit for a paper: every plot path's text in words with units, legends clear of the data, print dpi.

Every figure kind is drawn from small real inputs (short runs, a small gain, a tiny sweep store) and from
study reports of the shape robust.py writes; the checks read the figures' own text and geometry.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.legend import Legend
from matplotlib.path import Path as MplPath
from PIL import Image
from typer.testing import CliRunner

from robustrack.cli.app import app
from robustrack.config.scenario import Scenario, load_scenario
from robustrack.io import store
from robustrack.io.log import read_log, read_pole_cloud
from robustrack.loop.metrics import METRICS
from robustrack.plot import figures as plot
from robustrack.plot import labels
from robustrack.plot import robust as plot_robust
from robustrack.plot import sweep as plot_sweep
from robustrack.sim.runner import execute
from robustrack.studies import sweep

pytestmark = pytest.mark.e2e  # every figure kind of every plot path, from real logs, a gain and a study

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
#: A code name: letters or digits joined by underscores (tracking_error_final_m, both_sensors, sensor_group).
CODE_NAME = re.compile(r"\b[A-Za-z][A-Za-z0-9]*_[A-Za-z0-9_]+\b")
#: A unit in brackets at the end of an axis label.
UNIT = re.compile(r"\[[^\]]+\]$")
SWEEP = """
base: {base}
overrides: {{simulation.duration_s: 1.0}}
trials: 2
seed: 5
axes:
  - {{path: sensors.position.std_m, values: [0.02, 0.08]}}
  - {{name: sensor_group, values: [both, position_only], paths: {{sensors.joint.enabled: [true, false]}}}}
"""


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("inputs")
    sc = Scenario().with_overrides(simulation={"duration_s": 2.0, "trials": 2})
    execute(sc, d / "both_sensors.h5")
    execute(sc.with_overrides(sensors={"position": {"enabled": False}}), d / "joint_only.h5")
    execute(Scenario(mode="perfect").with_overrides(simulation={"duration_s": 2.0}), d / "perfect.h5")
    three = load_scenario(ROOT / "configs" / "three_link.yaml")
    execute(three.with_overrides(simulation={"duration_s": 1.0, "trials": 2}), d / "three_link.h5")
    res = runner.invoke(
        app, ["synth-gain", "--samples", "300", "--check", "paper", "--out", str(d / "paper_gain.yaml")]
    )
    assert res.exit_code == 0, res.output
    (d / "tiny.yaml").write_text(SWEEP.format(base=ROOT / "configs" / "both_sensors.yaml"))
    with ThreadPoolExecutor(1) as ex:
        sweep.run_sweep(sweep.load_sweep(d / "tiny.yaml"), d / "s.zarr", ex)
    return {p.stem: p for p in d.iterdir() if p.suffix in (".h5", ".yaml", ".zarr") and ".poles" not in p.name}


def _convergence_report() -> dict:
    return {
        "metric": "tracking_error_max_after_10s_m",
        "seeds": [0, 1],
        "history": {"evaluations": [10, 20, 30], "best": [0.010, 0.012, 0.0125]},
        "random": {"running_max": list(np.maximum.accumulate(np.linspace(0.008, 0.0115, 30)))},
        "corners": {"metric": 0.0121},
        "nominal": {"metric": 0.009},
    }


def _sensitivity_report(method: str) -> dict:
    names = ["a", "L1_m", "joint_std_rad"]
    keys = ("S1", "S1_conf", "ST", "ST_conf") if method == "sobol" else ("mu_star", "mu_star_conf", "sigma")
    rng = np.random.default_rng(0)
    indices = {
        m: {"failed_points_filled": 0, **{p: {k: float(rng.uniform(0, 0.5)) for k in keys} for p in names}}
        for m in ("tracking_error_final_m", "torque_max_Nm")
    }
    return {"method": method, "parameters": names, "indices": indices, "points": 40, "seeds": [0], "conf_level": 0.95}


def _figures(inputs: dict[str, Path]) -> Iterator[tuple[str, Callable[[], Figure]]]:
    """Every figure kind of every plot path: logs (2- and 3-link), pole cloud, comparison, sweep, studies."""
    logs = [read_log(inputs[n]) for n in ("perfect", "both_sensors", "joint_only", "three_link")]
    for log in logs:
        yield from plot._log_figures(log, log.path.stem, 1 if log.series["q"].shape[1] > 1 else 0)
    poles, report = read_pole_cloud(inputs["paper_gain"].with_name("paper_gain.poles.h5"))
    yield "paper_gain_pole_cloud", lambda: plot.fig_pole_cloud(poles, report, "paper_gain")
    yield "comparison", lambda: plot.fig_comparison(logs[:3])
    ds = store.open_dataset(inputs["s"]).load()
    yield from plot_sweep.jobs_for_store(ds, "s", None, None, None)
    two = ds.assign_coords(noise_scale=("point", np.where(ds["sensor_group"].values == "both", 1.0, 2.0)))
    std = "sensors.position.std_m"
    yield "heatmap", lambda: plot_sweep.fig_heatmap(two, "tracking_error_final_m", std, "noise_scale")
    yield "scatter", lambda: plot_sweep.fig_scatter(ds.assign_attrs(axes=f'["{std}"]'), "nees_mean")
    yield "convergence", lambda: plot_robust.fig_convergence(_convergence_report())
    for method in ("sobol", "morris"):
        yield f"sensitivity_{method}", lambda m=method: plot_robust.fig_sensitivity(_sensitivity_report(m))


@pytest.fixture(scope="module")
def saved(inputs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> list[tuple[str, Figure, Path]]:
    """Every figure after plot.save_figure wrote it as a PNG (the figure object stays readable)."""
    d = tmp_path_factory.mktemp("figures")
    out = []
    for name, make in _figures(inputs):
        fig = make()
        plot.save_figure(fig, d / f"{name}.png", "png")
        FigureCanvasAgg(fig)  # save_figure closed it (pyplot let go of its canvas): a canvas to measure on
        out.append((name, fig, d / f"{name}.png"))
    return out


def _legends(fig: Figure) -> list[Legend]:
    return [a.get_legend() for a in fig.axes if a.get_legend() is not None] + list(fig.legends)


def _texts(fig: Figure) -> Iterator[tuple[str, str]]:
    """(what, text) of every title, axis label and legend entry."""
    if fig._suptitle is not None:
        yield "suptitle", fig._suptitle.get_text()
    for a in fig.axes:
        for where in ("left", "center", "right"):
            yield "title", a.get_title(where)
        yield "xlabel", a.get_xlabel()
        yield "ylabel", a.get_ylabel()
        yield from (("tick", t.get_text()) for t in a.get_xticklabels())  # categories: parameters, groups
    for leg in _legends(fig):
        yield from (("legend", t.get_text()) for t in leg.get_texts())


def _words(text: str) -> str:
    return re.sub(r"\$[^$]*\$", "", text)  # TeX ($x_{ref}$, $L_{1}$) is a symbol, not a code name


def test_every_text_is_words_and_every_axis_label_has_a_unit(saved: list[tuple[str, Figure, Path]]) -> None:
    for name, fig, _ in saved:
        for what, text in _texts(fig):
            assert not CODE_NAME.search(_words(text)), (name, what, text)
            if what in ("xlabel", "ylabel") and text and not (name.startswith("sensitivity") and what == "xlabel"):
                assert UNIT.search(text), (name, what, text)
        assert fig._suptitle is not None or fig.axes[0].get_title(), name  # says what it shows


def _dense(xy: np.ndarray, n: int = 30) -> np.ndarray:
    """Points along a polyline, ``n`` per segment (a legend over a segment without a vertex is caught too)."""
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) < 2:
        return xy
    s = np.linspace(0.0, 1.0, n, endpoint=False)[:, None, None]
    return (xy[:-1] + s * (xy[1:] - xy[:-1])).reshape(-1, 2)


def _covered(leg: Legend, fig: Figure) -> list[str]:
    """Names of the data artists under an axes legend (of its axes and any twin in the same place)."""
    r = fig.canvas.get_renderer()
    box = leg.get_window_extent(r)
    grid = np.stack(np.meshgrid(np.linspace(box.x0, box.x1, 7), np.linspace(box.y0, box.y1, 5)), -1).reshape(-1, 2)
    hits = []
    pos = leg.axes.get_position().bounds
    for a in (b for b in fig.axes if np.allclose(b.get_position().bounds, pos)):
        for line in a.get_lines():
            xy = line.get_transform().transform(np.asarray(line.get_xydata(), dtype=float))  # axhline's too
            pts = xy if line.get_linestyle() == "None" else _dense(xy)
            if box.count_contains(pts[np.isfinite(pts).all(axis=1)]):
                hits.append(f"line {line.get_label()}")
        for c in a.collections:
            for p in c.get_paths():
                if MplPath(c.get_transform().transform(p.vertices)).contains_points(grid).any():
                    hits.append("band")
        for p in a.patches:
            if p.get_data_transform() is a.transData and p.get_window_extent(r).overlaps(box):
                hits.append("bar")
    return hits


def test_no_legend_covers_data(saved: list[tuple[str, Figure, Path]]) -> None:
    for name, fig, _ in saved:
        for leg in (a.get_legend() for a in fig.axes if a.get_legend() is not None):
            assert not _covered(leg, fig), (name, leg.axes.get_title(), _covered(leg, fig))


def test_every_legend_and_axes_lies_inside_the_figure(saved: list[tuple[str, Figure, Path]]) -> None:
    """Nothing is cut off at the figure's edge or drawn over another panel: a legend moved beside its axes made the
    layout narrow them (a figure written with the layout of before the move would have its legend over the next
    panel, or past the right edge)."""
    for name, fig, _ in saved:
        r = fig.canvas.get_renderer()
        page = fig.bbox.padded(1.0)  # a pixel of rounding
        for leg in _legends(fig):
            box = leg.get_window_extent(r)
            assert page.containsx(box.x0) and page.containsx(box.x1), (name, "legend", box, fig.bbox)
            assert page.containsy(box.y0) and page.containsy(box.y1), (name, "legend", box, fig.bbox)
            if leg.axes is None:
                continue  # a figure legend: below every panel by construction
            own = leg.axes.get_position().bounds
            others = [a for a in fig.axes if a.get_visible() and not np.allclose(a.get_position().bounds, own)]
            assert not [a for a in others if a.get_window_extent(r).overlaps(box)], (name, "legend over a panel")
        for a in fig.axes:
            box = a.get_tightbbox(r)
            assert box is None or (page.x0 <= box.x0 and box.x1 <= page.x1 and page.y0 <= box.y0), (name, box)


def test_a_legend_put_beside_its_panel_is_laid_out_before_the_figure_is_written(tmp_path: Path) -> None:
    """A band over the whole left panel leaves its legend no free place inside, even with headroom: clear_legends
    puts it beside the panel, and the figure must be laid out again (the panels narrowed) before it is written,
    else the legend lies over the right panel."""
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(7.0, 3.0), layout="constrained")
    x = np.linspace(0.0, 1.0, 50)
    left.fill_between(x, -10.0, 10.0, label="a band over everything")
    left.set_ylim(0.0, 1.0)
    left.legend()
    right.plot(x, x)
    plot.save_figure(fig, tmp_path / "f.png", "png")
    r = FigureCanvasAgg(fig).get_renderer()
    box = left.get_legend().get_window_extent(r)
    assert box.x0 >= left.get_window_extent(r).x1  # beside its panel
    assert not box.overlaps(right.get_window_extent(r)) and box.x1 <= fig.bbox.x1 + 1.0


def test_the_three_link_path_legend_is_beside_its_panel(saved: list[tuple[str, Figure, Path]]) -> None:
    fig = next(f for n, f, _ in saved if n == "three_link_tracking")
    a = fig.axes[0]
    r = fig.canvas.get_renderer()
    assert a.get_legend().get_window_extent(r).x0 >= a.get_window_extent(r).x1  # outside the axes, to the right


def test_pngs_are_print_resolution_and_paper_sized(saved: list[tuple[str, Figure, Path]]) -> None:
    for name, fig, path in saved:
        with Image.open(path) as im:
            dpi = im.info["dpi"]
            assert min(dpi) == pytest.approx(plot.DPI, abs=0.05), (name, dpi)
            width, height = im.size
        w, h = fig.get_size_inches()
        assert (width, height) == (round(w * plot.DPI), round(h * plot.DPI)), name
        assert 3.5 <= w <= 7.0 and 2.0 <= h <= 9.0, (name, w, h)  # one column to the page's width


def test_plot_cli_dpi_and_formats_give_valid_files(inputs: dict[str, Path], tmp_path: Path) -> None:
    args = ["plot", str(inputs["perfect"]), str(inputs["paper_gain"])]
    res = runner.invoke(app, [*args, "--dpi", "150", "--out", str(tmp_path / "png")])
    assert res.exit_code == 0, res.output
    with Image.open(tmp_path / "png" / "perfect_tracking.png") as im:
        assert im.info["dpi"] == pytest.approx((150, 150), abs=0.05) and im.size == (1050, 750)
    for fmt in ("pdf", "svg"):
        res = runner.invoke(app, [*args, "--format", fmt, "--out", str(tmp_path / fmt)])
        assert res.exit_code == 0, res.output
        for stem in ("perfect_tracking", "paper_gain_pole_cloud"):
            data = (tmp_path / fmt / f"{stem}.{fmt}").read_bytes()
            if fmt == "pdf":
                assert data.startswith(b"%PDF-") and data.rstrip().endswith(b"%%EOF")
            else:
                assert ET.fromstring(data).tag == "{http://www.w3.org/2000/svg}svg"
    res = runner.invoke(app, [*args, "--dpi", "10", "--out", str(tmp_path / "bad")])
    assert res.exit_code == 2 and "--dpi" in res.output


def test_labels_in_words_with_units() -> None:
    assert labels.metric("tracking_error_final_m") == "final tracking error [m]"
    assert labels.metric("torque_max_Nm") == "largest joint torque [N m]"
    assert labels.metric("param_error_final_L1") == "final estimation error of $L_{1}$ [m]"
    assert labels.metric("param_std_final_a") == "final std of $a$ [kg m$^{2}$]"
    assert labels.metric("nees_mean", "1") == "mean NEES [-]"
    assert labels.case("both_sensors") == "both sensors" and labels.value("position_only") == "position sensor only"
    assert labels.axis("sensors.position.rate_hz", "sensors.position.rate_hz") == "position sensor rate [Hz]"
    assert labels.axis("offset_pct") == "prior offset of every parameter [%]"
    assert labels.axis("x", "prior.L1.offset_pct") == "prior $L_{1}$ offset [%]"
    assert labels.tex_unit("m/s^2") == "m/s$^{2}$" and labels.tex_unit("1") == "-"
    for name in METRICS:  # a new metric needs its words here
        assert name in labels.METRIC_TEXT and labels.metric_unit(name) == METRICS[name][0]
    arms = (Scenario(), load_scenario(ROOT / "configs" / "three_link.yaml"))
    for name in {n for sc in arms for n in sc.uncertain_units()}:  # every name an uncertainty section may give
        assert not CODE_NAME.search(_words(labels.uncertain(name))), name


def test_a_studys_store_redraws_its_figure_in_every_format(tmp_path: Path) -> None:
    """worst-case and sensitivity write their figures at 300 dpi; `plot STORE` redraws them from the store alone
    (the convergence history and the indices equal the study's JSON report), also as PDF and SVG."""
    study = str(ROOT / "configs" / "robustness" / "both_sensors.yaml")
    common = ["--metric", "torque_max_Nm", "--seeds", "1", "--duration", "1", "--json"]
    wc = runner.invoke(
        app, ["worst-case", study, *common, "--budget", "20", "--no-certificate", "--out", str(tmp_path / "wc")]
    )
    assert wc.exit_code == 0, wc.output
    sens = runner.invoke(app, ["sensitivity", study, *common, "--n", "2", "--out", str(tmp_path / "sens")])
    assert sens.exit_code == 0, sens.output
    for written in (tmp_path / "wc" / "convergence.png", tmp_path / "sens" / "sensitivity.png"):
        with Image.open(written) as im:
            assert min(im.info["dpi"]) == pytest.approx(plot.DPI, abs=0.05), written
    import json

    import xarray as xr

    kind, report = plot_robust.report_from_store(xr.open_zarr(tmp_path / "wc" / "worst_case.zarr"))
    original = json.loads(wc.output[wc.output.index("{") :])
    assert kind == "convergence" and report["history"]["best"] == original["history"]["best"]
    assert report["random"]["running_max"] == original["random"]["running_max"]
    kind, report = plot_robust.report_from_store(xr.open_zarr(tmp_path / "sens" / "sensitivity.zarr"))
    original = json.loads(sens.output[sens.output.index("{") :])
    assert kind == "sensitivity" and report["indices"] == original["indices"]
    for fmt in ("png", "pdf", "svg"):
        out = tmp_path / fmt
        res = runner.invoke(
            app,
            [
                "plot",
                str(tmp_path / "wc" / "worst_case.zarr"),
                str(tmp_path / "sens" / "sensitivity.zarr"),
                "--format",
                fmt,
                "--out",
                str(out),
            ],
        )
        assert res.exit_code == 0, res.output
        assert {p.name for p in out.iterdir()} == {f"convergence.{fmt}", f"sensitivity.{fmt}"}
