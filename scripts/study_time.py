"""The run time of the studies' default settings, from a measured fraction of them.

    python scripts/study_time.py [--generations 3]

``robustrack worst-case configs/robustness/both_sensors.yaml --seeds 4 --budget 200`` (the README's
line, 100 s runs) is started for real and stopped with SIGINT after ``--generations`` generations of its
search (10 points x 4 seeds each, one task each in this process); the time per generation is read from
the store's progress. One task of the reference batch (59 of its 233 points x 4 seeds, as the study cuts
it) is then timed alone. Printed: the measured times and the extrapolated totals of worst-case (20
generations + 4 reference tasks) and of ``robustrack sensitivity configs/robustness/both_sensors.yaml``
(Sobol n = 64: 448 points x 4 seeds in 7 tasks of 64 points).
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "configs" / "robustness" / "both_sensors.yaml"
STARTER = (
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    "os.execv(sys.executable, [sys.executable, '-m', 'robustrack', *sys.argv[1:]])"
)


def done(store: Path) -> int:
    import zarr

    try:
        return int(np.sum(zarr.open_group(str(store), mode="r")["point_status"][:] == 1))
    except Exception:
        return 0


def generations(n: int) -> list[float]:
    """Seconds between the store's generations (the first from the store's creation)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "wc"
        cmd = [sys.executable, "-c", STARTER, "worst-case", str(SCENARIO), "--seeds", "4", "--budget", "200"]
        proc = subprocess.Popen([*cmd, "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        store = out / "worst_case.zarr"
        while not (store / ".zmetadata").exists():
            time.sleep(0.05)
        marks = [time.monotonic()]
        while len(marks) <= n:
            if done(store) >= 10 * len(marks):
                marks.append(time.monotonic())
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
    return list(np.diff(marks))


def reference_task() -> float:
    from robustrack.config.scenario import load_scenario
    from robustrack.studies import robust

    sc = load_scenario(SCENARIO)
    plan = robust.worst_case_plan(sc, 200)
    t0 = time.perf_counter()
    robust.evaluate(sc, plan.reference[:59], (robust.DEFAULT_METRIC,), 4)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generations", type=int, default=3)
    args = parser.parse_args()
    gens = generations(args.generations)
    ref = reference_task()
    gen = float(np.median(gens))
    print(f"worst-case generations (10 points x 4 seeds x 100 s): {', '.join(f'{g:.1f}' for g in gens)} s")
    print(f"one reference task (59 points x 4 seeds x 100 s): {ref:.1f} s")
    print(f"worst-case default, extrapolated: 20 x {gen:.1f} + 4 x {ref:.1f} = {20 * gen + 4 * ref:.0f} s")
    print(f"sensitivity default, extrapolated: 7 x {ref * 64 / 59:.1f} = {7 * ref * 64 / 59:.0f} s")


if __name__ == "__main__":
    main()
