"""Why the filter is overconfident with sampled truth, and the setting that makes it consistent.

Runs the both-sensor scenario with ``simulation.truth: sampled`` (each trial's true a, b, d, L1, L2
drawn from the filter's own prior) and, one cause at a time, the variants that remove a candidate
cause of the inconsistency: the 3-sigma clipping of the draws, the rate prior's offset from the
true initial rates, the parameter random walk, and the prior's spread (the nonlinearity the
sigma points see). Prints per variant the NEES (mean over trials and steps; in the first second and
after it), the fraction of steps whose trial-averaged NEES is inside its 95 % band, and the median
final tracking error (docs/filter.md, "Consistency with sampled truth").

    python scripts/consistency_study.py --trials 200 --duration 20
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np

from robustrack.config.scenario import Scenario, load_scenario
from robustrack.core.seeds import trial_rngs
from robustrack.loop.metrics import MetricsAccumulator
from robustrack.sim import simulate, system


class NeesCurve:
    """Sink: the trials' mean NEES at each record (R,)."""

    def __init__(self, n_records: int) -> None:
        self.mean = np.full(n_records, np.nan)

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        nees = chunk["nees"]
        self.mean[start : start + nees.shape[0]] = np.nanmean(nees, axis=1)


def unclipped_truth(sc: Scenario) -> np.ndarray:
    """:func:`system.sample_truth`'s draws, the same streams, without its clipping to 3 std (T, n)."""
    truth = sc.true_params()
    n = truth.shape[-1]
    mean, std = sc.prior_mean()[-n:], sc.prior_std()[-n:]
    _, rngs = trial_rngs(sc.simulation.seed, sc.simulation.trials)
    return mean + std * np.stack([rng.standard_normal(n) for rng in rngs])


def measure(sc: Scenario, truth: Callable[[Scenario], np.ndarray] | None, backend: str) -> dict[str, float]:
    composed = system.compose([sc], None if truth is None else [truth(sc)])
    acc = MetricsAccumulator(
        composed.n_records,
        composed.trials,
        sc.simulation.dt_s,
        composed.params.filter,
        layout=composed.layout,
        pose=composed.pose,
    )
    acc.set_truth(composed.trial.truth)
    curve = NeesCurve(composed.n_records)
    result = simulate.run_system(composed, [acc, curve], backend=backend)
    status = result.status(sc.simulation.dt_s)
    run = acc.run_level()
    per_trial = acc.per_trial(status, result.records_run)
    first = round(1.0 / sc.simulation.dt_s)  # sinks receive every step, whatever log_every
    track = [m["tracking_error_final_m"] for m in per_trial if m["tracking_error_final_m"] is not None]
    return {
        "nees": run["nees_mean"],
        "nees_first_s": float(np.nanmean(curve.mean[:first])),
        "nees_after": float(np.nanmean(curve.mean[first:])),
        "in_band": run["nees_in_band_fraction"],
        "in_band_after": float(np.mean((curve.mean[first:] >= acc.band[0]) & (curve.mean[first:] <= acc.band[1]))),
        "track": float(np.median(track)),
        "failed": sum(s != "ok" for s in status),
        "band": acc.band,
    }


def _prior_scaled(base: Scenario, k: float) -> Scenario:
    prior = base.prior.model_dump()
    for name in ("a", "b", "d", "L1", "L2"):
        prior[name]["std"] *= k
    return base.with_overrides(prior=prior)


def variants(base: Scenario) -> list[tuple[str, Scenario, Callable[[Scenario], np.ndarray] | None]]:
    sampled = base.with_overrides(simulation={"truth": "sampled"})
    true_rates = {"w_rad_s": list(base.plant.w0_rad_s)}
    fixed = sampled.with_overrides(prior=true_rates)
    wide = sampled.with_overrides(prior={"w_std_rad_s": [0.03, 0.03]})

    def walk(var: float) -> dict[str, dict[str, float]]:
        return {"param_noise_var": dict.fromkeys(("a", "b", "d", "L1", "L2"), var)}

    return [
        ("truth fixed (the paper's offsets)", base, None),
        ("sampled truth (clipped to 3 std)", sampled, None),
        ("sampled, not clipped", sampled, unclipped_truth),
        ("sampled, rate prior on the true rates", sampled.with_overrides(prior=true_rates), None),
        ("sampled, no parameter random walk", sampled.with_overrides(filter=walk(0.0)), None),
        ("sampled, prior std / 10", _prior_scaled(sampled, 0.1), None),
        ("sampled, prior std / 10, rate prior true", _prior_scaled(fixed, 0.1), None),
        ("sampled, rate std 0.03 rad/s", wide, None),
        ("sampled, rate true, walk 1e-11", fixed.with_overrides(filter=walk(1e-11)), None),
        ("sampled, rate true, walk 1e-10", fixed.with_overrides(filter=walk(1e-10)), None),
        ("sampled, rate true, walk 1e-9", fixed.with_overrides(filter=walk(1e-9)), None),
        ("sampled, rate true, alpha 0.3", fixed.with_overrides(filter={"alpha": 0.3}), None),
        ("sampled, rate true, kappa 3", fixed.with_overrides(filter={"kappa": 3.0}), None),
        ("sampled, rate true, SR-UKF", fixed.with_overrides(filter={"kind": "srukf"}), None),
        ("sampled, rate true, EKF", fixed.with_overrides(filter={"kind": "ekf"}), None),
        ("sampled, rate true, walk 3e-11", fixed.with_overrides(filter=walk(3e-11)), None),
        ("sampled, rate std 0.03, walk 1e-10", wide.with_overrides(filter=walk(1e-10)), None),
        ("sampled, rate std 0.03, walk 1e-11", wide.with_overrides(filter=walk(1e-11)), None),
        ("sampled, rate true, walk 1e-10, EKF", fixed.with_overrides(filter={**walk(1e-10), "kind": "ekf"}), None),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--config", default="configs/both_sensors.yaml")
    ap.add_argument("--backend", default="jax", choices=("numpy", "jax"))
    ap.add_argument("--only", type=int, nargs="*", help="run these variants only (1-based)")
    args = ap.parse_args()
    base = load_scenario(args.config).with_overrides(simulation={"trials": args.trials, "duration_s": args.duration})
    print(
        f"{'variant':42s} {'NEES':>7s} {'<1 s':>7s} {'>=1 s':>7s} {'in band':>7s} {'>=1 s':>6s} "
        f"{'track [m]':>9s} {'failed':>6s}"
    )
    band = None
    for k, (name, sc, truth) in enumerate(variants(base), start=1):
        if args.only and k not in args.only:
            continue
        r = measure(sc, truth, args.backend)
        band = r["band"]
        print(
            f"{k} {name:40s} {r['nees']:7.2f} {r['nees_first_s']:7.2f} {r['nees_after']:7.2f} "
            f"{r['in_band']:7.2f} {r['in_band_after']:6.2f} {r['track']:9.2e} {r['failed']:6d}",
            flush=True,
        )
    if band is not None:
        print(f"95 % band of the {args.trials}-trial average NEES: {band[0]:.2f} .. {band[1]:.2f}")


if __name__ == "__main__":
    main()
