"""robustrack sweep: designs, seeds, the store, resumption, Dask workers, and a point equal to its own run."""

from __future__ import annotations

import json
import random
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import Executor, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import CLI_DEFAULT_SIGINT, cli

from robustrack.config.scenario import Scenario, ScenarioError, load_scenario
from robustrack.core import interrupt
from robustrack.io.store import StoreError
from robustrack.sim.runner import execute
from robustrack.studies import sweep

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]

SMALL = """
base: {base}
overrides:
  simulation.duration_s: 1.5
trials: 5
seed: 11
task_trial_steps: 1000
axes:
  - path: sensors.position.std_m
    values: [0.02, 0.08]
  - name: sensor_group
    values: [both, position_only, joint_only]
    paths:
      sensors.joint.enabled: [true, false, true]
      sensors.position.enabled: [true, true, false]
"""


def _write(tmp: Path, text: str, name: str = "s.yaml") -> Path:
    path = tmp / name
    path.write_text(text.replace("{base}", str(ROOT / "configs" / "both_sensors.yaml")))
    return path


@pytest.fixture
def small(tmp_path: Path) -> sweep.ResolvedSweep:
    return sweep.load_sweep(_write(tmp_path, SMALL))


class ShuffledExecutor(Executor):
    """Runs tasks in threads with random delays: they finish in an order unrelated to their submission."""

    def __init__(self, seed: int, threads: int = 3) -> None:
        self.inner = ThreadPoolExecutor(threads)
        self.rng = random.Random(seed)
        self.submitted = 0

    def submit(self, fn: Any, /, *args: Any, **kwargs: Any) -> Any:
        self.submitted += 1
        delay = self.rng.uniform(0.0, 0.2)
        return self.inner.submit(lambda: (time.sleep(delay), fn(*args, **kwargs))[1])

    def shutdown(self, wait: bool = True, **kw: Any) -> None:
        self.inner.shutdown(wait=wait)


#: Variables that hold timings, not results.
TIMINGS = ("point_wall_time_s",)


def assert_same_results(a: Any, b: Any) -> None:
    assert set(a.data_vars) == set(b.data_vars)
    for name in a.data_vars:
        if name in TIMINGS:
            continue
        va, vb = np.asarray(a[name].values), np.asarray(b[name].values)
        if va.dtype.kind == "f":
            np.testing.assert_array_equal(va, vb, err_msg=name)
        else:
            assert va.tolist() == vb.tolist(), name
    for name in a.coords:
        assert np.asarray(a[name].values).tolist() == np.asarray(b[name].values).tolist(), name


# --- the sweep file ---------------------------------------------------------------------------------------


def test_grid_points_scenarios_and_seeds(small: sweep.ResolvedSweep) -> None:
    assert len(small.points) == 6
    assert [p.coords["sensor_group"] for p in small.points[:3]] == ["both", "position_only", "joint_only"]
    p = small.points[4]  # std 0.08, position only
    assert p.coords == {"sensors.position.std_m": 0.08, "sensor_group": "position_only"}
    assert p.scenario.sensors.position.std_m == 0.08 and not p.scenario.sensors.joint.enabled
    assert p.scenario.simulation.trials == 5 and p.scenario.simulation.duration_s == 1.5
    # Seeds: SeedSequence(11).spawn(6)[i], as 62-bit integers, recorded per point.
    expected = [int(c.generate_state(1, np.uint64)[0] >> np.uint64(2)) for c in np.random.SeedSequence(11).spawn(6)]
    assert [q.seed for q in small.points] == expected == [q.scenario.simulation.seed for q in small.points]


