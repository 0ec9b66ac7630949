"""The error of a sweep's time-left estimate: rich's own (before issue 19) and robustrack.sim.eta's (after).

    python scripts/eta_error.py [--workers 2] [--duration 30] [--trials 32] [--task-trials N] [--repeat 1]

Runs configs/sweeps/noise.yaml (the paper's three sensor groups x 5 noise levels = 15 points) shortened to
``--duration`` seconds, by default as robustrack cuts it into tasks (4 tasks of 80 to 160 trials on 2
workers: the case of issue 19), or ``--task-trials 16 --trials 16`` (one point a task), or with
``--one-group`` 15 noise levels of the both-sensor group (tasks of equal cost), on a local Dask cluster,
feeding every progress update of robustrack.studies.sweep.run_sweep both to a rich progress task (its
TimeRemainingColumn's estimate, ``task.time_remaining``) and to robustrack.sim.eta.ScheduleEta (the bars'
estimate now, as the CLI feeds it). At the first update with at least 1/3 and 2/3 of the
points done it prints both estimates beside the time the sweep then actually took to finish.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rich.progress import Progress

from robustrack.sim.eta import ScheduleEta
from robustrack.sim.executor import dask_executor
from robustrack.studies import sweep

ROOT = Path(__file__).resolve().parents[1]
SWEEP = """
base: {base}
overrides:
  simulation.duration_s: {duration}
trials: {trials}
seed: 2026
task_trials: {task_trials}
axes:
  - name: noise_scale
    values: [0.25, 0.5, 1.0, 2.0, 4.0]
    paths:
      sensors.position.std_m: 0.05
      sensors.joint.std_rad: 0.01
{groups}"""
GROUPS = """  - name: sensor_group
    values: [both, position_only, joint_only]
    paths:
      sensors.joint.enabled: [true, false, true]
      sensors.position.enabled: [true, true, false]
"""
#: --one-group: 15 noise levels of the both-sensor group, tasks of equal cost.
ONE_GROUP = ("[0.25, 0.5, 1.0, 2.0, 4.0]", "[0.25, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0, 5.6, 8, 11, 16, 22, 32]")


Row = tuple[str, float, float | None, float | None]


def measure(workers: int, duration: float, trials: int, task_trials: int, one_group: bool = False) -> list[Row]:
    """Per third: (points done, actual time left [s], rich's estimate [s], Eta's estimate [s])."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "eta.yaml"
        path.write_text(
            SWEEP.format(
                base=ROOT / "configs" / "both_sensors.yaml",
                duration=duration,
                trials=trials,
                task_trials=task_trials,
                groups="" if one_group else GROUPS,
            ).replace(*ONE_GROUP if one_group else ("", ""))
        )
        resolved = sweep.load_sweep(path)
        bar = Progress(disable=True)
        task = bar.add_task("eta", total=resolved.trial_steps)
        state: dict[str, ScheduleEta] = {}
        seen: list[tuple[float, int, float | None, float | None]] = []

        def on_progress(prog: sweep.SweepProgress) -> None:  # as the CLI's bar does
            bar.update(task, completed=prog.trial_steps_done)
            if "eta" not in state:
                state["eta"] = ScheduleEta([(0, n) for n in prog.task_steps], workers)
                state["eta"].begin()
            state["eta"].sync(prog.finished)
            seen.append((time.monotonic(), prog.points_done, bar.tasks[0].time_remaining, state["eta"].remaining()))

        with dask_executor(None, None, workers) as dask:
            sweep.run_sweep(resolved, Path(tmp) / "s.zarr", dask.executor, progress=on_progress, workers=dask.workers)
        end = time.monotonic()
        total = len(resolved.points)
    rows = []
    for frac in (1 / 3, 2 / 3):
        t, done, before, after = next(s for s in seen if s[1] >= frac * total)
        rows.append((f"{done}/{total}", end - t, before, after))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--duration", type=float, default=30.0, help="simulation.duration_s [s]")
    parser.add_argument("--trials", type=int, default=32, help="trials per point")
    parser.add_argument("--task-trials", type=int, default=1024, help="most trials in a task")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--one-group", action="store_true", help="15 noise levels of one sensor group")
    args = parser.parse_args()
    print("points  actual left [s]  rich (before) [s]  robustrack.sim.eta (after) [s]")
    for _ in range(args.repeat):
        for done, actual, before, after in measure(
            args.workers, args.duration, args.trials, args.task_trials, args.one_group
        ):
            b = "-" if before is None else f"{before:.1f}"
            a = "-" if after is None else f"{after:.1f}"
            print(f"{done:>6}  {actual:15.1f}  {b:>17}  {a:>26}")


if __name__ == "__main__":
    main()
