"""The proof of an excitation in the closed loop: the paper's path against the designed one, the same trials.

For each of the paper's three sensor groups: ``robustrack excite``'s design (criterion D at T), then both paths
run for the whole duration on the same trials (seeds and truths): the time from which each parameter's error
stays below 1 % of its true value (median over trials; '> duration' when it never does), the final errors
(median |error| relative to the value), the NEES mean, the peak torque and the tracking error of the paper's
task afterwards (the run's last 10 %, after the excitation has ended). Prints the Markdown table of
docs/identify.md.

    python scripts/excite_table.py                      # 20 trials x 100 s, T = 20 s (about 40 min on 2 cores)
    python scripts/excite_table.py --trials 4 --duration 40 --budget 10
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from robustrack.config.scenario import Scenario, load_scenario
from robustrack.sim import runner
from robustrack.sim.system import compose
from robustrack.studies import excite

ROOT = Path(__file__).resolve().parents[1]
GROUPS = ("both_sensors", "joint_only", "position_only")


class Convergence:
    """A sink: per trial and estimated parameter, the last record whose relative error is at least ``tol``."""

    def __init__(self, sc: Scenario, tol: float = 0.01) -> None:
        system = compose([sc])
        lay = system.layout
        self.p, self.tol = lay.p, tol
        self.truth = lay.select_params(system.trial.truth)  # (T, k) the estimated parameters' truths
        self.last_bad = np.full(self.truth.shape, -1)

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        rel = np.abs(chunk["x_hat"][..., self.p] - self.truth) / np.abs(self.truth)  # (S, T, k)
        bad = rel >= self.tol
        k = np.arange(start, start + bad.shape[0])[:, None, None]
        self.last_bad = np.maximum(self.last_bad, np.max(np.where(bad, k, -1), axis=0))


def run(sc: Scenario) -> dict[str, object]:
    """One path's numbers over the scenario's trials."""
    conv = Convergence(sc)
    (res,), wall, _ = runner.metrics_batch([sc], sinks=(conv,))
    dt, n = sc.simulation.dt_s, sc.simulation.n_steps
    names = sc.estimated_params()
    t1 = np.where(conv.last_bad >= n, np.inf, (conv.last_bad + 1) * dt)
    m = res.metrics
    rel = {p: np.abs(m[f"param_error_final_{p}"]) / np.abs(conv.truth[:, i]) for i, p in enumerate(names)}
    return {
        # Medians over the trials that did not fail (a failed trial's metrics are NaN; its count is a column).
        "t1": {p: float(np.median(t1[res.failure == 0, i])) for i, p in enumerate(names)},
        "final_pct": {p: 100 * float(np.nanmedian(v)) for p, v in rel.items()},
        "nees": float(np.nanmedian(m["nees_mean"])),
        "torque": float(np.nanmax(m["torque_max_Nm"])),
        "tracking": float(np.nanmedian(m["tracking_error_final_m"])),
        "failed": int(np.sum(res.failure != 0)),
        "wall_s": wall,
        "t1_trials": t1,  # (T, k): each trial's time to 1 %, for the paired comparison
    }


def _paired(paper: np.ndarray, designed: np.ndarray) -> str:
    """Trial by trial (the same seeds): in how many trials each parameter's time to 1 % is shorter on the designed
    path, and the median of the differences [s]."""
    faster = np.sum(designed < paper, axis=0).tolist()
    with np.errstate(invalid="ignore"):  # inf - inf: never on either path
        diff = np.nan_to_num(np.median(designed - paper, axis=0), nan=0.0)
    return f"designed faster in {faster} of {len(paper)} trials, median difference {np.round(diff, 3).tolist()} s"


def _t(v: float, duration: float) -> str:
    return f"> {duration:g}" if not np.isfinite(v) else f"{v:.3g}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--excite", type=float, default=20.0, help="T: the excitation's length [s]")
    ap.add_argument("--harmonics", type=int, default=2)
    ap.add_argument("--budget", type=int, default=30)
    ap.add_argument("--design-trials", type=int, default=4, help="the trials each candidate is scored on")
    ap.add_argument("--groups", nargs="+", default=list(GROUPS), choices=GROUPS)
    a = ap.parse_args()
    d = excite.Design("D", a.excite, a.harmonics, None, a.budget)
    print(f"python scripts/excite_table.py --trials {a.trials} --duration {a.duration:g} --excite {a.excite:g} "
          f"--harmonics {a.harmonics} --budget {a.budget} --design-trials {a.design_trials}\n")  # fmt: skip
    head = "| sensors | path | time to 1 % [s]: " + ", ".join(("a", "b", "d", "L1", "L2")) + " | final error [%] "
    print(head + "| NEES mean | peak torque [N m] | tracking error after [m] | failed |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for group in a.groups:
        sc = load_scenario(ROOT / "configs" / f"{group}.yaml").with_overrides(
            simulation={"trials": a.trials, "duration_s": a.duration}
        )
        t0 = time.perf_counter()
        _, best, _ = excite.design(sc.with_overrides(simulation={"trials": a.design_trials}), d, excite.Limits())
        designed = excite.with_harmonics(sc, best.x, d, duration_s=a.duration)
        rows = []
        for label, s in (("paper's", sc), ("designed", designed)):
            r = run(s)
            rows.append(r["t1_trials"])
            t1 = ", ".join(_t(v, a.duration) for v in r["t1"].values())  # type: ignore[attr-defined]
            fin = ", ".join(f"{v:.2g}" for v in r["final_pct"].values())  # type: ignore[attr-defined]
            row = f"| {group} | {label} | {t1} | {fin} | {r['nees']:.3g} | {r['torque']:.3g} | {r['tracking']:.3g} "
            print(row + f"| {r['failed']} of {a.trials} |")
        print(f"<!-- {group}: design {time.perf_counter() - t0:.0f} s, coefficients {np.round(best.x, 4).tolist()} -->")
        print(f"<!-- {group}: paired, {_paired(rows[0], rows[1])} -->")


if __name__ == "__main__":
    main()
