"""One-command reproduction of the paper: gain, the four studies, figures and a claims report.

:func:`claims` is pure (reports in, table rows out); :func:`reproduce` does the I/O.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from robustrack.config import build
from robustrack.config.scenario import PARAM_NAMES, Scenario, ScenarioError, load_scenario
from robustrack.control import gain
from robustrack.io.log import write_gain_file, write_pole_cloud, write_text_atomic
from robustrack.io.outpath import OutputError, check, claim, looks_like, printable
from robustrack.model import control_law as control
from robustrack.model import reference
from robustrack.plot.figures import plot_files
from robustrack.sim.runner import execute

__all__ = ["CASES", "claims", "reproduce"]

CASES = ("perfect", "both_sensors", "position_only", "joint_only")
#: Roots of the printed K's characteristic polynomial s^3 + 3.7156 s^2 + 2.3804 s + 0.4145: the nominal poles
#: the paper's K has (its Fig. 2 text prints others; docs/equations.md#departures-from-the-printed-paper, D23).
PRINTED_K_NOMINAL = (-2.958, -0.436, -0.322)
#: Where a report sends its reader for the equations and the departures from the printed paper.
EQUATIONS = "docs/equations.md"
DEPARTURES = "docs/equations.md#departures-from-the-printed-paper"

Row = tuple[str, str, str, str]
_is_report = looks_like(b"# robustrack: reproduction of the paper")


def _med(report: dict[str, Any], key: str) -> float:
    v = report["summary"][key]["median"]
    return math.nan if v is None else float(v)


def _worst(report: dict[str, Any], key: str) -> float:
    v = report["summary"][key]["worst"]
    return math.nan if v is None else float(v)


#: The paper's runs are 100 s long: claims about the converged state need the whole of it.
PAPER_DURATION_S = 100.0


def _verdict(ok: bool, criterion: str, covered: bool = True, needs: str = "") -> str:
    """'reproduced (criterion)', 'NOT reproduced (criterion)', or 'run too short (needs ...)'."""
    if not covered:
        return f"run too short ({needs})"
    return f"{'reproduced' if ok else 'NOT reproduced'} ({criterion})"


def _param_table(report: dict[str, Any], std0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median |final error| / prior std and median prior std / final std, per parameter."""
    pt = [m for m in report["per_trial"] if m["status"] == "ok"]
    if not pt:
        return np.full(len(PARAM_NAMES), np.nan), np.full(len(PARAM_NAMES), np.nan)
    err = np.array([[abs(m["param_error_final"][n]) for n in PARAM_NAMES] for m in pt])
    std = np.array([[m["param_std_final"][n] for n in PARAM_NAMES] for m in pt])
    return np.median(err, axis=0) / std0, std0 / np.median(std, axis=0)


def _inside_3sigma(label: str, r: dict[str, Any]) -> Row:
    frac = _med(r, "within_3sigma_fraction")
    return (label, "yes", f"median {100 * frac:.1f} % of steps", _verdict(frac >= 0.95, "median >= 95 % of steps"))


def _ratios(names: tuple[str, ...], values: np.ndarray) -> str:
    return "median abs(err)/prior std " + ", ".join(f"{n} {e:.3f}" for n, e in zip(names, values, strict=True))


def _coverage(scenario: Scenario, duration: float) -> dict[str, bool]:
    """Which duration-dependent claims a run of ``duration`` seconds covers, from the reference path itself."""
    t = np.linspace(0.0, duration, max(2, min(200_001, round(duration / scenario.simulation.dt_s) + 1)))
    path = scenario.reference.path()
    r = reference.radius(t, path)
    phi = path.phi0 + (path.omega0 + path.omega_dot * np.cos(path.nu * t)) * t
    ref = scenario.reference
    return {
        # The elbow's extremes come where the radius does: both ends of r0 -+ r_amp must be on the path.
        "elbow": bool(r.min() <= ref.r0_m - ref.r_amp_m + 1e-3 and r.max() >= ref.r0_m + ref.r_amp_m - 1e-3),
        "turn": bool(phi.max() - path.phi0 > 2 * math.pi),
        "after_10s": duration > 10.0,
        "early": duration >= 10.0,
        "converged": duration >= PAPER_DURATION_S - 1e-9,
    }


