"""A sweep's overhead: the same total work as one sweep and as one big batched run, both from the CLI.

    python scripts/bench_sweep.py                      # 64 points x 32 trials x 20 s, numpy
    python scripts/bench_sweep.py --backend jax --points 16 --trials 64

The sweep's points differ only in per-trial numbers (an 8 x 8 grid of
position-sensor noise and L1 prior offset), so robustrack packs them into
large tasks, as one big run would be. Timed, each in a fresh process, wall
time including every start-up (the Dask cluster, the worker processes, JAX):

* ``robustrack sweep`` of the grid on the local Dask cluster (one worker per core);
* ``robustrack run`` of points x trials trials of the same duration and backend
  (numpy with its worker processes, one per core), no log.

Printed: both wall times, microseconds per trial-step, the ratio
sweep/batch (the overhead, issue 12: at most 1.3), the tasks and, on JAX, how
many tasks compiled (more than one second of JAX start-up and compilation)
against how many reused their worker's program.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SWEEP = """
base: {base}
overrides:
  simulation.duration_s: {duration}
trials: {trials}
seed: 1
axes:
  - path: sensors.position.std_m
    range: {{start: 0.01, stop: 0.2, num: {n}, scale: log}}
  - path: prior.L1.offset_pct
    range: {{start: -15, stop: 15, num: {m}}}
"""


def timed(cmd: list[str], cwd: Path) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env={**os.environ})
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{res.stderr}")
    return wall, res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=64, help="points of the sweep (a square grid)")
    ap.add_argument("--trials", type=int, default=32, help="trials per point")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated time [s]")
    ap.add_argument("--backend", default="numpy", choices=["numpy", "jax"])
    args = ap.parse_args()
    n = max(1, round(args.points**0.5))
    m = max(1, args.points // n)
    tmp = Path(tempfile.mkdtemp())
    base = ROOT / "configs" / "both_sensors.yaml"
    (tmp / "bench.yaml").write_text(SWEEP.format(base=base, duration=args.duration, trials=args.trials, n=n, m=m))
    points = n * m
    total = points * args.trials
    steps = round(args.duration / 0.01)
    cli = [sys.executable, "-m", "robustrack"]
    sweep_s, sweep_res = timed([*cli, "sweep", "bench.yaml", "--out", "bench.zarr", "--backend", args.backend], tmp)
    run_s, res = timed(
        [
            *cli,
            "run",
            str(base),
            "--trials",
            str(total),
            "--duration",
            str(args.duration),
            "--backend",
            args.backend,
            "--no-log",
            "--json",
        ],
        tmp,
    )
    code = (
        "import json, sys, xarray as xr; ds = xr.open_zarr(sys.argv[1]);"
        "print(json.dumps({'done': int((ds.point_status.values > 0).sum()),"
        " 'wall': float(ds.point_wall_time_s.sum())}))"
    )
    store = json.loads(
        subprocess.run(
            [sys.executable, "-c", code, str(tmp / "bench.zarr")], capture_output=True, text=True, check=True
        ).stdout
    )
    run_report = json.loads(res.stdout)["run"]
    print(
        f"{points} points x {args.trials} trials x {args.duration:g} s ({steps} steps) on {args.backend}, "
        f"{os.cpu_count()} cores"
    )
    print(f"{'':28s} {'wall [s]':>9s} {'us/trial-step':>14s}")
    print(f"{'sweep (Dask, one store)':28s} {sweep_s:9.2f} {1e6 * sweep_s / (total * steps):14.2f}")
    print(f"{'one batched run':28s} {run_s:9.2f} {1e6 * run_s / (total * steps):14.2f}   ({run_report['device']})")
    print(
        f"overhead ratio sweep / batch: {sweep_s / run_s:.3f} (target <= 1.3); {store['done']} of {points} "
        f"points done; worker time in the store {store['wall']:.1f} s"
    )
    for line in sweep_res.stdout.splitlines():
        if line.startswith("JAX:"):
            print(line)


if __name__ == "__main__":
    main()
