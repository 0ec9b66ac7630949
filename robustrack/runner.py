"""One run of a scenario: simulation, metrics and HDF5 log wired together (no numerics here)."""

from __future__ import annotations

import contextlib
import platform
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from robustrack import __version__, simulate
from robustrack.config import Scenario
from robustrack.log import LogWriter
from robustrack.metrics import MetricsAccumulator, summarise

__all__ = ["execute"]


def execute(
    scenario: Scenario,
    out: Path | None,
    progress: Callable[[int], None] | None = None,
    scenario_source: str = "<default>",
    **run_options: Any,
) -> dict[str, Any]:
    """Run ``scenario``, write its log to ``out`` (None: no log) and return the metrics report.

    The report holds ``per_trial`` metrics, their ``summary`` over trials,
    ``run``-level figures (NEES band, wall time, us per trial-step) and the
    ``status`` of each trial.
    """
    sim = scenario.simulation
    n_records = sim.n_steps + 1
    acc = MetricsAccumulator(n_records, sim.trials, sim.dt_s, scenario.mode == "filter")
    writer = None
    if out is not None:
        writer = LogWriter(
            out,
            n_records=n_records,
            trials=sim.trials,
            dt=sim.dt_s,
            log_every=sim.log_every,
            float32=sim.log_float32,
            attrs={
                "scenario_yaml": scenario.to_yaml(),
                "scenario_source": scenario_source,
                "robustrack_version": __version__,
                "seed": sim.seed,
                "trials": sim.trials,
                "mode": scenario.mode,
                "backend": run_options.get("backend", "numpy"),
            },
        )

    sinks: list[simulate.Sink] = [acc]
    with contextlib.ExitStack() as stack:
        if writer is not None:
            # Leaving the block without finish() (Ctrl-C, an error) removes the partial file.
            sinks.append(stack.enter_context(writer))
        # The accumulator needs the trials' true parameters before the first chunk.
        truth = simulate.sample_truth(scenario)
        acc.set_truth(truth)
        result = simulate.run(scenario, sinks, progress=progress, truth=truth, **run_options)
        status = result.status(sim.dt_s)
        per_trial = acc.per_trial(status)
        steps = sim.n_steps * sim.trials
        run_level = {
            **acc.run_level(),
            "trials": sim.trials,
            "trials_failed": int(np.sum(result.failure != simulate.Failure.OK)),
            "wall_time_s": result.wall_time_s,
            # Excluding JAX's one-off compilation, which is reported beside it.
            "us_per_trial_step": 1e6 * (result.wall_time_s - result.extras.get("compile_s", 0.0)) / max(steps, 1),
            "backend": result.extras.get("backend", "numpy"),
            "device": result.extras.get("device", "cpu") + f" ({platform.machine()})",
            "compile_s": result.extras.get("compile_s", 0.0),
        }
        report = {
            "scenario": scenario_source,
            "mode": scenario.mode,
            "log": str(out) if out is not None else None,
            "summary": summarise(per_trial),
            "run": run_level,
            "per_trial": per_trial,
        }
        if writer is not None:
            writer.finish(
                true_params=result.true_params,
                failure=result.failure,
                failure_step=result.failure_step,
                status=status,
                metrics=report,
            )
        return report
