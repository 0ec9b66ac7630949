"""The paper's figures from HDF5 logs and pole-cloud files (never re-simulates).

Every ``fig_*`` function takes what was read from files and returns a
matplotlib Figure, so tests can compare the plotted line data with the log;
:func:`plot_files` writes them. Colours follow the paper: first joint or
parameter blue, second red (a third, d, green). Sizes suit a two-column paper:
single panels 3.5 in wide (one column), 2x2 grids 7 in (the page), 8 pt text;
raster files at :data:`DPI` (300) dots per inch. Every text is in words with
units (:mod:`robustrack.plot.labels`), and :func:`save_figure` moves any legend
that would cover data (:func:`robustrack.plot.legends.clear_legends`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from robustrack import __version__
from robustrack.core import interrupt
from robustrack.io.log import LogError, RunLog, read_log, read_pole_cloud
from robustrack.io.outpath import DiskFullError, OutputError, check, claim, looks_like, printable, write_failure
from robustrack.loop import records
from robustrack.loop.metrics import nees_band, param_unit, true_states
from robustrack.model.arm import POSITION
from robustrack.plot import labels
from robustrack.plot.legends import below, clear_legends
from robustrack.plot.style import BLUE, COLOURS, DPI, GREEN, GREY, RED, STYLE, panel_grid, plt

__all__ = [
    "fig_comparison",
    "fig_joint_estimation",
    "fig_nees",
    "fig_parameters",
    "fig_pole_cloud",
    "fig_position_errors",
    "fig_spread",
    "fig_tracking",
    "plot_files",
]


def _truth(log: RunLog) -> np.ndarray:
    """The true estimated states (R, T, n_state) of the log's layout."""
    return true_states(log.series["q"], log.series["w"], log.true_params, log.layout)


def _param_columns(log: RunLog, name: str) -> np.ndarray:
    """Series ``name`` (R, T, n_state) as one column per model parameter (R, T, n_model), NaN if not estimated."""
    lay, arr = log.layout, log.series[name]
    out = np.full((*arr.shape[:-1], lay.n_model), np.nan)
    for j, p in enumerate(lay.model_params):
        if lay.estimated(p):
            out[..., j] = arr[..., lay.index(p)]
    return out


_tex = labels.param


def fig_tracking(log: RunLog, trial: int = 0) -> Figure:
    """Fig. 3: (a) desired, tracked (and estimated) path; (b) joint angles; (c) torques; (d) tracking error."""
    s, t = log.series, log.time
    with plt.rc_context(STYLE):
        fig, ax = panel_grid(2, 2, 5.0)
        a = ax[0, 0]
        a.plot(s["z_ref"][:, 0], s["z_ref"][:, 1], color=GREY, ls="--", label="desired")
        a.plot(s["z"][:, trial, 0], s["z"][:, trial, 1], color=BLUE, label="tracked")
        if "z_hat" in s:
            a.plot(s["z_hat"][:, trial, 0], s["z_hat"][:, trial, 1], color=RED, lw=0.6, alpha=0.8, label="estimated")
        a.set(
            xlabel=records.label("z", "x"),
            ylabel=records.label("z", "y"),
            title="(a) end-effector path",
            aspect="equal",
        )
        # Beside the axes, where the equal-aspect panel leaves room: a path fills its panel, and the inside of
        # the paper's circle is the figure's centre, not empty space.
        a.legend(loc="upper left", bbox_to_anchor=(1.03, 1.0), borderaxespad=0.0)
        b, c = ax[0, 1], ax[1, 0]
        for i in range(s["q"].shape[-1]):
            b.plot(t, s["q"][:, trial, i], color=COLOURS[i % len(COLOURS)], label=f"$q_{i + 1}$")
            c.plot(t, s["u"][:, trial, i], color=COLOURS[i % len(COLOURS)], label=f"$u_{i + 1}$")
        b.set(xlabel="time [s]", ylabel=records.label("q", "angle"), title="(b) joint angles")
        b.legend(loc="upper right")
        c.set(xlabel="time [s]", ylabel=records.label("u", "torque"), title="(c) joint torques")
        c.legend(loc="upper right")
        d = ax[1, 1]
        err = s["z_ref"] - s["z"][:, trial]
        d.plot(t, err[:, 0], color=BLUE, label="$x_{ref} - x$")
        d.plot(t, err[:, 1], color=RED, label="$y_{ref} - y$")
        d.set(xlabel="time [s]", ylabel=records.label("z", "error"), title="(d) tracking error")
        if err.shape[-1] == 3:  # the pose task's orientation, on its own axis [rad]
            d2 = d.twinx()
            d2.plot(t, err[:, 2], color=GREEN, lw=0.8, label="$\\theta_{ref} - \\theta$ (right axis)")
            d2.set_ylabel("orientation error [rad]")
            d2.grid(False)
            h1, l1 = d.get_legend_handles_labels()
            h2, l2 = d2.get_legend_handles_labels()
            d2.legend(h1 + h2, l1 + l2, loc="upper right")  # one legend, on top of both axes' lines
        else:
            d.legend(loc="upper right")
        fig.suptitle(f"{labels.case(log.path.stem)}: trajectory tracking (trial {trial})")
    return fig


