"""One-command reproduction of the paper: gain, the four studies, figures and a claims report.

:func:`claims` is pure (reports in, table rows out); :func:`reproduce` does the I/O.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from robustrack import control, gain
from robustrack.config import PARAM_NAMES, Scenario, load_scenario
from robustrack.log import write_gain_file, write_pole_cloud
from robustrack.plot import plot_files
from robustrack.runner import execute

__all__ = ["CASES", "claims", "reproduce"]

CASES = ("perfect", "both_sensors", "position_only", "joint_only")
#: The paper's K's characteristic polynomial roots (NOTES.md section 3).
NOTES_NOMINAL = (-2.958, -0.436, -0.322)

Row = tuple[str, str, str, str]


def _med(report: dict[str, Any], key: str) -> float:
    return float(report["summary"][key]["median"])


def _worst(report: dict[str, Any], key: str) -> float:
    return float(report["summary"][key]["worst"])


def _verdict(ok: bool) -> str:
    return "reproduced" if ok else "NOT reproduced"


def _param_table(report: dict[str, Any], std0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median |final error| / prior std and median prior std / final std, per parameter."""
    pt = [m for m in report["per_trial"] if m["status"] == "ok"]
    err = np.array([[abs(m["param_error_final"][n]) for n in PARAM_NAMES] for m in pt])
    std = np.array([[m["param_std_final"][n] for n in PARAM_NAMES] for m in pt])
    return np.median(err, axis=0) / std0, std0 / np.median(std, axis=0)


def _inside_3sigma(label: str, r: dict[str, Any]) -> Row:
    frac = _med(r, "within_3sigma_fraction")
    return (label, "yes", f"median {100 * frac:.1f} % of steps", _verdict(frac >= 0.95))


def _ratios(names: tuple[str, ...], values: np.ndarray) -> str:
    return "median abs(err)/prior std " + ", ".join(f"{n} {e:.3f}" for n, e in zip(names, values, strict=True))


