"""Filter-tuning study behind the defaults in docs/filter.md.

Runs the both-sensor scenario over several trials for a few process-noise
settings and prints, per setting, the NEES (mean over trials and steps, and
the fraction of steps whose trial-averaged NEES lies in its 95 % band), the
fraction of steps inside 3 sigma and the final errors of a and L1.

    python scripts/tuning_study.py --trials 20 --duration 100
    python scripts/tuning_study.py --trials 20 --duration 400 --only 4   # the long-run check
"""

from __future__ import annotations

import argparse

import numpy as np

from robustrack.config.scenario import Scenario
from robustrack.sim.runner import execute


def _walk(var: float) -> dict:
    return {"param_noise_var": dict.fromkeys(("a", "b", "d", "L1", "L2"), var)}


VARIANTS: list[tuple[str, dict]] = [
    ("param var 0", _walk(0.0)),
    ("param var 1e-12 (default)", _walk(1e-12)),
    ("param var 1e-11", _walk(1e-11)),
    ("param var 1e-10", _walk(1e-10)),
    ("param var 1e-8", _walk(1e-8)),
    ("1e-10 + rate noise std 1e-3 rad/s", {**_walk(1e-10), "rate_noise_std_rad_s": 1e-3}),
    ("1e-10, propagated sigma points", {**_walk(1e-10), "update_sigma_points": "propagated"}),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--config", default=None, help="scenario YAML (default: the paper's)")
    ap.add_argument("--only", type=int, default=len(VARIANTS), help="run the first N settings only")
    args = ap.parse_args()
    from robustrack.config.scenario import load_scenario

    base: Scenario = load_scenario(args.config)
    print(
        f"{'setting':30s} {'NEES mean':>9s} {'in band':>8s} {'in 3sig':>8s} "
        f"{'|a err| med':>11s} {'a std':>9s} {'|L1 err| med':>12s} {'L1 std':>9s}"
    )
    for name, filt in VARIANTS[: args.only]:
        sc = base.with_overrides(filter=filt, simulation={"trials": args.trials, "duration_s": args.duration})
        rep = execute(sc, None)
        pt = rep["per_trial"]
        a_err = np.median([abs(m["param_error_final"]["a"]) for m in pt])
        l1_err = np.median([abs(m["param_error_final"]["L1"]) for m in pt])
        a_std = np.median([m["param_std_final"]["a"] for m in pt])
        l1_std = np.median([m["param_std_final"]["L1"] for m in pt])
        inside = np.median([m["within_3sigma_fraction"] for m in pt])
        r = rep["run"]
        print(
            f"{name:30s} {r['nees_mean']:9.3f} {r['nees_in_band_fraction']:8.3f} {inside:8.4f} "
            f"{a_err:11.2e} {a_std:9.2e} {l1_err:12.2e} {l1_std:9.2e}"
        )
    lo, hi = rep["run"]["nees_band_95"]
    print(f"95 % band of the trial-averaged NEES for {args.trials} trials: {lo:.3f} .. {hi:.3f} (9 states)")


if __name__ == "__main__":
    main()
