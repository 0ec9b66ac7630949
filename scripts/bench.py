"""Benchmark the closed loop (both sensors) on each backend against a filterpy loop, for the paper's arm and 3 links.

    python scripts/bench.py                                # N = 1, 10, 100, 1000; 20 s; numpy and jax
    python scripts/bench.py --trials 1,1000 --duration 100 --log-every 10 --json
    python scripts/bench.py --arms paper                   # the paper's 2-link arm only
    python scripts/bench.py --vs-plain --trials 100,1000,10000 --repeats 2   # JAX beside the plain JAX loop
    python scripts/bench.py --arms paper --ref-trials 0 --trials 1,10,100 --markdown   # scaling-table rows

Arms: ``paper`` (Scenario(), 9 states) and ``three_link`` (configs/three_link.yaml: 14 states, the
pose task); the targets and the filterpy loop are the paper's.

For each backend and trial count N, in a fresh subprocess (so that its peak
memory is its own): wall time, JAX compile time, microseconds per trial-step
(excluding compilation) and peak resident memory. Then the per-trial
reference loop built on filterpy (scripts/filterpy_reference.py; `pip install
'robustrack[bench]'`) for a few trials, its microseconds per trial-step, the
speed-up of each backend over it, the largest difference of the
estimates on identical measurements, and the speed targets (docs/performance.md) as ratios over
that loop (this shared machine's speed varies by 2x between hours; ratios
measured in one run do not). numpy runs use their worker processes (one per
core); their peak memory includes them.

``--vs-plain``: robustrack's JAX backend (``robustrack run`` of the paper's
case, no log) beside the plain JAX loop of the same maths
(scripts/jax_plain_loop.py), both compiled first, then alternated
``--repeats`` times in one process per trial count (the machine's speed
moves within minutes; alternation puts both under the same load): each
one's microseconds per trial-step and robustrack's speed as a fraction of
the plain loop's (>= 1: robustrack is as fast or faster); then XLA's own
count of each compiled program's work per trial-step (flops and bytes
accessed in its loop body: the same on any machine, at any load).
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


ARMS = {"paper": None, "three_link": HERE.parent / "configs" / "three_link.yaml"}


def _module(path: str, flat: str):
    """A module of robustrack by its path in the package's layers, or by its flat name in a commit from before
    them (scripts/bench_ab.py runs this file on another commit's code)."""
    import importlib

    # By the layout of the robustrack on the path (an editable install would find a layer's module for any).
    layered = hasattr(importlib.import_module("robustrack.config"), "__path__")
    return importlib.import_module(path if layered else flat)


def _scenario(trials: int, duration: float, log_every: int = 1, arm: str = "paper"):
    config = _module("robustrack.config.scenario", "robustrack.config")
    Scenario, load_scenario = config.Scenario, config.load_scenario

    base = Scenario() if ARMS[arm] is None else load_scenario(ARMS[arm])
    return base.with_overrides(simulation={"trials": trials, "duration_s": duration, "log_every": log_every})


def one(backend: str, trials: int, duration: float, log_every: int, arm: str = "paper") -> dict:
    """Run once in this process; return the timings (called in a subprocess by main)."""
    execute = _module("robustrack.sim.runner", "robustrack.runner").execute

    sc = _scenario(trials, duration, max(log_every, 1), arm)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.h5" if log_every > 0 else None
        t0 = time.perf_counter()
        report = execute(sc, out, backend=backend)
        wall = time.perf_counter() - t0
        log_mb = out.stat().st_size / 2**20 if out is not None else 0.0
    r = report["run"]
    return {
        "arm": arm,
        "backend": backend,
        "trials": trials,
        "duration_s": duration,
        "wall_s": wall,
        "compile_s": r["compile_s"],
        "us_per_trial_step": r["us_per_trial_step"],
        # This process plus its numpy worker processes (each as large as the largest; they run together).
        "peak_rss_mb": (
            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            + _workers(r["device"]) * resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        )
        / 1024,
        "log_mb": log_mb,
        "device": r["device"],
        "trials_failed": r["trials_failed"],
    }


def _workers(device: str) -> int:
    """Worker processes named in a run's device string ('cpu x 2 processes (x86_64)' -> 2; else 0)."""
    words = device.split()
    return int(words[2]) if len(words) > 3 and words[3].startswith("process") and int(words[2]) > 1 else 0


#: The speed targets (us per trial-step at 1000 trials) and its filterpy loop on the machine it was
#: measured on (1180 us): as ratios over filterpy they carry over to a machine of another speed.
TARGET_FILTERPY_US = 1180.0
TARGET_US = {"jax": 2.0, "numpy": 6.0}


def targets(rows: list[dict], ref: dict) -> list[str]:
    """Lines comparing the measured speed-ups over filterpy with the speed targets as ratios."""
    scale = ref["us_per_trial_step"] / TARGET_FILTERPY_US
    lines = [
        f"filterpy here {ref['us_per_trial_step']:.0f} us vs {TARGET_FILTERPY_US:.0f} us where the targets were set: "
        f"this machine is {scale:.2f}x slower than that one, so the targets scale by {scale:.2f}"
    ]
    for backend, us in TARGET_US.items():
        big = [r for r in rows if r["backend"] == backend and r["trials"] >= 1000 and r["arm"] == "paper"]
        if not big:
            lines.append(f"{backend}: no run of 1000 trials, the size the target is set for")
            continue
        r = min(big, key=lambda r: r["trials"])
        need = TARGET_FILTERPY_US / us
        got = ref["us_per_trial_step"] / r["us_per_trial_step"]
        lines.append(
            f"{backend} at {r['trials']} trials: {got:.0f}x filterpy, target {need:.0f}x ({us:g} us at 1180 us); "
            f"{r['us_per_trial_step']:.2f} us here vs target {us * scale:.2f} us scaled: "
            + ("met" if got >= need else "not met")
        )
    for r in rows:
        if r["trials"] == 1 and r["arm"] == "paper":
            sim_100 = r["us_per_trial_step"] * 1e-6 * 10_000
            lines.append(
                f"{r['backend']}, 1 trial: {sim_100:.2f} s of simulation per 100 s simulated "
                f"(from a {r['duration_s']:g} s run; target < 1 s, {1.0 * scale:.2f} s scaled): "
                + ("met" if sim_100 < scale else "not met")
            )
    return lines


def reference(trials: int, duration: float, backends: list[str]) -> dict:
    """filterpy loop timing and its largest estimate difference against each backend."""
    sys.path.insert(0, str(HERE))
    from filterpy_reference import run_filterpy

    from robustrack.sim import simulate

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


def vs_plain(trials: int, duration: float, repeats: int) -> dict:
    """robustrack's JAX run and the plain loop of the same scenario, alternated ``repeats`` times (this process)."""
    sys.path.insert(0, str(HERE))
    import jax_plain_loop

    from robustrack.sim import backend_costs, backend_jax, runner

    sc = _scenario(trials, duration)
    # Compile (or load) both programs first: the alternated runs time the loops only.
    first = runner.execute(sc, None, backend="jax")["run"]
    plain_first = jax_plain_loop.run(sc)
    # Per trial-step: robustrack's program runs one block of trials, the plain loop's all of them (padded).
    block = backend_costs.block_size(trials, len(backend_jax.setup().devices()))
    per_trial = lambda cost, n: {k: v / n for k, v in cost.items()}  # noqa: E731
    xla_cost = {
        "robustrack": per_trial(backend_jax.program_cost(backend_jax.compiled_programs()[-1]), block),
        "plain": per_trial(plain_first["xla_cost"], plain_first["trials_computed"]),
    }
    ours, plain = [], []
    for i in range(repeats):
        # Each goes first in every other pair (a run can leave the machine warmer or its memory fuller).
        for which in ("ours", "plain") if i % 2 == 0 else ("plain", "ours"):
            if which == "ours":
                ours.append(runner.execute(sc, None, backend="jax")["run"]["us_per_trial_step"])
            else:
                plain.append(jax_plain_loop.run(sc)["us_per_trial_step"])
    return {
        "trials": trials,
        "duration_s": duration,
        "robustrack_us": ours,
        "plain_us": plain,
        # Per pair (the same minutes of the machine), then the median over pairs.
        "ratio": float(np.median([p / o for o, p in zip(ours, plain, strict=True)])),
        # XLA's count of each program's work per trial-step (deterministic, unlike the timings).
        "xla_cost": xla_cost,
        "robustrack_first": {"compile_s": first["compile_s"], "us_per_trial_step": first["us_per_trial_step"]},
        "plain_first": {k: plain_first[k] for k in ("startup_s", "compile_s", "us_per_trial_step")},
    }


def main_vs_plain(args: argparse.Namespace) -> None:
    rows = []
    for n in (int(x) for x in args.trials.split(",")):
        cmd = [sys.executable, __file__, "--vs-plain-one", str(n), str(args.duration), str(args.repeats)]
        res = subprocess.run(cmd, capture_output=True, text=True, check=False, env=os.environ.copy())
        if res.returncode != 0:
            print(res.stderr, file=sys.stderr)
            raise SystemExit(f"benchmark run failed: {' '.join(cmd)}")
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"paper's arm, both sensors, {args.duration:g} s simulated, no log; us per trial-step, alternated in one run")
    print(f"{'trials':>7s}  {'robustrack JAX':>24s}  {'plain JAX loop':>24s}  {'robustrack / plain speed':>24s}")
    for r in rows:
        ours = ", ".join(f"{v:.2f}" for v in r["robustrack_us"])
        plain = ", ".join(f"{v:.2f}" for v in r["plain_us"])
        print(f"{r['trials']:7d}  {ours:>24s}  {plain:>24s}  {r['ratio']:24.2f}")
    print("XLA's cost analysis of each program's loop body, per trial-step (padding trials included):")
    for r in rows:
        c = r["xla_cost"]
        for what in ("flops", "bytes accessed"):
            a, b = c["robustrack"][what], c["plain"][what]
            print(f"{r['trials']:7d}  {what:>14s}: robustrack {a:.5g}, plain {b:.5g}, robustrack / plain {a / b:.4f}")