@pytest.mark.parametrize("design", ["sobol", "lhs", "random"])
def test_sampled_designs_cover_the_ranges(design: str, tmp_path: Path) -> None:
    text = f"""
design: {design}
points: 16
trials: 1
axes:
  - path: sensors.position.std_m
    range: {{start: 0.01, stop: 0.2, scale: log}}
  - path: prior.L1.offset_pct
    range: {{start: -20, stop: 20}}
  - path: sensors.joint.enabled
    values: [true, false]
"""
    r = sweep.load_sweep(_write(tmp_path, text))
    assert len(r.points) == 32  # 16 samples for each value of the listed axis
    std = np.array([p.coords["sensors.position.std_m"] for p in r.points[:16]])
    off = np.array([p.coords["prior.L1.offset_pct"] for p in r.points[:16]])
    assert std.min() >= 0.01 and std.max() <= 0.2 and off.min() >= -20 and off.max() <= 20
    # The samples spread over the range: log-uniform std has its median near the geometric mean.
    assert 0.02 < np.median(std) < 0.1 and np.ptp(off) > 20
    # The prior's offset replaced its absolute estimate: the scenario resolves it against the truth.
    p = r.points[0]
    assert p.scenario.prior.L1.estimate is None
    assert p.scenario.prior_mean()[7] == pytest.approx(0.5 * (1 + p.coords["prior.L1.offset_pct"] / 100))
    if design == "lhs":  # one sample in each of the 16 strata of each range
        strata = np.floor((off + 20) / 40 * 16).astype(int)
        assert sorted(strata) == list(range(16))
    again = sweep.load_sweep(_write(tmp_path, text, "again.yaml"))
    assert [p.coords for p in again.points] == [p.coords for p in r.points]  # the seed fixes the design


def test_zip_design_and_multiplier_paths(tmp_path: Path) -> None:
    text = """
design: zip
trials: 1
axes:
  - name: noise_scale
    values: [0.5, 1, 2]
    paths: {sensors.position.std_m: 0.05, sensors.joint.std_rad: 0.01}
  - path: sensors.position.rate_hz
    values: [100, 50, 25]
"""
    r = sweep.load_sweep(_write(tmp_path, text))
    assert len(r.points) == 3
    last = r.points[2].scenario.sensors
    assert (last.position.std_m, last.joint.std_rad, last.position.rate_hz) == pytest.approx((0.1, 0.02, 25))


BAD_SWEEPS = {
    "misspelt path": ("axes: [{path: sensors.positon.std_m, values: [1]}]", "axes.0.path", "no field 'positon'"),
    "path into a number": ("axes: [{path: sensors.position.std_m.x, values: [1]}]", "axes.0.path", "std_m"),
    "no values": ("axes: [{path: simulation.seed}]", "axes.0", "exactly one of 'values' or 'range'"),
    "zip lengths": (
        "design: zip\naxes: [{path: simulation.seed, values: [1, 2]}, {path: plant.m1_kg, values: [1]}]",
        "",
        "equal length",
    ),
    "sobol without points": ("design: sobol\naxes: [{path: plant.m1_kg, range: {start: 1, stop: 2}}]", "", "points"),
    "bad point": (
        "axes: [{path: sensors.joint.rate_hz, values: [100, 30]}]",
        "point 1 (sensors.joint.rate_hz = 30)",
        "does not divide",
    ),
    "unknown key": ("axis: []\naxes: [{path: plant.m1_kg, values: [1]}]", "axis", "unknown field"),
    "log range not positive": (
        "axes: [{path: prior.a.offset_pct, range: {start: -1, stop: 2, scale: log}}]",
        "axes.0.range",
        "start > 0",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_SWEEPS))
def test_bad_sweep_file_names_the_axis_or_point(case: str, tmp_path: Path) -> None:
    text, where, reason = BAD_SWEEPS[case]
    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        sweep.load_sweep(path)
    msg = str(info.value)
    assert str(path) in msg and reason in msg and where in msg, msg
    res = cli("sweep", str(path), "--out", str(tmp_path / "o.zarr"))
    assert res.returncode == 2 and "Traceback" not in res.stderr and reason in res.stderr, res.stderr
    assert not (tmp_path / "o.zarr").exists()