def fig_position_errors(log: RunLog, trial: int = 0) -> Figure:
    """Figs. 4, 7, 10: (a) position tracking error z_ref - z, (b) position estimation error z^ - z."""
    s, t = log.series, log.time
    with plt.rc_context(STYLE):
        fig, ax = panel_grid(2, 1, 4.2)
        # The position (x, y) [m]; a pose's orientation is in the tracking figure.
        track = s["z_ref"][..., POSITION] - s["z"][:, trial, POSITION]
        est = s["z_hat"][:, trial, POSITION] - s["z"][:, trial, POSITION]
        for a, e, title in (
            (ax[0, 0], track, "(a) position tracking error $z_{ref} - z$"),
            (ax[1, 0], est, "(b) position estimation error $\\hat z - z$"),
        ):
            a.plot(t, e[:, 0], color=BLUE, label="x")
            a.plot(t, e[:, 1], color=RED, label="y")
            a.set(xlabel="time [s]", ylabel=records.label("z", "error"), title=title)
            a.legend(loc="upper right")
        fig.suptitle(f"{labels.case(log.path.stem)}: position errors (trial {trial})")
    return fig


def _err_band(a: plt.Axes, t: np.ndarray, err: np.ndarray, sd: np.ndarray, colour: str, label: str) -> None:
    """Error line (labelled) and its +-3 sigma bounds (dashed, same colour, unlabelled)."""
    a.plot(t, err, color=colour, label=label)
    a.plot(t, 3 * sd, color=colour, ls="--", lw=0.7)
    a.plot(t, -3 * sd, color=colour, ls="--", lw=0.7)


