"""UKF, square-root UKF and EKF side by side on the paper's three sensor groups and the 3-link arm (docs/filter.md).

Every filter runs the same trials (the scenario's seeds: the same truth and sensor noise), so the columns differ
by the estimator alone. Printed as the markdown table of docs/filter.md:

    python scripts/compare_filters.py                       # 32 trials x 20 s, numpy, in this process
    python scripts/compare_filters.py --trials 100 --duration 100 --backend jax

Columns: median final tracking error [m]; the median over trials of each parameter's final |error| as a
percentage of its true value; the mean NEES over trials and steps against its 95 % band, and the fraction of
steps inside the band (robustrack run's ``nees_in_band_fraction``); failed trials; the run's cost per
trial-step [us] (wall time, so the machine's load enters it: compare within one run of the script).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from robustrack.config.scenario import load_scenario  # noqa: E402
from robustrack.sim.runner import execute  # noqa: E402

CASES = {
    "both sensors": "both_sensors.yaml",
    "position only": "position_only.yaml",
    "joint only": "joint_only.yaml",
    "3-link arm (pose)": "three_link.yaml",
}
FILTERS = ("ukf", "srukf", "ekf")


def row(case: str, kind: str, trials: int, duration: float, backend: str) -> str:
    """One table row: ``case`` run with ``filter.kind: kind``."""
    sc = load_scenario(ROOT / "configs" / CASES[case]).with_overrides(
        filter={"kind": kind}, simulation={"trials": trials, "duration_s": duration}
    )
    rep = execute(sc, None, backend=backend, workers=1)
    run, per_trial = rep["run"], rep["per_trial"]
    truth = dict(zip(sc.model_param_names(), sc.true_params(), strict=True))
    ok = [t for t in per_trial if t["status"] == "ok"]
    track = np.median([t["tracking_error_final_m"] for t in ok]) if ok else float("nan")
    params = ", ".join(
        f"{n} {np.median([abs(t['param_error_final'][n]) for t in ok]) / truth[n] * 100:.2g}"
        for n in sc.estimated_params()
    )
    lo, hi = run["nees_band_95"]
    nees = f"{run['nees_mean']:.3g} ({lo:.3g}-{hi:.3g})"
    cells = [
        case,
        kind,
        f"{track:.3g}",
        params,
        nees,
        f"{100 * run['nees_in_band_fraction']:.0f} %",
        str(run["trials_failed"]),
        f"{run['us_per_trial_step']:.0f}",
    ]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=32)
    ap.add_argument("--duration", type=float, default=20.0, help="simulated time [s]")
    ap.add_argument("--backend", choices=("numpy", "jax"), default="numpy")
    ap.add_argument("--filters", nargs="*", choices=FILTERS, default=list(FILTERS))
    args = ap.parse_args()
    print(f"{args.trials} trials x {args.duration:g} s, {args.backend}, the same seeds for every filter\n")
    head = ["case", "filter", "final tracking error [m]", "final parameter error, median [%]", "NEES mean (95 % band)"]
    head += ["steps in band", "failed", "us per trial-step"]
    print("| " + " | ".join(head) + " |")
    print("|" + " --- |" * len(head))
    for case in CASES:
        for kind in args.filters:
            print(row(case, kind, args.trials, args.duration, args.backend), flush=True)


if __name__ == "__main__":
    main()
