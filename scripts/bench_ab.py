"""A/B benchmark: this checkout against another commit, runs alternated, in one go.

    python scripts/bench_ab.py --base HEAD~1 --trials 1000 --duration 20 --rounds 3
    python scripts/bench_ab.py --base main --backends numpy --trials 1,1000
    python scripts/bench_ab.py --base main --backends jax --log-every 10   # with an HDF5 log at stride 10

The base commit is checked out into a temporary git worktree; each round runs
``scripts/bench.py --one BACKEND TRIALS DURATION`` of the base and of this
checkout one after the other (alternating which goes first), each in a fresh
process with that checkout first on ``PYTHONPATH``, so both see the same
machine load. Printed: microseconds per trial-step of every run, the median
of each side, and the ratio this/base (below 1: this checkout is faster).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one(checkout: Path, backend: str, trials: int, duration: float, log_every: int = 0) -> float:
    """us per trial-step of one fresh run of ``checkout``'s code (with a log at ``log_every``; 0: none)."""
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    out = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "bench.py"),
            "--one",
            backend,
            str(trials),
            str(duration),
            "--log-every",
            str(log_every),
        ],
        env=env,
        cwd=checkout,  # worker processes put the working directory first on their path
        capture_output=True,
        text=True,
        check=True,
    )
    return float(json.loads(out.stdout.strip().splitlines()[-1])["us_per_trial_step"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="HEAD", help="the commit to compare with (default: HEAD, i.e. uncommitted work)")
    ap.add_argument("--backends", default="numpy,jax")
    ap.add_argument("--trials", default="1000", help="comma-separated trial counts")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--log-every", type=int, default=0, help="an HDF5 log at this stride (0: none)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp()) / "base"
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tmp), args.base], check=True, capture_output=True
    )
    try:
        print(f"base {args.base} ({tmp}) vs this checkout ({ROOT}); us per trial-step, {args.rounds} rounds")
        head = ("backend", "trials", "base runs", "this runs", "base", "this", "ratio")
        print("{:7s} {:>6s} {:>24s} {:>24s} {:>8s} {:>8s} {:>6s}".format(*head))
        for backend in args.backends.split(","):
            for trials in map(int, args.trials.split(",")):
                base, this = [], []
                for r in range(args.rounds):
                    pair = [(tmp, base), (ROOT, this)]
                    for checkout, into in pair if r % 2 == 0 else reversed(pair):
                        into.append(one(checkout, backend, trials, args.duration, args.log_every))
                b, t = statistics.median(base), statistics.median(this)
                print(
                    f"{backend:7s} {trials:6d} {' '.join(f'{v:7.2f}' for v in base):>24s} "
                    f"{' '.join(f'{v:7.2f}' for v in this):>24s} {b:8.2f} {t:8.2f} {t / b:6.3f}",
                    flush=True,
                )
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp)], capture_output=True)


if __name__ == "__main__":
    main()