def fig_joint_estimation(log: RunLog, trial: int = 0) -> Figure:
    """Figs. 5, 8, 11: joint angle and rate estimation errors with their +-3 sigma bounds."""
    s, t = log.series, log.time
    lay = log.layout
    err = s["x_hat"][:, trial] - _truth(log)[:, trial]
    sd = np.sqrt(s["P_diag"][:, trial])
    n = lay.n_joints
    with plt.rc_context(STYLE):
        fig, ax = panel_grid(2, n, 4.6)
        symbols = [f"$q_{i}$" for i in range(1, n + 1)] + [f"$\\omega_{i}$" for i in range(1, n + 1)]
        units = [records.unit("q")] * n + [records.unit("w")] * n
        for i in range(lay.n_joint_state):
            a = ax[i // n, i % n]
            _err_band(a, t, err[:, i], sd[:, i], COLOURS[i % n % len(COLOURS)], symbols[i])
            a.set(xlabel="time [s]", ylabel=f"error [{units[i]}]", title=f"{symbols[i]} estimation error")
            a.legend(loc="upper right")
            a.set_ylim(-6 * np.nanmedian(sd[:, i]) - 1e-12, 6 * np.nanmedian(sd[:, i]) + 1e-12)
        fig.suptitle(f"{labels.case(log.path.stem)}: joint estimation errors (trial {trial}, $\\pm 3\\sigma$ dashed)")
    return fig


def fig_parameters(log: RunLog, trial: int = 0) -> Figure:
    """Figs. 6, 9, 12: estimates against truth, their stds, errors of a, b, d and of L1, L2 with 3 sigma."""
    t, lay = log.time, log.layout
    est = _param_columns(log, "x_hat")[:, trial]
    sd = np.sqrt(_param_columns(log, "P_diag")[:, trial])
    truth = log.true_params[trial]
    err = est - truth
    dyn = range(lay.model_dynamics.start, lay.model_dynamics.stop)
    lengths = range(lay.model_lengths.start, lay.model_lengths.stop)

    def colour(j: int) -> str:
        return COLOURS[(j - dyn.start if j in dyn else j - lengths.start) % len(COLOURS)]

    with plt.rc_context(STYLE):
        fig, ax = panel_grid(2, 2, 5.0)
        a = ax[0, 0]
        for j, name in enumerate(lay.model_params):
            ls = "-" if j in dyn else "-."
            a.plot(t, est[:, j], color=colour(j), ls=ls, label=_tex(name))
            a.axhline(truth[j], color=colour(j), ls=":", lw=0.7)
        a.set(xlabel="time [s]", ylabel="estimate [kg m$^2$ or m]", title="(a) estimates (dotted: true)")
        a.legend(loc="center right", ncol=2)
        b = ax[0, 1]
        for j, name in enumerate(lay.model_params):
            b.semilogy(t, sd[:, j], color=colour(j), ls="-" if j in dyn else "-.", label=_tex(name))
        b.set(xlabel="time [s]", ylabel="std [kg m$^2$ or m]", title="(b) standard deviations")
        b.legend(loc="upper right", ncol=2)
        c = ax[1, 0]
        for j in dyn:
            _err_band(c, t, err[:, j], sd[:, j], colour(j), _tex(lay.model_params[j]))
        names = lay.model_params
        c.set(
            xlabel="time [s]",
            ylabel="error [kg m$^2$]",
            title=f"(c) errors of {', '.join(_tex(names[j]) for j in dyn)} ($\\pm 3\\sigma$ dashed)",
        )
        c.legend(loc="upper right", ncol=2, fontsize=6)
        d = ax[1, 1]
        for j in lengths:
            _err_band(d, t, err[:, j], sd[:, j], colour(j), _tex(lay.model_params[j]))
        d.set(
            xlabel="time [s]",
            ylabel="error [m]",
            title=f"(d) errors of {', '.join(_tex(names[j]) for j in lengths)} ($\\pm 3\\sigma$ dashed)",
        )
        d.legend(loc="upper right", ncol=2, fontsize=6)
        for axis in (c, d):
            cols = list(dyn if axis is c else lengths)
            lim = 4 * np.nanmax(sd[len(t) // 10 :, cols])
            lim = max(lim, 1.2 * np.nanmax(np.abs(err[len(t) // 10 :, cols])))
            if np.isfinite(lim):  # NaN: none of the group is estimated
                axis.set_ylim(-lim, lim)
        fig.suptitle(f"{labels.case(log.path.stem)}: parameter estimates (trial {trial})")
    return fig


def _spread(a: plt.Axes, t: np.ndarray, values: np.ndarray, colour: str, label: str) -> None:
    lo, med, hi = np.nanpercentile(values, [5, 50, 95], axis=1)
    a.fill_between(t, lo, hi, color=colour, alpha=0.25, lw=0, label=f"{label} 5-95 %")
    a.plot(t, med, color=colour, label=f"{label} median")


def fig_spread(log: RunLog) -> Figure:
    """Multi-trial spread: median and 5-95 % band of the position errors and the parameter errors."""
    s, t = log.series, log.time
    T = s["z"].shape[1]
    lay = log.layout
    err = s["x_hat"] - _truth(log)
    dyn = [p for p in lay.dynamics_params if lay.estimated(p)]
    lengths = [p for p in lay.length_params if lay.estimated(p)]
    with plt.rc_context(STYLE):
        fig, ax = panel_grid(2, 2, 5.0)
        a = ax[0, 0]
        pos = POSITION
        _spread(a, t, np.linalg.norm(s["z_ref"][:, None, pos] - s["z"][..., pos], axis=-1), BLUE, "$|z_{ref} - z|$")
        _spread(a, t, np.linalg.norm(s["z_hat"][..., pos] - s["z"][..., pos], axis=-1), RED, "$|\\hat z - z|$")
        a.set_yscale("log")
        a.set(
            xlabel="time [s]", ylabel=records.label("z", "error"), title="(a) position tracking and estimation errors"
        )
        a.legend(loc="upper right", ncol=2, fontsize=6)
        b = ax[0, 1]
        for j, p in enumerate(dyn):
            _spread(b, t, np.abs(err[..., lay.index(p)]), COLOURS[j % len(COLOURS)], _tex(p))
        b.set_yscale("log")
        b.set(xlabel="time [s]", ylabel="|error| [kg m$^2$]", title=f"(b) errors of {', '.join(map(_tex, dyn))}")
        b.legend(loc="lower left", ncol=2 if len(dyn) <= 3 else 3, fontsize=6)  # a 3-link arm: 5 parameters
        c = ax[1, 0]
        for j, p in enumerate(lengths):
            _spread(c, t, np.abs(err[..., lay.index(p)]), COLOURS[j % len(COLOURS)], _tex(p))
        c.set_yscale("log")
        c.set(xlabel="time [s]", ylabel="|error| [m]", title=f"(c) errors of {', '.join(map(_tex, lengths))}")
        c.legend(loc="lower left", ncol=2, fontsize=6)
        d = ax[1, 1]
        for i in range(lay.n_joints):
            _spread(d, t, np.abs(err[..., i]), COLOURS[i % len(COLOURS)], f"$q_{{{i + 1}}}$")
        d.set_yscale("log")
        d.set(xlabel="time [s]", ylabel=records.label("q", "|error|"), title="(d) joint angle errors")
        d.legend(loc="lower left", ncol=2, fontsize=6)
        fig.suptitle(f"{labels.case(log.path.stem)}: spread over {T} trials")
    return fig


def fig_nees(log: RunLog) -> Figure:
    """Trial-averaged NEES of the estimate (the paper: 9 states) against its 95 % chi-square band."""
    nees = log.series["nees"]
    T, n = nees.shape[1], log.layout.n_state
    lo, hi = nees_band(n, T)
    with plt.rc_context(STYLE):
        fig, ax = panel_grid(1, 1, 2.6)
        a = ax[0, 0]
        a.plot(log.time, np.nanmean(nees, axis=1), color=BLUE, label=f"mean NEES over {T} trial(s)")
        a.axhline(n, color=GREY, ls=":", label=f"expected ({n})")
        a.axhspan(lo, hi, color=GREY, alpha=0.2, label=f"95 % band [{lo:.2f}, {hi:.2f}]")
        a.set_yscale("log")
        a.set(
            xlabel="time [s]",
            ylabel=records.label("nees", "NEES"),
            title=f"{labels.case(log.path.stem)}: filter consistency",
        )
        a.legend(loc="upper right")
    return fig


def fig_pole_cloud(poles: np.ndarray, report: dict, name: str = "gain") -> Figure:
    """Fig. 2: the Monte Carlo poles of A + B_i K, the nominal poles, the slowest pole and the damping limit.

    Left: every pole; right: a zoom on the slow poles near the imaginary axis.
    """
    stats = report["poles"]
    nominal = np.asarray([complex(r, i) for r, i in stats["nominal"]])
    flat = poles.ravel()
    zeta = min(stats["min_damping"], 1.0)
    th = np.arccos(zeta)
    with plt.rc_context(STYLE):
        fig, ax = panel_grid(1, 2, 3.0)
        slow_lim = 2.5 * abs(stats["slowest"]) + 0.05
        for k, a in enumerate(ax[0]):
            r = np.abs(flat).max() * 1.05 if k == 0 else slow_lim
            a.plot(flat.real, flat.imag, ".", color=BLUE, ms=1.5, alpha=0.3, label=f"{poles.shape[0]} samples")
            a.plot(nominal.real, nominal.imag, "x", color=RED, ms=6, mew=1.5, label="nominal ($\\tilde I = I$)")
            a.axvline(stats["slowest"], color=GREY, ls="--", lw=0.8, label=f"slowest {stats['slowest']:.3g}")
            for sign in (1, -1):
                a.plot(
                    [0, -r * np.cos(th)],
                    [0, sign * r * np.sin(th)],
                    color=GREEN,
                    ls=":",
                    lw=1.0,
                    label=f"min damping {zeta:.3f}" if sign == 1 else None,
                )
            inside = flat[np.abs(flat) <= r]
            span = max(np.abs(inside.imag).max() if inside.size else 0.0, 0.1 * r) * 1.4
            a.set(xlim=(-r, 0.05 * r), ylim=(-span, span), xlabel="real part [1/s]", ylabel="imaginary part [1/s]")
        ax[0, 0].set_title(f"{labels.case(name)}: all poles of $A + B_i K$")
        ax[0, 1].set_title("zoom on the slow poles")
        ax[0, 0].legend(loc="upper left")
    return fig


def _rolling_rms(y: np.ndarray, n: int) -> np.ndarray:
    """RMS over a centred window of n records (edges use the records available)."""
    n = max(1, n)
    c = np.concatenate([[0.0], np.cumsum(y * y)])
    i = np.arange(y.shape[0])
    lo, hi = np.maximum(i - n // 2, 0), np.minimum(i + n // 2 + 1, y.shape[0])
    return np.sqrt((c[hi] - c[lo]) / (hi - lo))


def fig_comparison(logs: Sequence[RunLog]) -> Figure:
    """Several logs on shared axes: position tracking error and each parameter error (trial 0 of each)."""
    styles = ["-", "--", "-.", ":"]
    with plt.rc_context(STYLE):
        names = logs[0].layout.model_params
        rows = -(-(1 + len(names)) // 2)
        fig, ax = plt.subplots(rows, 2, figsize=(7.0, 2.13 * rows), layout="constrained", sharex=True, squeeze=False)
        panels = [("position tracking error $|z_{ref} - z|$", None, records.unit("z"))] + [
            (f"{_tex(n)} error, 1 s RMS", j, param_unit(n)) for j, n in enumerate(names)
        ]
        for a in ax.ravel()[len(panels) :]:
            a.set_visible(False)
        for (title, col, unit), a in zip(panels, ax.ravel(), strict=False):
            for k, log in enumerate(logs):
                s = log.series
                if col is None:
                    y = np.linalg.norm(s["z_ref"][..., POSITION] - s["z"][:, 0, POSITION], axis=-1)
                else:
                    name = names[col]
                    if "x_hat" not in s or name not in log.layout.model_params:
                        continue
                    j = log.layout.model_params.index(name)  # logs of different arms: matched by name
                    window = max(1, round(1.0 / max(log.time[1] - log.time[0], 1e-9)))  # 1 s
                    est = _param_columns(log, "x_hat")[:, 0, j]
                    y = _rolling_rms(est - log.true_params[0, j], window)
                a.semilogy(
                    log.time,
                    np.maximum(y, 1e-12),
                    ls=styles[k % 4],
                    color=COLOURS[k % 3] if k < 3 else GREY,
                    label=labels.case(log.path.stem),
                )
            a.set_title(title)
            a.set_ylabel(labels.with_unit("|error|", unit))
        for a in ax.ravel()[len(panels) - 2 :]:  # the lowest visible panel of each column
            a.set_xlabel("time [s]")
            a.xaxis.set_tick_params(labelbottom=True)
        handles, names_ = ax[0, 0].get_legend_handles_labels()
        below(fig, handles, names_)  # clear of every panel
        fig.suptitle("sensor sets compared (trial 0)")
    return fig


#: Marks a figure file as robustrack's (PNG text chunk, PDF and SVG creator), so a re-plot may replace it.
MARKER = f"robustrack {__version__}"
_is_figure = looks_like(b"robustrack", limit=1 << 26)


def save_figure(fig: Figure, path: Path, fmt: str, dpi: int = DPI) -> None:
    """Write ``fig`` to ``path`` via a locked partial file (never replaces a file robustrack did not write).

    Legends that would cover data are moved first (:func:`~robustrack.plot.legends.clear_legends`); a PNG has
    ``dpi`` dots per inch (written in its pHYs chunk), PDF and SVG are vector files.
    """
    key = "Software" if fmt == "png" else "Creator"
    with claim(path, _is_figure, "figure") as c, interrupt.on_hard_exit(c.discard):
        try:
            if clear_legends(fig):  # its layout is final: savefig would lay the figure out a second time
                fig.set_layout_engine(None)  # keeps every position the layout set
            fig.savefig(c.partial, format=fmt, dpi=dpi, metadata={key: MARKER})
        except OSError as exc:
            reason = write_failure(exc)
            if reason is None:
                raise
            raise DiskFullError(path, reason) from None
        finally:
            plt.close(fig)
        c.commit()


def _study_figure(path: Path) -> list[tuple[str, Callable[[], Figure]]]:
    """A worst-case, sensitivity or identify store's figure, redrawn from the store (named as the study names it)."""
    import xarray as xr

    from robustrack.plot import robust as plot_robust

    try:
        ds = xr.open_zarr(path).load()
        if ds.attrs.get("robustrack_study") == "identify":
            from robustrack.plot.identify import fig_information

            return [(path.name.removesuffix(".zarr") + "_information", lambda: fig_information(ds))]
        kind, report = plot_robust.report_from_store(ds)
    except Exception as exc:  # a damaged store: any reader error
        raise LogError(f"{path}: damaged or unreadable study store ({type(exc).__name__}: {exc})") from None
    draw = plot_robust.fig_convergence if kind == "convergence" else plot_robust.fig_sensitivity
    stem = path.name.removesuffix(".zarr")
    name = kind if stem in ("worst_case", "sensitivity") else f"{stem}_{kind}"
    return [(name, lambda: draw(report))]


def _store_figures(path: Path, options: dict[str, str | None]) -> list[tuple[str, Callable[[], Figure]]]:
    from robustrack.io import store
    from robustrack.plot import sweep as plot_sweep

    if store.is_study(path):
        return _study_figure(path)
    if not store.is_store(path):
        raise LogError(f"{path}: a directory, and not a robustrack sweep store")
    try:
        ds = store.open_dataset(path).load()
    except Exception as exc:  # a damaged store: any reader error
        raise LogError(f"{path}: damaged or unreadable sweep store ({type(exc).__name__}: {exc})") from None
    import json

    from robustrack.config.scenario import did_you_mean

    for key in ("metric", "x", "hue"):
        name = options.get(key)
        if name is not None and name not in ds:
            known = sorted(map(str, ds.data_vars)) if key == "metric" else json.loads(ds.attrs.get("axes", "[]"))
            raise LogError(f"{path}: --{key} {name!r} is not in the store" + did_you_mean(name, known))
    return plot_sweep.jobs_for_store(
        ds, plot_sweep.store_stem(path), options.get("metric"), options.get("x"), options.get("hue")
    )


#: What plot takes, for the message on any other input.
INPUTS = "plot takes the HDF5 logs of robustrack run, the gain files (or .poles.h5) of synth-gain and sweep stores"


def _check_gain_input(path: Path) -> None:
    """A YAML input must be a gain file: LogError saying what a scenario or sweep file is and what to run first."""
    from robustrack.config.scenario import ScenarioError, file_kind, parse_yaml, read_text

    try:
        kind = file_kind(parse_yaml(read_text(path), str(path)))
    except ScenarioError as exc:
        raise LogError(str(exc)) from None
    if kind == "gain":
        return
    first = {
        "scenario": f"robustrack run {path} writes a log to plot",
        "sweep": f"robustrack sweep {path} writes a store to plot",
    }
    what = f"a {kind} file is not a plot input" if kind else "not a gain file of synth-gain"
    raise LogError(f"{path}: {what}; {INPUTS}" + (f" ({first[kind]})" if kind in first else ""))


def plot_files(
    paths: Sequence[Path],
    out: Path,
    fmt: str = "png",
    trial: int = 0,
    written: list[Path] | None = None,
    sweep_options: dict[str, str | None] | None = None,
    dpi: int = DPI,
) -> list[Path]:
    """Write every figure of every file; return the written paths (also appended to ``written`` as they go).

    Every input is read and checked first (LogError names a bad file), so a bad one costs no figure.
    """
    written = [] if written is None else written
    jobs: list[tuple[str, Callable[[], Figure]]] = []
    logs: list[RunLog] = []
    for p in map(Path, paths):
        if p.is_dir():
            jobs += _store_figures(p, sweep_options or {})
            continue
        if p.suffix in (".yaml", ".yml"):
            _check_gain_input(p)
        if p.suffix in (".yaml", ".yml") or p.name.endswith(".poles.h5"):
            poles_path = p if p.name.endswith(".poles.h5") else p.with_name(p.stem + ".poles.h5")
            poles, report = read_pole_cloud(poles_path)
            name = poles_path.name.removesuffix(".poles.h5")
            jobs.append(
                (
                    f"{name}_pole_cloud",
                    lambda poles=poles, report=report, name=name: fig_pole_cloud(poles, report, name),
                )
            )
            continue
        log = read_log(p)
        T = log.series["q"].shape[1]
        if not 0 <= trial < T:
            raise LogError(f"{p}: --trial {trial} is out of range (the log has {T} trial(s))")
        logs.append(log)
        jobs += _log_figures(log, p.stem, trial)
    if len(logs) > 1:
        jobs.append(("comparison", lambda: fig_comparison(logs)))
    if out.exists() and not out.is_dir():
        raise OutputError(f"{printable(out)}: exists and is not a directory (--out names the folder for the figures)")
    names = [name for name, _ in jobs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise OutputError(
            f"two inputs would write the same figures ({', '.join(twice[:3])}): their files share a name; "
            "rename one, or plot them separately with different --out"
        )
    for name, _ in jobs:  # every output checked before the first figure is drawn
        check(out / f"{name}.{fmt}", _is_figure, "figure")
    for name, make in jobs:
        interrupt.checkpoint()
        path = out / f"{name}.{fmt}"
        save_figure(make(), path, fmt, dpi)
        written.append(path)
    return written


def _log_figures(log: RunLog, stem: str, trial: int) -> list[tuple[str, Callable[[], Figure]]]:
    jobs: list[tuple[str, Callable[[], Figure]]] = [(f"{stem}_tracking", lambda: fig_tracking(log, trial))]
    if log.filter_mode:
        jobs += [
            (f"{stem}_position_errors", lambda: fig_position_errors(log, trial)),
            (f"{stem}_joint_estimation_errors", lambda: fig_joint_estimation(log, trial)),
            (f"{stem}_parameters", lambda: fig_parameters(log, trial)),
            (f"{stem}_nees", lambda: fig_nees(log)),
        ]
        if log.series["q"].shape[1] > 1:
            jobs.append((f"{stem}_spread", lambda: fig_spread(log)))
    return jobs