def claims(
    runs: dict[str, dict[str, Any]],
    paper_gain: dict[str, Any],
    std0: np.ndarray,
    duration: float = PAPER_DURATION_S,
    scenario: Scenario | None = None,
) -> list[Row]:
    """Rows (claim, the paper's figure, measured, verdict with its criterion): docs/equations.md#what-the-paper-reports.

    A claim the run's ``duration`` cannot show (the converged state needs the paper's 100 s, the elbow's range
    the path's whole radius range) gets 'run too short' instead of a verdict.
    """
    cover = _coverage(scenario or Scenario(), duration)
    short = f"{duration:g} s; the paper's claim is over {PAPER_DURATION_S:g} s"
    rows = _gain_rows(paper_gain)
    if "perfect" in runs:
        rows += _perfect_rows(runs["perfect"], cover, duration)
    both_err = None
    if "both_sensors" in runs:
        both_rows, both_err = _both_sensor_rows(runs["both_sensors"], std0, cover, short)
        rows += both_rows
    if "position_only" in runs:
        rows += _position_only_rows(runs["position_only"], std0, both_err, cover)
    if "joint_only" in runs:
        rows += _joint_only_rows(runs["joint_only"], std0, cover, short)
    return rows


def _gain_rows(paper_gain: dict[str, Any]) -> list[Row]:
    """Fig. 2's poles of the paper's K and LMI (15)'s certificate of it."""
    rows: list[Row] = []
    p = paper_gain["poles"]
    nominal = sorted({round(re, 4) for re, _ in p["nominal"]})
    rows.append(
        (
            "Fig. 2: nominal poles of the paper's K",
            "-2.9575, -0.4154, -0.3235",
            ", ".join(f"{v:.4g}" for v in nominal),
            f"as the printed K implies: -2.958, -0.436, -0.322 within 1e-3 (its Fig. 2 text differs: {DEPARTURES}, D23)"
            if np.allclose(nominal, sorted(PRINTED_K_NOMINAL), atol=1e-3)
            else "NOT reproduced (the printed K's roots -2.958, -0.436, -0.322 within 1e-3)",
        )
    )
    rows.append(
        (
            "Fig. 2: slowest uncertain pole",
            "-0.29",
            f"{p['slowest']:.3g}",
            _verdict(abs(p["slowest"] + 0.29) <= 0.02, "within 0.02 of -0.29"),
        )
    )
    rows.append(
        (
            "Fig. 2: fastest uncertain pole",
            "-4.8",
            f"{p['fastest']:.3g}",
            _verdict(True, "within 0.5 of -4.8")
            if abs(p["fastest"] + 4.8) <= 0.5
            else f"differs (not within 0.5 of -4.8): set by the largest eigenvalue of I~ ({DEPARTURES}, D24)",
        )
    )
    rows.append(
        (
            "Fig. 2: minimum damping",
            "0.95",
            f"{p['min_damping']:.3g}",
            _verdict(p["min_damping"] >= 0.95 - 1e-3, ">= 0.949"),
        )
    )
    cert = paper_gain["certificate"]
    margin = "n/a" if cert["margin"] is None else f"{cert['margin']:.3g}"
    rows.append(
        (
            "LMI (15) certifies the paper's K",
            "yes",
            f"margin {margin}",
            _verdict(bool(cert["feasible"]), "margin > 1e-6"),
        )
    )
    return rows