def test_points_of_one_batch_key_share_tasks_of_bounded_size(tmp_path: Path) -> None:
    text = SMALL.replace("values: [0.02, 0.08]", "values: [0.02, 0.05, 0.08]").replace("1000", "1200")
    r = sweep.load_sweep(_write(tmp_path, text))
    tasks = sweep.make_tasks(r, list(range(9)))
    # 150 steps per trial, 1200 trial-steps per task: at most 8 trials a task. The 3 sensor groups are 3 batch
    # keys of 15 trials each, cut into 2 tasks of 8 and 7 trials: a point straddles them.
    assert all(t.trial_steps <= 1200 for t in tasks) and len(tasks) == 6
    covered = sorted(b for t in tasks for b in t.blocks)
    per_point = {i: sum(b - a for p, a, b in covered if p == i) for i in range(9)}
    assert per_point == dict.fromkeys(range(9), 5)
    mixed = [t for t in tasks if len({p for p, _, _ in t.blocks}) > 1]
    assert mixed, "points with the same batch key should share tasks"
    for t in mixed:  # a task's points differ only in per-trial numbers
        assert len({r.points[p].coords["sensor_group"] for p, _, _ in t.blocks}) == 1
    # Six tasks already give two workers two each; 64 workers would want more, but not below 64 trials a task.
    assert len(sweep.make_tasks(r, list(range(9)), workers=2)) == 6
    assert len(sweep.make_tasks(r, list(range(9)), workers=64)) == 6


# --- running, the store -----------------------------------------------------------------------------------


def test_a_point_equals_robustrack_run_of_its_scenario(small: sweep.ResolvedSweep, tmp_path: Path) -> None:
    with ThreadPoolExecutor(2) as ex:
        sweep.run_sweep(small, tmp_path / "s.zarr", ex)
    ds = sweep.open_store(tmp_path / "s.zarr")
    k = 4
    # The point's scenario, as 'robustrack sweep FILE --point 4' prints it, run alone.
    sc = sweep.point_scenario(small.source, k)
    assert sc.simulation.seed == int(ds["seed"].values[k])
    report = execute(sc, None)
    for trial, m in enumerate(report["per_trial"]):
        for name in ("tracking_error_final_m", "torque_max_Nm", "nees_mean"):
            assert ds[name].values[k, trial] == m[name], name  # bit-identical on numpy
        assert ds["param_error_final_L1"].values[k, trial] == m["param_error_final"]["L1"]
    # The same from the store alone (the sweep file could be gone).
    assert sweep.point_scenario(tmp_path / "s.zarr", k) == sc


COMMON = """
overrides:
  simulation.duration_s: 1.5
  uncertainty:
    parameters: {a: {pct: 10}, L1_m: {pct: 10}}
    at: {a: 0.6225, L1_m: 0.5}
trials: 3
seed: 7
seeds: common
axes:
  - path: uncertainty.at.a
    values: [0.57, 0.6225, 0.68]
"""


def test_common_seeds_over_the_uncertainty_box_give_each_point_its_own_run(tmp_path: Path) -> None:
    """seeds: common, an axis over uncertainty.at: every point the trial seeds 7, 8, 9, and each point's numbers
    those of robustrack run on its scenario (the paper's plant with a set to the point's value)."""
    resolved = sweep.load_sweep(_write(tmp_path, COMMON))
    with ThreadPoolExecutor(2) as ex:
        sweep.run_sweep(resolved, tmp_path / "c.zarr", ex)
    ds = sweep.open_store(tmp_path / "c.zarr")
    assert list(ds["seed"].values) == [7, 7, 7]
    runs = []
    for k, a in enumerate((0.57, 0.6225, 0.68)):
        sc = Scenario().with_overrides(
            simulation={"duration_s": 1.5, "trials": 3, "seed": 7},
            uncertainty={"parameters": {"a": {"pct": 10}, "L1_m": {"pct": 10}}, "at": {"a": a, "L1_m": 0.5}},
        )
        assert sc.true_params()[0] == a
        runs.append(execute(sc, None)["per_trial"])
        for trial, m in enumerate(runs[-1]):
            for name in ("tracking_error_final_m", "torque_max_Nm", "nees_mean"):
                assert ds[name].values[k, trial] == m[name], (k, name)  # bit-identical on numpy
    # The same noise at every point: the points differ by a alone (per-point seeds would differ by far more).
    assert runs[0][0]["tracking_error_final_m"] != runs[2][0]["tracking_error_final_m"]
    per_point = sweep.load_sweep(_write(tmp_path, COMMON.replace("seeds: common", "seeds: per_point"), "p.yaml"))
    assert len({p.seed for p in per_point.points}) == 3 and per_point.fingerprint != resolved.fingerprint