def claims(runs: dict[str, dict[str, Any]], paper_gain: dict[str, Any], std0: np.ndarray) -> list[Row]:
    """Rows (claim, the paper's figure, measured, verdict) for NOTES.md section 7."""
    rows: list[Row] = []
    p = paper_gain["poles"]
    nominal = sorted({round(re, 4) for re, _ in p["nominal"]})
    rows.append(
        (
            "Fig. 2: nominal poles of the paper's K",
            "-2.9575, -0.4154, -0.3235",
            ", ".join(f"{v:.4g}" for v in nominal),
            "as NOTES §3: the printed K gives -2.958, -0.436, -0.322"
            if np.allclose(nominal, sorted(NOTES_NOMINAL), atol=1e-3)
            else "NOT reproduced",
        )
    )
    rows.append(
        ("Fig. 2: slowest uncertain pole", "-0.29", f"{p['slowest']:.3g}", _verdict(abs(p["slowest"] + 0.29) <= 0.02))
    )
    rows.append(
        (
            "Fig. 2: fastest uncertain pole",
            "-4.8",
            f"{p['fastest']:.3g}",
            "reproduced"
            if abs(p["fastest"] + 4.8) <= 0.5
            else "differs: set by the largest eigenvalue of I~ (docs/gain.md)",
        )
    )
    rows.append(
        ("Fig. 2: minimum damping", "0.95", f"{p['min_damping']:.3g}", _verdict(p["min_damping"] >= 0.95 - 1e-3))
    )
    cert = paper_gain["certificate"]
    rows.append(
        ("LMI (15) certifies the paper's K", "yes", f"margin {cert['margin']:.3g}", _verdict(bool(cert["feasible"])))
    )
    if "perfect" in runs:
        r = runs["perfect"]
        rows.append(
            (
                "Fig. 3: tracking error below 0.02 m",
                "< 0.02 m",
                f"{_worst(r, 'tracking_error_max_m'):.4f} m",
                _verdict(_worst(r, "tracking_error_max_m") < 0.02),
            )
        )
        rows.append(
            (
                "Fig. 3: torques below 0.3 N m",
                "< 0.3 N m",
                f"{_worst(r, 'torque_max_Nm'):.4f} N m",
                _verdict(_worst(r, "torque_max_Nm") < 0.3),
            )
        )
        lo, hi = _worst(r, "elbow_min_rad"), _worst(r, "elbow_max_rad")
        rows.append(
            (
                "Fig. 3: elbow between 1.28 and 2.74 rad",
                "1.28-2.74 rad",
                f"{lo:.3f}-{hi:.3f} rad",
                _verdict(abs(lo - 1.28) <= 0.02 and abs(hi - 2.74) <= 0.02),
            )
        )
        rows.append(
            (
                "Fig. 3: first link turns more than once",
                "> 1 turn",
                f"{_worst(r, 'link1_turns'):.2f} turns",
                _verdict(_worst(r, "link1_turns") > 1.0),
            )
        )
    both_err = None
    if "both_sensors" in runs:
        r = runs["both_sensors"]
        err, shrink = _param_table(r, std0)
        both_err = err
        rows.append(
            (
                "both sensors: early position error",
                "at most 0.025 m",
                f"median {_med(r, 'tracking_error_max_m'):.4f} m, worst {_worst(r, 'tracking_error_max_m'):.4f} m",
                _verdict(_med(r, "tracking_error_max_m") <= 0.03),
            )
        )
        rows.append(
            (
                "both sensors: final position error",
                "< 1e-3 m",
                f"median {_med(r, 'tracking_error_final_m'):.2e} m, worst {_worst(r, 'tracking_error_final_m'):.2e} m",
                _verdict(_med(r, "tracking_error_final_m") < 1e-3),
            )
        )
        rows.append(
            (
                "both sensors: all 5 parameters converge",
                "std near 0",
                _ratios(PARAM_NAMES, err) + "; std shrunk " + ", ".join(f"{s:.0f}x" for s in shrink),
                _verdict(bool(np.all(err < 0.1) and np.all(shrink >= 10))),
            )
        )
        rows.append(_inside_3sigma("both sensors: errors inside 3 sigma", r))
    if "position_only" in runs:
        r = runs["position_only"]
        err, _ = _param_table(r, std0)
        rows.append(
            (
                "position only: position error after the first seconds",
                "about 0.02 m at most",
                f"max after 10 s: median {_med(r, 'tracking_error_max_after_10s_m'):.4f} m, "
                f"worst {_worst(r, 'tracking_error_max_after_10s_m'):.4f} m (early peak median "
                f"{_med(r, 'tracking_error_max_m'):.3f} m)",
                _verdict(_med(r, "tracking_error_max_after_10s_m") <= 0.025),
            )
        )
        larger = both_err is not None and float(np.mean(err)) > float(np.mean(both_err))
        rows.append(
            (
                "position only: parameter errors larger but bounded",
                "larger, bounded",
                _ratios(PARAM_NAMES, err),
                _verdict(bool(np.all(err < 1.0)) and (both_err is None or larger)),
            )
        )
        rows.append(_inside_3sigma("position only: inside 3 sigma", r))
    if "joint_only" in runs:
        r = runs["joint_only"]
        err, shrink = _param_table(r, std0)
        rows.append(
            (
                "joint only: a, b, d converge",
                "yes",
                _ratios(PARAM_NAMES[:3], err[:3]),
                _verdict(bool(np.all(err[:3] < 0.1))),
            )
        )
        rows.append(
            (
                "joint only: L1, L2 stay at their priors",
                "unobservable",
                f"std ratio prior/final L1 {shrink[3]:.3f}, L2 {shrink[4]:.3f}; abs(err)/prior std "
                f"{err[3]:.2f}, {err[4]:.2f} (the prior offsets are 1.0)",
                _verdict(bool(np.all(shrink[3:] < 1.1) and np.all(np.abs(err[3:] - 1.0) < 0.05))),
            )
        )
        rows.append(
            (
                "joint only: large position tracking error",
                "large",
                f"final median {_med(r, 'tracking_error_final_m'):.3f} m",
                _verdict(_med(r, "tracking_error_final_m") > 0.05),
            )
        )
    return rows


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
        "",
        "| claim | paper | measured | verdict |",
        "| --- | --- | --- | --- |",
        *[f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows],
        "",
        "## Synthesised gain (default options)",
        "",
        f"K2, K1, K0 = {synth['K'][0][0]:.4f}, {synth['K'][0][2]:.4f}, {synth['K'][0][4]:.4f} (times I); "
        f"LMI (15) certified: {synth['certificate']['feasible']}; slowest pole {synth['poles']['slowest']:.3f}, "
        f"fastest {synth['poles']['fastest']:.3f}, min damping {synth['poles']['min_damping']:.3f}.",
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
) -> tuple[Path, list[Row]]:
    """Synthesise the gain, run the four cases, plot everything, write ``out/report.md``."""
    out.mkdir(parents=True, exist_ok=True)
    base = Scenario()
    say("synth-gain: default synthesis and the paper's K")
    synth, synth_poles = gain.design(base)
    write_pole_cloud(out / "gain.poles.h5", synth_poles, {**synth, "pole_cloud_file": "gain.poles.h5"})
    write_gain_file(out / "gain.yaml", {**synth, "pole_cloud_file": "gain.poles.h5"})
    paper, paper_poles = gain.design(base, given_K=np.asarray(control.PAPER_K))
    paper["method"]["source"] = "paper"
    write_pole_cloud(out / "paper_gain.poles.h5", paper_poles, {**paper, "pole_cloud_file": "paper_gain.poles.h5"})
    write_gain_file(out / "paper_gain.yaml", {**paper, "pole_cloud_file": "paper_gain.poles.h5"})
    runs: dict[str, dict[str, Any]] = {}
    logs = []
    for case in CASES:
        path = configs / f"{case}.yaml"
        sc = load_scenario(path)
        n = 1 if sc.mode == "perfect" else trials
        sc = sc.with_overrides(simulation={"trials": n, "duration_s": duration})
        say(f"run {path}: {n} trial(s) of {duration:g} s")
        runs[case] = execute(sc, out / f"{case}.h5", scenario_source=str(path))
        logs.append(out / f"{case}.h5")
    say("plot")
    figures = plot_files([*logs, out / "gain.yaml", out / "paper_gain.yaml"], out / "figures")
    rows = claims(runs, paper, base.prior_std()[4:])
    report = out / "report.md"
    report.write_text(_report_md(rows, runs, figures, out, trials, duration, synth))
    return report, rows