def _both_sensor_rows(
    r: dict[str, Any], std0: np.ndarray, cover: dict[str, bool], short: str
) -> tuple[list[Row], np.ndarray]:
    """The both-sensor case's rows, and its parameters' final errors over their prior std (the position-only
    rows compare with them)."""
    err, shrink = _param_table(r, std0)
    rows: list[Row] = []
    rows.append(
        (
            "both sensors: early position error",
            "at most 0.025 m",
            f"median {_med(r, 'tracking_error_max_m'):.4f} m, worst {_worst(r, 'tracking_error_max_m'):.4f} m",
            _verdict(
                _med(r, "tracking_error_max_m") <= 0.03,
                "median <= 0.030 m: the paper's 0.025 m read off its figure, +20 %",
                cover["early"],
                "at least 10 s",
            ),
        )
    )
    rows.append(
        (
            "both sensors: final position error",
            "< 1e-3 m",
            f"median {_med(r, 'tracking_error_final_m'):.2e} m, worst {_worst(r, 'tracking_error_final_m'):.2e} m",
            _verdict(
                _med(r, "tracking_error_final_m") < 1e-3,
                "median over the last 10 % < 1e-3 m",
                cover["converged"],
                short,
            ),
        )
    )
    rows.append(
        (
            "both sensors: all 5 parameters converge",
            "std near 0",
            _ratios(PARAM_NAMES, err) + "; std shrunk " + ", ".join(f"{s:.0f}x" for s in shrink),
            _verdict(
                bool(np.all(err < 0.1) and np.all(shrink >= 10)),
                "every abs(err)/prior std < 0.1 and std shrunk >= 10x",
                cover["converged"],
                short,
            ),
        )
    )
    rows.append(_inside_3sigma("both sensors: errors inside 3 sigma", r))
    return rows, err


def _perfect_rows(r: dict[str, Any], cover: dict[str, bool], duration: float) -> list[Row]:
    lo, hi = _worst(r, "elbow_min_rad"), _worst(r, "elbow_max_rad")
    return [
        (
            "Fig. 3: tracking error below 0.02 m",
            "< 0.02 m",
            f"{_worst(r, 'tracking_error_max_m'):.4f} m",
            _verdict(_worst(r, "tracking_error_max_m") < 0.02, "max < 0.02 m"),
        ),
        (
            "Fig. 3: torques below 0.3 N m",
            "< 0.3 N m",
            f"{_worst(r, 'torque_max_Nm'):.4f} N m",
            _verdict(_worst(r, "torque_max_Nm") < 0.3, "max < 0.3 N m"),
        ),
        (
            "Fig. 3: elbow between 1.28 and 2.74 rad",
            "1.28-2.74 rad",
            f"{lo:.3f}-{hi:.3f} rad",
            _verdict(
                abs(lo - 1.28) <= 0.02 and abs(hi - 2.74) <= 0.02,
                "both ends within 0.02 rad",
                cover["elbow"],
                f"{duration:g} s does not reach both ends of the path's radius range",
            ),
        ),
        (
            "Fig. 3: first link turns more than once",
            "> 1 turn",
            f"{_worst(r, 'link1_turns'):.2f} turns",
            _verdict(
                _worst(r, "link1_turns") > 1.0,
                "> 1 turn",
                cover["turn"],
                f"the reference turns less than once in {duration:g} s",
            ),
        ),
    ]


def _position_only_rows(
    r: dict[str, Any], std0: np.ndarray, both_err: np.ndarray | None, cover: dict[str, bool]
) -> list[Row]:
    err, _ = _param_table(r, std0)
    larger = both_err is not None and float(np.mean(err)) > float(np.mean(both_err))
    return [
        (
            "position only: position error after the first seconds",
            "about 0.02 m at most",
            f"max after 10 s: median {_med(r, 'tracking_error_max_after_10s_m'):.4f} m, "
            f"worst {_worst(r, 'tracking_error_max_after_10s_m'):.4f} m (early peak median "
            f"{_med(r, 'tracking_error_max_m'):.3f} m)",
            _verdict(
                _med(r, "tracking_error_max_after_10s_m") <= 0.025,
                "median max after 10 s <= 0.025 m: 'about 0.02', +25 %",
                cover["after_10s"],
                "more than 10 s",
            ),
        ),
        (
            "position only: parameter errors larger but bounded",
            "larger, bounded",
            _ratios(PARAM_NAMES, err),
            _verdict(
                bool(np.all(err < 1.0)) and (both_err is None or larger),
                "every abs(err)/prior std < 1 and mean above the both-sensor case's",
            ),
        ),
        _inside_3sigma("position only: inside 3 sigma", r),
    ]