def test_a_common_seed_sweep_over_the_3_link_box_gives_each_point_its_own_run(tmp_path: Path) -> None:
    """The same for the 3-link arm in its own names: an axis over uncertainty.at.L2_m of
    configs/robustness/three_link.yaml, each point's numbers those of robustrack run with that point's truth."""
    study = ROOT / "configs" / "robustness" / "three_link.yaml"
    nominal = {"m1_kg": 1.0, "m2_kg": 0.8, "m3_kg": 0.5, "L1_m": 0.5, "L2_m": 0.4, "L3_m": 0.25}
    text = (
        f"base: {study}\noverrides:\n  simulation.duration_s: 0.3\n  uncertainty.at: {nominal}\n"
        "trials: 2\nseed: 4\nseeds: common\naxes:\n  - path: uncertainty.at.L2_m\n    values: [0.37, 0.43]\n"
    )
    resolved = sweep.load_sweep(_write(tmp_path, text))
    with ThreadPoolExecutor(2) as ex:
        sweep.run_sweep(resolved, tmp_path / "t.zarr", ex)
    ds = sweep.open_store(tmp_path / "t.zarr")
    assert list(ds["param"].values) == ["a1", "b2", "a2", "b3", "a3", "L1", "L2", "L3"]
    for k, L2 in enumerate((0.37, 0.43)):
        sc = load_scenario(study).with_overrides(
            simulation={"duration_s": 0.3, "trials": 2, "seed": 4}, uncertainty={"at": {**nominal, "L2_m": L2}}
        )
        assert np.array_equal(ds["true_params"].values[k, 0], sc.true_params()) and sc.true_params()[6] == L2
        for trial, m in enumerate(execute(sc, None)["per_trial"]):
            for name in ("tracking_error_final_m", "torque_max_Nm", "nees_mean"):
                assert ds[name].values[k, trial] == m[name], (k, name)


def test_a_per_point_sweep_keeps_the_fingerprint_it_had_before_seeds_existed(tmp_path: Path) -> None:
    """Stores written before the 'seeds' option resume: the fingerprint (of the paper's Scenario() as base) is
    the one robustrack computed then. A change to the scenario's fields changes it too, and so refuses those
    stores: update it only for a change that means to."""
    text = "trials: 2\nseed: 3\naxes:\n  - path: sensors.position.std_m\n    values: [0.02, 0.08]\n"
    before = "d283528ea9be9453daff97651d4f0b018fe483232acfad04b5805151986ef4f3"
    assert sweep.load_sweep(_write(tmp_path, text)).fingerprint == before
    assert sweep.load_sweep(_write(tmp_path, text + "seeds: per_point\n", "p.yaml")).fingerprint == before


