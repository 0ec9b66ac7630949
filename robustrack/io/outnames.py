"""Default output names: where a command writes when no ``--out`` is given, chosen so that no two scenarios collide.

The rule (README, "Where outputs go"): a scenario file under a folder named
``configs`` (the shipped scenarios) writes under ``results/``, at the same
place relative to it (``configs/robustness/both_sensors.yaml`` ->
``results/robustness/both_sensors.h5``); any other scenario file writes
beside itself (``results/x_worst_case/worst.yaml`` -> ``.../worst.h5``,
``p7.yaml`` -> ``p7.h5``); no file (the paper's default scenario) writes
``results/paper.h5`` and ``results/gain.yaml``. Two scenario files give two
names unless they are the same file. Pure functions of the path: nothing here
looks at the disk.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["REPRODUCTION", "RESULTS", "gain_path", "log_path", "stem_place", "study_path"]

RESULTS = Path("results")
#: ``reproduce``'s folder: its logs, gain, figures and report, apart from every run's default outputs.
REPRODUCTION = RESULTS / "reproduction"
#: The folder name whose scenarios write under RESULTS instead of beside themselves.
CONFIGS = "configs"


def stem_place(scenario: Path) -> Path:
    """The scenario's output stem: ``results/<path under configs>`` without suffix, else the file's own, beside it."""
    scenario = Path(scenario)
    parts = scenario.parts
    # The nearest folder named configs: its subfolders are kept, so configs/a/x.yaml and configs/x.yaml differ.
    inside = [i for i, p in enumerate(parts[:-1]) if p == CONFIGS]
    if inside:
        rel = Path(*parts[inside[-1] + 1 :])
        return RESULTS / rel.with_suffix("")
    return scenario.with_suffix("")


def log_path(scenario: Path | None) -> Path:
    """``run``'s default HDF5 log: results/paper.h5 for the default scenario, else :func:`stem_place` + .h5."""
    if scenario is None:
        return RESULTS / "paper.h5"
    stem = stem_place(scenario)
    return stem.with_name(stem.name + ".h5")


def gain_path(scenario: Path | None, check: str | None = None) -> Path:
    """``synth-gain``'s default gain file: the paper's names for no scenario, else prefixed with the scenario's name.

    No scenario: results/gain.yaml, with ``--check paper`` results/paper_gain.yaml, with ``--check G.yaml``
    results/G_check.yaml (the names README and reproduce use). A scenario file S: the same names with
    ``S_`` in front, in :func:`stem_place`'s folder (configs/three_link.yaml -> results/three_link_gain.yaml).
    """
    name = "gain.yaml" if check is None else "paper_gain.yaml" if check == "paper" else f"{Path(check).stem}_check.yaml"
    if scenario is None:
        return RESULTS / name
    stem = stem_place(scenario)
    return stem.with_name(f"{stem.name}_{name}")


def study_path(file: Path, suffix: str) -> Path:
    """A sweep's store or a study's folder: :func:`stem_place` + ``suffix``.

    configs/sweeps/noise.yaml with ".zarr" -> results/sweeps/noise.zarr; configs/robustness/both_sensors.yaml
    with "_worst_case" -> results/robustness/both_sensors_worst_case; mine/noise.yaml -> mine/noise.zarr.
    """
    stem = stem_place(file)
    return stem.with_name(stem.name + suffix)