def _joint_only_rows(r: dict[str, Any], std0: np.ndarray, cover: dict[str, bool], short: str) -> list[Row]:
    err, shrink = _param_table(r, std0)
    return [
        (
            "joint only: a, b, d converge",
            "yes",
            _ratios(PARAM_NAMES[:3], err[:3]),
            _verdict(bool(np.all(err[:3] < 0.1)), "abs(err)/prior std < 0.1", cover["converged"], short),
        ),
        (
            "joint only: L1, L2 stay at their priors",
            "unobservable",
            f"std ratio prior/final L1 {shrink[3]:.3f}, L2 {shrink[4]:.3f}; abs(err)/prior std "
            f"{err[3]:.2f}, {err[4]:.2f} (the prior offsets are 1.0)",
            _verdict(
                bool(np.all(shrink[3:] < 1.1) and np.all(np.abs(err[3:] - 1.0) < 0.05)),
                "std ratio < 1.1 and abs(err)/prior std within 0.05 of 1",
            ),
        ),
        (
            "joint only: large position tracking error",
            "large",
            f"final median {_med(r, 'tracking_error_final_m'):.3f} m",
            _verdict(
                _med(r, "tracking_error_final_m") > 0.05, "final median > 0.05 m", cover["early"], "at least 10 s"
            ),
        ),
    ]


def _report_md(
    rows: list[Row],
    runs: dict[str, dict[str, Any]],
    figures: list[Path],
    out: Path,
    trials: int,
    duration: float,
    synth: dict[str, Any],
) -> str:
    lines = [
        "# robustrack: reproduction of the paper",
        "",
        f"{trials} trial(s) of {duration:g} s per sensor case; medians and worst values over the trials.",
        "Made by `robustrack reproduce`; every number below comes from the logs in this folder.",
        f"The equations as implemented, and every departure from the printed paper: {EQUATIONS} in the robustrack",
        "repository.",
        "",
        "| claim | paper | measured | verdict (criterion) |",
        "| --- | --- | --- | --- |",
        *[f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows],
        "",
        "## Synthesised gain (default options)",
        "",
        f"K2, K1, K0 = {synth['K'][0][0]:.4f}, {synth['K'][0][2]:.4f}, {synth['K'][0][4]:.4f} (times I); "
        f"LMI (15) certified: {synth['certificate']['feasible']}; slowest pole {synth['poles']['slowest']:.3f}, "
        f"fastest {synth['poles']['fastest']:.3f}, min damping {synth['poles']['min_damping']:.3f}; "
        f"over {synth['samples']['n']} Monte Carlo samples of the uncertain input matrix (seed "
        f"{synth['samples']['seed']}), as the paper's K's poles.",
        "",
        "## Runs",
        "",
        "| case | wall time [s] | us per trial-step | failed trials |",
        "| --- | --- | --- | --- |",
        *[
            f"| {k} | {r['wall_time_s']:.1f} | {r['us_per_trial_step']:.1f} | {r['trials_failed']} |"
            for k, r in ((k, v["run"]) for k, v in runs.items())
        ],
        "",
        "## Figures",
        "",
    ]
    for f in figures:
        lines += [f"### {f.stem}", "", f"![{f.stem}]({f.relative_to(out).as_posix()})", ""]
    return "\n".join(lines)