def test_dataset_layout_units_and_provenance(small: sweep.ResolvedSweep, tmp_path: Path) -> None:
    with ThreadPoolExecutor(2) as ex:
        sweep.run_sweep(small, tmp_path / "s.zarr", ex)
    ds = sweep.open_store(tmp_path / "s.zarr")
    assert dict(ds.sizes) == {"point": 6, "trial": 5, "param": 5}
    assert ds["tracking_error_final_m"].dims == ("point", "trial")
    assert ds["tracking_error_final_m"].attrs["units"] == "m" and ds["torque_max_Nm"].attrs["units"] == "N m"
    assert ds["param_error_final_a"].attrs["units"] == "kg m^2" and "long_name" in ds["nees_mean"].attrs
    assert ds["sensors.position.std_m"].attrs["path"] == "sensors.position.std_m"
    assert json.loads(ds["sensor_group"].attrs["paths"])["sensors.joint.enabled"] == [True, False, True]
    assert list(ds["point_status"].values) == [1] * 6 and list(ds["point_message"].values) == [""] * 6
    # CF flags: the codes the loop records (robustrack.loop.closed_loop.Failure), and -1 for a trial not run.
    assert list(ds["failure"].attrs["flag_values"]) == [-1, 0, 1, 2, 3]
    assert ds["failure"].attrs["flag_meanings"] == "not_run ok covariance_not_pd diverged jacobian_singular"
    assert ds.attrs["sweep_yaml"] == small.text and ds.attrs["fingerprint"] == small.fingerprint
    assert yaml.safe_load(ds.attrs["base_scenario_yaml"])["simulation"]["duration_s"] == 1.5
    versions = json.loads(ds.attrs["versions"])
    assert {"robustrack", "numpy", "xarray", "zarr", "dask"} <= set(versions)
    # Joint-only points have no position measurements: their position noise cannot matter ... but the
    # position-only ones' tracking error grows with it.
    grid = sweep.open_store(tmp_path / "s.zarr", grid=True)
    assert grid["tracking_error_final_m"].dims == ("trial", "sensors.position.std_m", "sensor_group") or set(
        grid["tracking_error_final_m"].dims
    ) == {"trial", "sensors.position.std_m", "sensor_group"}
    # Readable by someone who never installed robustrack: xarray alone, robustrack made unimportable.
    code = (
        "import sys, xarray\n"
        "class NoRobustrack:\n"
        "    def find_spec(self, name, *a):\n"
        "        if name.split('.')[0] == 'robustrack': raise ImportError('not installed')\n"
        "sys.meta_path.insert(0, NoRobustrack())\n"
        "ds = xarray.open_zarr(sys.argv[1])\n"
        "print(ds.sizes['point'], float(ds['tracking_error_final_m'].load().median()), ds['sensor_group'].values[2])\n"
    )
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "s.zarr")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    n, med, group = res.stdout.split()
    assert n == "6" and group == "joint_only"
    assert float(med) == pytest.approx(float(ds["tracking_error_final_m"].load().median()))


def test_task_order_does_not_change_the_dataset(small: sweep.ResolvedSweep, tmp_path: Path) -> None:
    with ThreadPoolExecutor(1) as ex:
        sweep.run_sweep(small, tmp_path / "a.zarr", ex)
    sweep.run_sweep(small, tmp_path / "b.zarr", ShuffledExecutor(seed=3))
    assert_same_results(sweep.open_store(tmp_path / "a.zarr"), sweep.open_store(tmp_path / "b.zarr"))


def test_progress_names_each_task_once_with_its_busy_time_for_the_time_left(
    small: sweep.ResolvedSweep, tmp_path: Path
) -> None:
    """The bar's ScheduleEta is fed (task index, busy time) per finished task: every task once, times > 0."""
    from robustrack.sim.eta import ScheduleEta

    counts: list[int] = []
    with ThreadPoolExecutor(2) as ex:
        prog = sweep.run_sweep(
            small, tmp_path / "a.zarr", ex, progress=lambda p: counts.append(len(p.finished)), workers=2
        )
    assert sum(prog.task_steps) == small.trial_steps and len(prog.task_steps) > 1
    assert sorted(i for i, _ in prog.finished) == list(range(len(prog.task_steps)))
    assert all(busy > 0 for _, busy in prog.finished) and counts == sorted(counts) and counts[-1] == len(prog.finished)
    eta = ScheduleEta([(0, n) for n in prog.task_steps], 2)
    eta.begin()
    eta.sync(prog.finished[:1])
    assert eta.remaining() is not None and eta.remaining() > 0
    eta.sync(prog.finished)
    assert eta.remaining() == 0.0


