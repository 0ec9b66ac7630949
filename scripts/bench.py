"""Benchmark the closed loop (both sensors, the paper's scenario) on each backend against a filterpy loop.

    python scripts/bench.py                                # N = 1, 10, 100, 1000; 20 s; numpy and jax
    python scripts/bench.py --trials 1,1000 --duration 100 --log-every 10 --json

For each backend and trial count N, in a fresh subprocess (so that its peak
memory is its own): wall time, JAX compile time, microseconds per trial-step
(excluding compilation) and peak resident memory. Then the per-trial
reference loop built on filterpy (scripts/filterpy_reference.py; `pip install
'robustrack[bench]'`) for a few trials, its microseconds per trial-step, the
speed-up of each backend over it, and the largest difference of the
estimates on identical measurements.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _scenario(trials: int, duration: float, log_every: int = 1):
    from robustrack.config import Scenario

    return Scenario().with_overrides(simulation={"trials": trials, "duration_s": duration, "log_every": log_every})


def one(backend: str, trials: int, duration: float, log_every: int) -> dict:
    """Run once in this process; return the timings (called in a subprocess by main)."""
    from robustrack.runner import execute

    sc = _scenario(trials, duration, max(log_every, 1))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.h5" if log_every > 0 else None
        t0 = time.perf_counter()
        report = execute(sc, out, backend=backend)
        wall = time.perf_counter() - t0
        log_mb = out.stat().st_size / 2**20 if out is not None else 0.0
    r = report["run"]
    return {
        "backend": backend,
        "trials": trials,
        "duration_s": duration,
        "wall_s": wall,
        "compile_s": r["compile_s"],
        "us_per_trial_step": r["us_per_trial_step"],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "log_mb": log_mb,
        "device": r["device"],
        "trials_failed": r["trials_failed"],
    }


def reference(trials: int, duration: float, backends: list[str]) -> dict:
    """filterpy loop timing and its largest estimate difference against each backend."""
    sys.path.insert(0, str(HERE))
    from filterpy_reference import run_filterpy

    from robustrack import simulate

    sc = _scenario(trials, duration)
    t0 = time.perf_counter()
    refs = [run_filterpy(sc, k) for k in range(trials)]
    wall = time.perf_counter() - t0
    out = {
        "trials": trials,
        "duration_s": duration,
        "wall_s": wall,
        "us_per_trial_step": 1e6 * wall / (trials * sc.simulation.n_steps),
        "max_abs_diff": {},
    }
    for backend in backends:
        chunks: list[np.ndarray] = []
        simulate.run(sc, [lambda start, c, chunks=chunks: chunks.append(c["x_hat"])], backend=backend)
        ours = np.concatenate(chunks)
        out["max_abs_diff"][backend] = float(max(np.abs(ours[:, k] - refs[k]["x_hat"]).max() for k in range(trials)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", default="1,10,100,1000", help="comma-separated trial counts")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated time per run [s]")
    ap.add_argument("--backends", default="numpy,jax")
    ap.add_argument("--log-every", type=int, default=0, help="also write an HDF5 log at this stride (0: none)")
    ap.add_argument("--ref-trials", type=int, default=2, help="trials of the filterpy reference loop (0: skip)")
    ap.add_argument("--ref-duration", type=float, default=None, help="its simulated time [s] (default --duration)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ap.add_argument("--one", nargs=3, metavar=("BACKEND", "TRIALS", "DURATION"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(args.one[0], int(args.one[1]), float(args.one[2]), args.log_every)))
        return
    backends = [b for b in args.backends.split(",") if b]
    if "jax" in backends:
        import importlib.util

        if importlib.util.find_spec("jax") is None:
            print("jax not installed (pip install 'robustrack[jax]'): skipping the jax backend", file=sys.stderr)
            backends.remove("jax")
    rows = []
    for backend in backends:
        for n in (int(x) for x in args.trials.split(",")):
            cmd = [
                sys.executable,
                __file__,
                "--one",
                backend,
                str(n),
                str(args.duration),
                "--log-every",
                str(args.log_every),
            ]
            res = subprocess.run(cmd, capture_output=True, text=True, check=False, env=os.environ.copy())
            if res.returncode != 0:
                print(res.stderr, file=sys.stderr)
                raise SystemExit(f"benchmark run failed: {' '.join(cmd)}")
            rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
            if not args.json:
                r = rows[-1]
                print(f"  {backend:5s} N={n:5d}: {r['us_per_trial_step']:8.2f} us/trial-step", file=sys.stderr)
    ref = None
    if args.ref_trials > 0:
        import importlib.util

        if importlib.util.find_spec("filterpy") is None:
            print("filterpy not installed (pip install 'robustrack[bench]'): no reference loop", file=sys.stderr)
        else:
            ref = reference(args.ref_trials, args.ref_duration or args.duration, backends)
    machine = {
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    result = {"machine": machine, "runs": rows, "filterpy_reference": ref}
    if ref is not None:
        for r in rows:
            r["speedup_vs_filterpy"] = ref["us_per_trial_step"] / r["us_per_trial_step"]
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(
        f"machine: {machine['machine']}, {machine['cpus']} CPUs, Python {machine['python']}, numpy {machine['numpy']}"
    )
    print(
        f"both sensors, dt 0.01 s, {args.duration:g} s simulated"
        + (f", HDF5 log every {args.log_every} steps" if args.log_every else ", no log")
    )
    head = (
        f"{'backend':8s} {'trials':>6s} {'wall [s]':>9s} {'compile [s]':>11s} {'us/trial-step':>13s} "
        f"{'peak RSS [MB]':>13s} {'log [MB]':>9s} {'x filterpy':>10s}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        sp = f"{r['speedup_vs_filterpy']:10.0f}" if "speedup_vs_filterpy" in r else f"{'-':>10s}"
        print(
            f"{r['backend']:8s} {r['trials']:6d} {r['wall_s']:9.2f} {r['compile_s']:11.2f} "
            f"{r['us_per_trial_step']:13.2f} {r['peak_rss_mb']:13.0f} {r['log_mb']:9.1f} {sp}"
        )
    if ref is not None:
        print(
            f"filterpy  {ref['trials']:6d} {ref['wall_s']:9.2f} {'-':>11s} {ref['us_per_trial_step']:13.2f}"
            f"   (per-trial loop, {ref['duration_s']:g} s)"
        )
        for b, d in ref["max_abs_diff"].items():
            print(f"largest |estimate difference| {b} vs filterpy on identical measurements: {d:.2e}")


if __name__ == "__main__":
    main()
