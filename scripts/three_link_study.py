"""The 3-link arm (configs/three_link.yaml) with each sensor group: logs, figures and the table of docs/three_link.md.

    python scripts/three_link_study.py                        # 20 trials x 100 s per group, figures in docs
    python scripts/three_link_study.py --trials 4 --duration 30 --out /tmp/t3

For each sensor group (both, position only, joint only, and the pose: position and orientation) it runs
``robustrack run`` in-process, writes the log to OUT/<group>.h5 and the paper-style figures of trial 0 to
FIGS/<group>_*.png (``robustrack plot``), and prints one markdown table of the trials' medians; the
synthesised gain's row is added with ``--gain FILE`` (written by ``robustrack synth-gain
configs/three_link.yaml --box-pct 10``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GROUPS = {
    "both": {"joint": {"enabled": True}, "position": {"enabled": True}},
    "position_only": {"joint": {"enabled": False}, "position": {"enabled": True}},
    "joint_only": {"joint": {"enabled": True}, "position": {"enabled": False}},
    "pose_only": {"joint": {"enabled": False}, "position": {"enabled": True}, "orientation": {"enabled": True}},
}
COLUMNS = {
    "tracking_error_max_after_10s_m": ("track max >10 s [mm]", 1e3),
    "tracking_error_final_m": ("track final [mm]", 1e3),
    "orientation_error_max_after_10s_rad": ("theta max >10 s [mrad]", 1e3),
    "position_estimate_error_final_m": ("pos. estimate final [mm]", 1e3),
    "param_error_final.L1": ("L1 err [mm]", 1e3),
    "param_error_final.L2": ("L2 err [mm]", 1e3),
    "param_error_final.L3": ("L3 err [mm]", 1e3),
    "nees_mean": ("NEES (14 states)", 1.0),
}


def run_group(name: str, trials: int, duration: float, out: Path, gain: Path | None) -> dict:
    from robustrack.config.scenario import load_scenario
    from robustrack.sim.runner import execute

    sc = load_scenario(ROOT / "configs" / "three_link.yaml")
    sections: dict = {"sensors": GROUPS[name], "simulation": {"trials": trials, "duration_s": duration}}
    if gain is not None:
        sections["controller"] = {"gain_file": str(gain.resolve())}
    sc = sc.with_overrides(**sections)
    t0 = time.perf_counter()
    report = execute(sc, out, backend="auto")
    report["wall_s"] = time.perf_counter() - t0
    return report


def cell(report: dict, key: str, scale: float) -> str:
    s = report["summary"].get(key) or report["run"].get(key)
    if isinstance(s, dict):
        v = s["median"]
        failed = report["run"]["trials_failed"]
        text = "n/a" if v is None else f"{scale * v:.3g}"
        return text + (f" ({failed} failed)" if failed and key == "tracking_error_max_after_10s_m" else "")
    return "n/a" if s is None else f"{scale * s:.3g}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "three_link")
    ap.add_argument("--figs", type=Path, default=ROOT / "docs" / "figures" / "three_link")
    ap.add_argument("--gain", type=Path, default=None, help="also run both sensors with this gain file")
    ap.add_argument("--no-figs", action="store_true")
    args = ap.parse_args()
    from robustrack.io.log import read_log
    from robustrack.plot.figures import plot_files

    args.out.mkdir(parents=True, exist_ok=True)
    runs = [(g, g, None) for g in GROUPS]
    if args.gain is not None:
        runs.append(("both, synthesised K", "both", args.gain))
    rows = []
    for label, group, gain in runs:
        stem = label.replace(", ", "_").replace(" ", "_")
        log = args.out / f"{stem}.h5"
        report = run_group(group, args.trials, args.duration, log, gain)
        rows.append((label, report))
        print(f"{label}: {report['wall_s']:.1f} s ({report['run']['backend']})", flush=True)
        if not args.no_figs:
            args.figs.mkdir(parents=True, exist_ok=True)
            read_log(log)  # the log reads back (checks its layout)
            keep = {"tracking", "spread"} if gain is None else {"tracking"}
            if stem == "both":
                keep.add("parameters")
            for path in plot_files([log], args.figs, "png", trial=0):
                if path.stem.removeprefix(stem + "_") not in keep:  # docs/three_link.md shows these only
                    path.unlink()
    head = "| sensors | " + " | ".join(c for c, _ in COLUMNS.values()) + " |"
    print(f"\n{args.trials} trials x {args.duration:g} s, medians over the trials\n")
    print(head)
    print("|" + " --- |" * (len(COLUMNS) + 1))
    for label, report in rows:
        print(f"| {label} | " + " | ".join(cell(report, k, s) for k, (_, s) in COLUMNS.items()) + " |")
    band = rows[0][1]["run"].get("nees_band_95")
    if band:
        print(f"\nNEES 95 % band for {args.trials} trials: {np.round(band, 1).tolist()}")


if __name__ == "__main__":
    main()