def test_interrupted_sweep_resumes_with_only_the_missing_points(small: sweep.ResolvedSweep, tmp_path: Path) -> None:
    with ThreadPoolExecutor(1) as ex:
        sweep.run_sweep(small, tmp_path / "whole.zarr", ex)

    def stop_after_two(prog: sweep.SweepProgress) -> None:
        if prog.points_done >= 2:  # as the SIGINT handler does
            interrupt._signum, _ = 2, interrupt._stop.set()

    first = ShuffledExecutor(seed=1, threads=1)
    try:
        with pytest.raises(interrupt.Interrupted):
            sweep.run_sweep(small, tmp_path / "part.zarr", first, progress=stop_after_two)
    finally:
        interrupt._stop.clear()
        interrupt._signum = None
    done = set(np.flatnonzero(sweep.open_store(tmp_path / "part.zarr")["point_status"].values > 0))
    assert 2 <= len(done) < 6
    second = ShuffledExecutor(seed=2)
    prog = sweep.run_sweep(small, tmp_path / "part.zarr", second)
    todo_tasks = sweep.make_tasks(small, sorted(set(range(6)) - done))
    assert second.submitted == len(todo_tasks)  # only the missing points were computed
    assert prog.points_done == 6
    assert_same_results(sweep.open_store(tmp_path / "whole.zarr"), sweep.open_store(tmp_path / "part.zarr"))


def test_another_sweep_into_a_store_is_refused_unless_forced(small: sweep.ResolvedSweep, tmp_path: Path) -> None:
    with ThreadPoolExecutor(1) as ex:
        sweep.run_sweep(small, tmp_path / "s.zarr", ex)
    other = sweep.load_sweep(_write(tmp_path, SMALL.replace("seed: 11", "seed: 12"), "other.yaml"))
    with pytest.raises(StoreError, match="another sweep"):
        sweep.run_sweep(other, tmp_path / "s.zarr", ThreadPoolExecutor(1))
    with ThreadPoolExecutor(1) as ex:
        sweep.run_sweep(other, tmp_path / "s.zarr", ex, force=True)
    assert sweep.open_store(tmp_path / "s.zarr").attrs["fingerprint"] == other.fingerprint
    # Not a robustrack store: never replaced, even with force.
    foreign = tmp_path / "foreign.zarr"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(StoreError, match="not a robustrack sweep store"):
        sweep.run_sweep(small, foreign, ThreadPoolExecutor(1), force=True)
    assert (foreign / "notes.txt").read_text() == "mine"


def test_a_point_whose_trials_fail_is_recorded_and_the_sweep_goes_on(tmp_path: Path) -> None:
    text = SMALL + "  - path: filter.divergence_sigma\n    values: [100.0, 0.01]\n"
    r = sweep.load_sweep(_write(tmp_path, text))
    with ThreadPoolExecutor(2) as ex:
        prog = sweep.run_sweep(r, tmp_path / "s.zarr", ex)
    ds = sweep.open_store(tmp_path / "s.zarr")
    tight = np.asarray(ds["filter.divergence_sigma"].values) == 0.01
    assert prog.points_done == 12
    # divergence_sigma 0.01: every trial diverges at once; the point is done, with failed trials.
    assert np.all(ds["point_status"].values[tight] == 2) and np.all(ds["point_status"].values[~tight] == 1)
    assert np.all(ds["failure"].values[tight] == 2) and np.all(np.isnan(ds["tracking_error_final_m"].values[tight]))
    assert np.all(ds["failure"].values[~tight] == 0)


# --- Dask ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dask_cluster() -> Iterator[Any]:
    distributed = pytest.importorskip("distributed")
    import dask

    from robustrack.sim.executor import WORKER_CONFIG

    with (
        dask.config.set(WORKER_CONFIG),
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0"
        ) as cluster,
    ):
        yield cluster