def reproduce(
    out: Path,
    configs: Path,
    trials: int,
    duration: float,
    say: Callable[[str], None] = print,
    done: list[Path] | None = None,
    backend: str = "numpy",
    force: bool = False,
    samples: int = 10_000,
) -> tuple[Path, list[Row]]:
    """Synthesise the gain, run the four cases, plot everything, write ``out/report.md``.

    Both gains (the default synthesis and the paper's K) are designed and checked over ``samples`` Monte Carlo
    samples of the uncertain input matrix.

    Every output is checked and locked before the work (robustrack.io.outpath);
    one that exists already is an OutputError unless ``force`` (an earlier
    reproduction is never replaced unasked). ``done`` collects the outputs
    completed so far, so an interrupted call can say which they are.
    """
    done = [] if done is None else done
    report = out / "report.md"
    # Every case's scenario validated, and every output checked, before anything is written or run.
    scenarios = {}
    for case in CASES:
        path = configs / f"{case}.yaml"
        sc = load_scenario(path)
        if sc.spec().form != "paper":  # the claims are the paper's, on its a, b, d, L1, L2
            raise ScenarioError(
                str(path), [("arm", "reproduce runs the paper's 2-link cases; give a file without arm")]
            )
        n = 1 if sc.mode == "perfect" else trials
        try:
            scenarios[case] = (path, sc.with_overrides(simulation={"trials": n, "duration_s": duration}))
        except ScenarioError as exc:
            raise ScenarioError(str(path), [(f"--trials/--duration: {f}", r) for f, r in exc.problems]) from None
    _check_outputs(out, scenarios, force)
    with claim(report, _is_report, "report"):  # held for the whole run: a second reproduce here is refused
        base = Scenario()
        say("synth-gain: default synthesis and the paper's K")
        synth, synth_poles = gain.design(base, samples)
        _write_gain(out, "gain", synth, synth_poles, done)
        paper, paper_poles = gain.design(base, samples, given_K=np.asarray(control.PAPER_K))
        paper["method"]["source"] = "paper"
        _write_gain(out, "paper_gain", paper, paper_poles, done)
        runs: dict[str, dict[str, Any]] = {}
        logs = []
        for case, (path, sc) in scenarios.items():
            say(f"run {path}: {sc.simulation.trials} trial(s) of {duration:g} s")
            runs[case] = execute(sc, out / f"{case}.h5", scenario_source=str(path), backend=backend)
            logs.append(out / f"{case}.h5")
            done.append(out / f"{case}.h5")
        say("plot")
        figures = plot_files([*logs, out / "gain.yaml", out / "paper_gain.yaml"], out / "figures", written=done)
        rows = claims(runs, paper, base.prior_std()[build.layout(base).n_joint_state :], duration, base)
        text = _report_md(rows, runs, figures, out, trials, duration, synth)
    write_text_atomic(report, text, _is_report, "report")
    done.append(report)
    return report, rows


def _check_outputs(out: Path, scenarios: dict[str, tuple[Path, Scenario]], force: bool = False) -> None:
    """Every file reproduce will write, checked first: a foreign file anywhere, or without ``force`` any file, costs
    no work."""
    from robustrack.io.log import is_gain_file, is_log
    from robustrack.plot.figures import _is_figure

    outputs: list[tuple[Path, Callable[[Path], bool], str]] = [(out / "report.md", _is_report, "report")]
    for name in ("gain", "paper_gain"):
        outputs += [
            (out / f"{name}.yaml", is_gain_file, "gain file"),
            (out / f"{name}.poles.h5", is_log, "pole-cloud file"),
            (out / "figures" / f"{name}_pole_cloud.png", _is_figure, "figure"),
        ]
    for case, (_, sc) in scenarios.items():
        outputs.append((out / f"{case}.h5", is_log, "log"))
        stems = ["tracking"] + (
            ["position_errors", "joint_estimation_errors", "parameters", "nees"]
            + (["spread"] if sc.simulation.trials > 1 else [])
            if sc.mode == "filter"
            else []
        )
        outputs += [(out / "figures" / f"{case}_{stem}.png", _is_figure, "figure") for stem in stems]
    outputs.append((out / "figures" / "comparison.png", _is_figure, "figure"))
    for path, ours, what in outputs:
        check(path, ours, what)
    there = [p for p, _, _ in outputs if p.is_file()]
    if there and not force:
        names = ", ".join(str(p.relative_to(out)) for p in there[:3]) + f" and {len(there) - 3} more" * (len(there) > 3)
        raise OutputError(
            f"{printable(out)}: holds {len(there)} file(s) of an earlier reproduction ({names}); --force "
            "replaces them, --out DIR writes elsewhere"
        )


def _write_gain(out: Path, name: str, report: dict[str, Any], poles: np.ndarray, done: list[Path]) -> None:
    report = {**report, "pole_cloud_file": f"{name}.poles.h5", "certified": gain.uncertified_reason(report) is None}
    write_pole_cloud(out / f"{name}.poles.h5", poles, report)
    done.append(out / f"{name}.poles.h5")
    write_gain_file(out / f"{name}.yaml", report)
    done.append(out / f"{name}.yaml")