def print_markdown(rows: list[dict], log_every: int) -> None:
    """The runs as Markdown table rows (docs/performance.md's scaling table)."""
    log = f"every {log_every}" if log_every else "none"
    print("| arm | backend | trials | simulated [s] | log | wall [s] | compile [s] | us/trial-step | peak RSS [MB] |")
    print("| --- | --- | ---: | ---: | --- | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(
            f"| {r['arm']} | {r['backend']} | {r['trials']:,} | {r['duration_s']:g} | {log} | {r['wall_s']:.1f} | "
            f"{r['compile_s']:.1f} | {r['us_per_trial_step']:.2f} | {r['peak_rss_mb']:.0f} |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", default="1,10,100,1000", help="comma-separated trial counts")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated time per run [s]")
    ap.add_argument("--backends", default="numpy,jax")
    ap.add_argument("--log-every", type=int, default=0, help="also write an HDF5 log at this stride (0: none)")
    ap.add_argument("--ref-trials", type=int, default=2, help="trials of the filterpy reference loop (0: skip)")
    ap.add_argument("--ref-duration", type=float, default=None, help="its simulated time [s] (default --duration)")
    ap.add_argument("--arms", default="paper,three_link", help="comma-separated: paper, three_link")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ap.add_argument("--markdown", action="store_true", help="print the runs as the rows of a Markdown table")
    ap.add_argument("--vs-plain", action="store_true", help="JAX beside the plain JAX loop (see above)")
    ap.add_argument("--repeats", type=int, default=2, help="--vs-plain: alternated runs of each")
    ap.add_argument("--vs-plain-one", nargs=3, metavar=("TRIALS", "DURATION", "REPEATS"), help=argparse.SUPPRESS)
    ap.add_argument("--one", nargs=3, metavar=("BACKEND", "TRIALS", "DURATION"), help=argparse.SUPPRESS)
    ap.add_argument("--arm", default="paper", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.vs_plain_one:
        print(json.dumps(vs_plain(int(args.vs_plain_one[0]), float(args.vs_plain_one[1]), int(args.vs_plain_one[2]))))
        return
    if args.vs_plain:
        main_vs_plain(args)
        return
    if args.one:
        print(json.dumps(one(args.one[0], int(args.one[1]), float(args.one[2]), args.log_every, args.arm)))
        return
    arms = [a for a in args.arms.split(",") if a]
    unknown = [a for a in arms if a not in ARMS]
    if unknown:
        raise SystemExit(f"--arms: unknown {', '.join(unknown)}; use {', '.join(ARMS)}")
    backends = [b for b in args.backends.split(",") if b]
    if "jax" in backends:
        import importlib.util

        if importlib.util.find_spec("jax") is None:
            print("jax not installed (pip install 'robustrack[jax]'): skipping the jax backend", file=sys.stderr)
            backends.remove("jax")
    rows = []
    for arm, backend in ((a, b) for a in arms for b in backends):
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
                "--arm",
                arm,
            ]
            res = subprocess.run(cmd, capture_output=True, text=True, check=False, env=os.environ.copy())
            if res.returncode != 0:
                print(res.stderr, file=sys.stderr)
                raise SystemExit(f"benchmark run failed: {' '.join(cmd)}")
            rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
            if not args.json:
                r = rows[-1]
                print(
                    f"  {arm:10s} {backend:5s} N={n:5d}: {r['us_per_trial_step']:8.2f} us/trial-step", file=sys.stderr
                )
    ref = None
    if args.ref_trials > 0 and not args.markdown:  # the Markdown rows have no column for it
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
            if r["arm"] == "paper":  # the reference loop is the paper's arm
                r["speedup_vs_filterpy"] = ref["us_per_trial_step"] / r["us_per_trial_step"]
        result["targets"] = targets(rows, ref)
    if args.json:
        print(json.dumps(result, indent=2))
        return
    if args.markdown:
        print_markdown(rows, args.log_every)
        return
    print(
        f"machine: {machine['machine']}, {machine['cpus']} CPUs, Python {machine['python']}, numpy {machine['numpy']}"
    )
    print(
        f"both sensors, dt 0.01 s, {args.duration:g} s simulated"
        + (f", HDF5 log every {args.log_every} steps" if args.log_every else ", no log")
    )
    head = (
        f"{'arm':10s} {'backend':8s} {'trials':>6s} {'wall [s]':>9s} {'compile [s]':>11s} {'us/trial-step':>13s} "
        f"{'peak RSS [MB]':>13s} {'log [MB]':>9s} {'x filterpy':>10s}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        sp = f"{r['speedup_vs_filterpy']:10.0f}" if "speedup_vs_filterpy" in r else f"{'-':>10s}"
        print(
            f"{r['arm']:10s} {r['backend']:8s} {r['trials']:6d} {r['wall_s']:9.2f} {r['compile_s']:11.2f} "
            f"{r['us_per_trial_step']:13.2f} {r['peak_rss_mb']:13.0f} {r['log_mb']:9.1f} {sp}"
        )
    if ref is not None:
        print(
            f"{'paper':10s} filterpy {ref['trials']:6d} {ref['wall_s']:9.2f} {'-':>11s} "
            f"{ref['us_per_trial_step']:13.2f}"
            f"   (per-trial loop, {ref['duration_s']:g} s)"
        )
        for b, d in ref["max_abs_diff"].items():
            print(f"largest |estimate difference| {b} vs filterpy on identical measurements: {d:.2e}")
        print("speed targets (docs/performance.md), as ratios over the filterpy loop measured in this run:")
        for line in result["targets"]:
            print(f"  {line}")


if __name__ == "__main__":
    main()