@pytest.mark.e2e  # an engine: a Dask cluster on 127.0.0.1
def test_a_local_cluster_without_dashboard_listens_on_loopback_and_leaves_8787_free() -> None:
    """Dask serves HTTP whatever dashboard_address says (None is its 8787): two runs must not contend for it."""
    import psutil

    from robustrack.sim.executor import dask_executor

    with dask_executor(workers=1) as run:
        assert run.executor.submit(sum, [1, 2]).result() == 3
        listening = [c.laddr for c in psutil.Process().net_connections("tcp") if c.status == psutil.CONN_LISTEN]
    assert listening and all(a.ip == "127.0.0.1" for a in listening), listening
    assert 8787 not in {a.port for a in listening}, listening


@pytest.mark.e2e  # an engine: a Dask cluster on 127.0.0.1
def test_two_dask_workers_give_the_same_dataset_as_one_process(
    small: sweep.ResolvedSweep, tmp_path: Path, dask_cluster: Any
) -> None:
    from robustrack.sim.executor import dask_executor

    with dask_executor(scheduler=dask_cluster.scheduler_address) as run:
        assert "scheduler at tcp://127.0.0.1" in run.where
        sweep.run_sweep(small, tmp_path / "dask.zarr", run.executor, stop_event=run.stop_event)
    with ThreadPoolExecutor(1) as ex:
        sweep.run_sweep(small, tmp_path / "one.zarr", ex)
    assert_same_results(sweep.open_store(tmp_path / "one.zarr"), sweep.open_store(tmp_path / "dask.zarr"))


@pytest.mark.e2e  # an engine: a Dask cluster on 127.0.0.1
def test_a_point_that_kills_its_workers_is_recorded_as_failed(small: sweep.ResolvedSweep, tmp_path: Path) -> None:
    """The task of point 1 kills its worker; Dask retries it once (two deaths) on three workers.

    A worker that dies while its nanny is still starting it is not restarted (distributed's Nanny logs "Failed
    to restart worker"), so the retries of a killing task can leave a cluster with no worker, and a sweep
    waiting on it for ever: with robustrack's 3 retries on 2 workers that happened once in 7 full runs on a
    loaded machine. Two deaths on three workers always leave one.
    """
    import dask
    import distributed

    from robustrack.sim.executor import WORKER_CONFIG, dask_executor

    with (
        dask.config.set({**WORKER_CONFIG, "distributed.scheduler.allowed-failures": 1}),
        distributed.LocalCluster(
            n_workers=3, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0"
        ) as cluster,
        dask_executor(scheduler=cluster.scheduler_address) as run,
    ):
        prog = sweep.run_sweep(small, tmp_path / "k.zarr", run.executor, fault={"kill_worker_at_point": 1})
    ds = sweep.open_store(tmp_path / "k.zarr")
    status = ds["point_status"].values
    killed = {
        p for t in sweep.make_tasks(small, list(range(6))) for p, _, _ in t.blocks if 1 in {b[0] for b in t.blocks}
    }
    assert prog.points_done == 6 and set(prog.failed_points) == killed
    assert all(status[p] == 3 and "killed the worker" in ds["point_message"].values[p] for p in killed)
    assert all(status[p] == 1 for p in set(range(6)) - killed)


def test_the_slurm_job_script_is_generated_from_dask_config() -> None:
    pytest.importorskip("dask_jobqueue")
    import dask

    from robustrack.sim.executor import jobqueue_cluster

    cfg = {
        "jobqueue.slurm.cores": 1,
        "jobqueue.slurm.memory": "2GB",
        "jobqueue.slurm.walltime": "01:00:00",
        "jobqueue.slurm.queue": "short",
        "jobqueue.slurm.scheduler-options": {"host": "127.0.0.1", "dashboard_address": "127.0.0.1:0"},
    }
    with dask.config.set(cfg):  # as a jobqueue.yaml would set them
        cluster = jobqueue_cluster("slurm")
        try:
            script = cluster.job_script()  # generated, not submitted
        finally:
            cluster.close()
    assert script.startswith("#!/usr/bin/env bash")
    for line in ("#SBATCH -p short", "#SBATCH -n 1", "#SBATCH --cpus-per-task=1", "#SBATCH -t 01:00:00"):
        assert line in script, script
    assert "distributed.cli.dask_worker" in script and "tcp://127.0.0.1:" in script and "--nthreads 1" in script


@pytest.mark.e2e  # not 'alone': its 8 s deadline holds with the other worker busy (the 2-s ones do not)
def test_sigint_stops_the_cli_sweep_keeps_finished_points_and_the_rerun_completes(tmp_path: Path) -> None:
    """A real process gets the signal; the reruns of the same command run in this process."""
    import signal

    # Points of a few seconds each (a point is a task): the signal comes while most of them are still to run.
    text = SMALL.replace("simulation.duration_s: 1.5", "simulation.duration_s: 5").replace("trials: 5", "trials: 4")
    text = text.replace("task_trial_steps: 1000", "task_trial_steps: 2100")  # one point (4 x 500 steps) a task
    path = _write(tmp_path, text)
    store = tmp_path / "s.zarr"
    command = ["sweep", str(path), "--out", str(store), "--workers", "2"]
    proc = subprocess.Popen([*CLI_DEFAULT_SIGINT, *command], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def done_points() -> int:
        try:
            return int(np.sum(sweep.open_store(store)["point_status"].values > 0))
        except Exception:  # not created yet
            return 0

    t0 = time.monotonic()
    while done_points() == 0:
        assert time.monotonic() - t0 < 120 and proc.poll() is None, "no point finished"
        time.sleep(0.2)
    t1 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and time.monotonic() - t1 < 8, (proc.returncode, err)
    last = err.strip().splitlines()[-1]
    assert last.startswith("interrupted: ") and "points done and kept in" in last and "Traceback" not in err, err
    kept = done_points()
    assert 1 <= kept < 6
    res = cli(*command)
    assert res.returncode == 0 and "6 of 6 points done" in res.stdout, res.stderr
    assert done_points() == 6
    # Once more: nothing left to compute, no cluster started, the store unchanged.
    before = sweep.open_store(store).load()
    res = cli(*command)
    assert res.returncode == 0 and "all 6 points were already done" in res.stdout, res.stdout + res.stderr
    assert_same_results(before, sweep.open_store(store))


def test_logs_hold_every_points_trials_and_match_the_store(small: sweep.ResolvedSweep, tmp_path: Path) -> None:
    import h5py

    logs = tmp_path / "logs"
    logs.mkdir()
    with ThreadPoolExecutor(2) as ex:
        sweep.run_sweep(small, tmp_path / "s.zarr", ex, log_dir=logs)
    ds = sweep.open_store(tmp_path / "s.zarr")
    covered: dict[int, list[int]] = {}
    for path in sorted(logs.glob("*.h5")):
        point, lo, hi = (int(x) for x in re.findall(r"\d+", path.stem))
        covered.setdefault(point, []).extend(range(lo, hi + 1))
        with h5py.File(path, "r") as f:
            assert bool(f.attrs["complete"])
            assert int(f.attrs["seed"]) == int(ds["seed"].values[point]) + lo  # the block's first trial's seed
            z, z_ref = f["truth/z"][:], f["reference/z"][:][:, None, :]
            np.testing.assert_array_equal(f["trials/true_params"][:], ds["true_params"].values[point, lo : hi + 1])
        # The store's largest tracking error is the largest distance the log records.
        np.testing.assert_allclose(
            ds["tracking_error_max_m"].values[point, lo : hi + 1],
            np.linalg.norm(z - z_ref, axis=-1).max(axis=0),
            rtol=1e-12,
        )
    assert covered == {p: list(range(small.spec.trials)) for p in range(len(small.points))}
    assert not list(logs.glob("*.partial"))
