"""The closed loop: batches equal single trials, seeds reproduce, failures are reported per trial."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import Collect

from robustrack.config.scenario import Scenario
from robustrack.io.log import LogError, read_log
from robustrack.loop import closed_loop
from robustrack.sim import simulate, system
from robustrack.sim.runner import execute

pytestmark = pytest.mark.component


def _run(sc: Scenario, **kw: object) -> Collect:
    sink = Collect()
    simulate.run(sc, [sink], **kw)
    return sink


@pytest.mark.parametrize("mode", ["perfect", "filter"])
def test_batch_equals_single_trials_with_their_seeds(mode: str, short_filter: Scenario) -> None:
    sc = short_filter.model_copy(update={"mode": mode}).with_overrides(simulation={"trials": 3, "seed": 7})
    batch = _run(sc)
    for k in range(3):
        single = _run(sc.with_overrides(simulation={"trials": 1, "seed": 7 + k}))
        for name in ("q", "w", "u", "e_int") + (("x_hat", "P_diag", "nees", "y_pos") if mode == "filter" else ()):
            np.testing.assert_allclose(batch[name][:, k], single[name][:, 0], rtol=0, atol=1e-12, err_msg=name)


def test_chunking_does_not_change_results(short_filter: Scenario) -> None:
    a = _run(short_filter, chunk_steps=250)
    b = _run(short_filter, chunk_steps=37)
    np.testing.assert_array_equal(a["x_hat"], b["x_hat"])


def test_worker_processes_give_bit_identical_records_and_failures(short_filter: Scenario) -> None:
    # Three workers over 7 trials (uneven slices), a forced failure in the second worker's slice.
    sc = short_filter.with_overrides(simulation={"trials": 7})
    one = Collect()
    r1 = simulate.run(sc, [one], workers=1, block_trials=3, force_covariance_failure={3: 40})
    many = Collect()
    r3 = simulate.run(sc, [many], workers=3, force_covariance_failure={3: 40})
    names = one.chunks[0].keys()
    assert names == many.chunks[0].keys()
    for name in names:
        np.testing.assert_array_equal(one[name], many[name], err_msg=name)
    np.testing.assert_array_equal(r1.failure, r3.failure)
    np.testing.assert_array_equal(r1.failure_step, r3.failure_step)
    assert r3.failure[3] == simulate.Failure.COVARIANCE_NOT_PD and r3.failure_step[3] == 40


def test_same_seed_gives_bit_identical_logs(short_filter: Scenario, tmp_path: Path) -> None:
    sc = short_filter.with_overrides(simulation={"trials": 2})
    execute(sc, tmp_path / "a.h5")
    execute(sc, tmp_path / "b.h5")
    with h5py.File(tmp_path / "a.h5") as fa, h5py.File(tmp_path / "b.h5") as fb:
        names: list[str] = []
        fa.visit(lambda n: names.append(n) if isinstance(fa[n], h5py.Dataset) else None)
        assert "estimate/x" in names and "truth/q" in names
        for n in names:
            assert np.array_equal(fa[n][()], fb[n][()], equal_nan=fa[n].dtype.kind == "f"), n
    other = execute(sc.with_overrides(simulation={"seed": 1}), None)
    first = read_log(tmp_path / "a.h5")
    assert other["per_trial"][0]["nees_mean"] != first.metrics["per_trial"][0]["nees_mean"]


def test_log_contents_and_stride(short_filter: Scenario, tmp_path: Path) -> None:
    sc = short_filter.with_overrides(simulation={"trials": 2, "log_every": 10})
    report = execute(sc, tmp_path / "s.h5")
    log = read_log(tmp_path / "s.h5")
    assert log.time.shape == (21,) and log.series["x_hat"].shape == (21, 2, 9)
    np.testing.assert_allclose(log.time, np.arange(21) * 0.1, atol=1e-12)
    # Metrics come from every step, not the decimated log: the full-rate maximum is at least the logged one.
    logged = np.linalg.norm(log.series["z_ref"][:, None] - log.series["z"], axis=-1).max(axis=0)
    full = [m["tracking_error_max_m"] for m in report["per_trial"]]
    assert np.all(np.asarray(full) >= logged - 1e-15)
    assert log.scenario_yaml.startswith("mode: filter")
    # Joint measurements exist at every step (100 Hz) and are noisy versions of q.
    assert (log.series["y_joint"] - log.series["q"]).std() == pytest.approx(0.01, rel=0.3)


def test_interrupted_run_leaves_no_log(short_filter: Scenario, tmp_path: Path) -> None:
    def boom(done: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        execute(short_filter, tmp_path / "x.h5", progress=boom)
    assert list(tmp_path.iterdir()) == []


def test_unfinished_or_foreign_log_is_refused(tmp_path: Path) -> None:
    with h5py.File(tmp_path / "u.h5", "w") as f:
        f.attrs["robustrack_schema"] = 1
        f.attrs["complete"] = False
    with pytest.raises(LogError, match="unfinished"):
        read_log(tmp_path / "u.h5")
    with h5py.File(tmp_path / "o.h5", "w") as f:
        f.attrs["robustrack_schema"] = 0
    with pytest.raises(LogError, match="schema version 0"):
        read_log(tmp_path / "o.h5")
    (tmp_path / "t.h5").write_text("hello")
    with pytest.raises(LogError, match="not an HDF5 file"):
        read_log(tmp_path / "t.h5")


def test_forced_covariance_failure_reported_for_that_trial_only(short_filter: Scenario) -> None:
    sc = short_filter.with_overrides(simulation={"trials": 3})
    report = execute(sc, None, force_covariance_failure={1: 50})
    status = [m["status"] for m in report["per_trial"]]
    assert status[0] == "ok" and status[2] == "ok"
    assert status[1] == "covariance_not_pd at step 50 (t = 0.50 s)"
    assert report["per_trial"][1]["nees_mean"] is None  # not computable: null in JSON, never NaN or 0
    assert np.isfinite(report["per_trial"][2]["nees_mean"])
    assert report["run"]["trials_failed"] == 1


def test_perfect_mode_reproduces_fig3_over_a_turn() -> None:
    # 100 s as in the paper (the run takes a few seconds).
    report = execute(Scenario(mode="perfect"), None)
    m = report["per_trial"][0]
    assert m["tracking_error_max_m"] < 0.02
    assert m["torque_max_Nm"] < 0.3
    assert abs(m["elbow_min_rad"] - 1.28) < 0.02 and abs(m["elbow_max_rad"] - 2.74) < 0.02
    assert m["link1_turns"] > 1.0
    assert m["tracking_error_final_m"] < 0.01 * m["tracking_error_max_m"]


def test_sampled_truth_differs_per_trial_and_is_reproducible(short_filter: Scenario) -> None:
    sc = short_filter.with_overrides(simulation={"trials": 4, "truth": "sampled", "seed": 3})
    p = system.sample_truth(sc)
    assert p.shape == (4, 5) and len({tuple(r) for r in p}) == 4
    z = (p - sc.prior_mean()[4:]) / sc.prior_std()[4:]
    assert np.all(np.abs(z) <= 3.0)
    np.testing.assert_array_equal(p, system.sample_truth(sc))
    # Trial k of the batch has the truth of a one-trial run with seed + k.
    single = system.sample_truth(sc.with_overrides(simulation={"trials": 1, "seed": 5}))
    np.testing.assert_array_equal(p[2], single[0])
    report = execute(sc, None)
    assert all(m["status"] == "ok" for m in report["per_trial"])


def test_every_trial_failing_exits_non_zero(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from robustrack.cli.app import app

    path = tmp_path / "tight.yaml"
    path.write_text("filter: {divergence_sigma: 0.01}\nsimulation: {duration_s: 1, trials: 2}\n")
    res = CliRunner().invoke(app, ["run", str(path), "--no-log"])
    assert res.exit_code == 1
    assert "diverged at step 0" in res.output and "every trial failed" in res.output


def test_a_failing_worker_task_is_raised_in_the_parent_with_its_traceback() -> None:
    # A task given nonsense (no loop parameters) fails in the worker; the parent raises it with the remote traceback.
    from concurrent.futures.process import _RemoteTraceback

    from robustrack.sim import executor

    with executor.process_pool(1) as pool:
        fut = pool.submit(
            simulate.advance_blocks,
            None,
            10,
            system.trial_params(Scenario(), np.zeros((2, 5))),
            [{}],
            {},
            [slice(0, 2)],
            0,
            {"joint": np.zeros((3, 2, 2))},
            3,
        )
        with pytest.raises(KeyError) as info:  # the empty carry has no state "x"
            executor.result(fut)
    assert isinstance(info.value.__cause__, _RemoteTraceback) and "closed_loop.py" in str(info.value.__cause__)


def test_sensors_fire_exactly_on_their_schedule(short_filter: Scenario) -> None:
    # 100 Hz steps: the position sensor at 50 Hz fires at every 2nd step, the joints at 25 Hz at every 4th,
    # both at step 0; a measurement is logged (not NaN) exactly when its sensor fired.
    sc = short_filter.with_overrides(sensors={"position": {"rate_hz": 50.0}, "joint": {"rate_hz": 25.0}})
    rec = _run(sc)
    k = np.arange(sc.simulation.n_steps + 1)
    np.testing.assert_array_equal(np.isfinite(rec["y_pos"][:, 0, 0]), k % 2 == 0)
    np.testing.assert_array_equal(np.isfinite(rec["y_joint"][:, 0, 0]), k % 4 == 0)


def test_closed_loop_nees_is_chi_square_consistent_with_sampled_truth() -> None:
    """The filter's covariance tells the truth: its NEES over 100 sampled truths follows chi-square(9).

    ``truth: sampled`` draws each trial's a, b, d, L1, L2 from the prior the filter starts from, and the
    prior's joint state is the true initial state (the default prior's offsets of 2-3 std in w are a
    deterministic error, not a draw). For a consistent filter each (step, trial) NEES after the first 5 s
    is chi2(9): 95 % of them inside its central 95 % interval, their median 8.34.

    Robust statistics, because the filter is not consistent on every drawn truth: a few trials in 100 have
    a time-mean NEES of 20-50, and 0-3 stop (diverged). A criterion on the mean (the trial-averaged NEES
    in its chi2(9 T) / T band, this test's first form) is decided by those few and held for only 3 of 16
    disjoint trial sets measured (seeds 11, 211, ..., 1611 under both noise layouts). This one held for all
    16: finished trials >= 98, inside fraction 0.864-0.943, median 8.21-9.38. A filter whose covariance is
    off by a factor of about 1.2 moves the median out of [7.5, 10]; R = sigma instead of sigma^2 fails it
    (docs/testing.md).
    """
    from scipy import stats

    T = 100
    sc = Scenario().with_overrides(
        simulation={"trials": T, "duration_s": 20.0, "truth": "sampled", "seed": 11},
        prior={"q_rad": [0.0, np.pi / 2], "w_rad_s": [0.0, 0.0]},
    )
    nees = np.asarray(_run(sc)["nees"][500:])  # (steps after 5 s, T)
    finished = ~np.isnan(nees).any(axis=0)
    assert finished.sum() >= 97, finished.sum()
    n = nees[:, finished]
    lo, hi = stats.chi2.ppf([0.025, 0.975], 9)
    inside = np.mean((n > lo) & (n < hi))
    assert inside >= 0.85, inside
    assert 7.5 < np.median(n) < 10.0, np.median(n)


def _members(base: Scenario) -> list[Scenario]:
    """Three scenarios that differ only in per-trial numbers: seeds, truth, priors, sensor noise and rates."""
    return [
        base.with_overrides(simulation={"trials": 2, "seed": 3}),
        base.with_overrides(
            sensors={"position": {"std_m": 0.02, "rate_hz": 50.0}, "joint": {"std_rad": 0.005, "rate_hz": 25.0}},
            simulation={"trials": 3, "seed": 10, "truth": "sampled"},
        ),
        base.with_overrides(
            prior={"a": {"offset_pct": 25, "std": 0.1}, "q_rad": [0.01, 1.6]},
            plant={"q0_rad": [0.1, 1.4], "m2_kg": 1.2},
            filter={"divergence_sigma": 50.0},
            simulation={"trials": 1, "seed": 99},
        ),
    ]


@pytest.mark.parametrize("backend", ["numpy", "jax"])
def test_a_batch_of_different_scenarios_equals_each_run_alone(backend: str, short_filter: Scenario) -> None:
    if backend == "jax":
        pytest.importorskip("jax")
    members = _members(short_filter)
    batch = Collect()
    result = simulate.run_batch(members, [batch], backend=backend)
    offset = 0
    for m in members:
        alone = Collect()
        ref = simulate.run(m, [alone])  # numpy: the reference
        T = m.simulation.trials
        for name in alone.chunks[0]:
            got = batch[name] if name in ("t", *closed_loop.SHARED_RECORDS) else batch[name][:, offset : offset + T]
            if backend == "numpy":
                np.testing.assert_array_equal(got, alone[name], err_msg=name)
            else:
                np.testing.assert_allclose(got, alone[name], rtol=1e-9, atol=1e-10, err_msg=name)
        np.testing.assert_array_equal(result.failure[offset : offset + T], ref.failure)
        np.testing.assert_array_equal(result.true_params[offset : offset + T], ref.true_params)
        offset += T


def test_scenarios_that_differ_in_shared_numbers_cannot_share_a_batch(short_filter: Scenario) -> None:
    other = short_filter.with_overrides(filter={"alpha": 0.5})
    assert system.batch_key(other) != system.batch_key(short_filter)
    assert system.batch_key(_members(short_filter)[2]) == system.batch_key(short_filter)
    with pytest.raises(ValueError, match="batch_key"):
        simulate.run_batch([short_filter, other])


def test_numpy_chunks_shorten_for_many_trials_and_change_no_record(monkeypatch: pytest.MonkeyPatch) -> None:
    """numpy's chunks hold at most CHUNK_TRIAL_STEPS trial-steps (its memory bound for many trials), but no
    fewer than MIN_CHUNK_STEPS steps: with the bound at 100, 5 trials run in chunks of 20 steps; at 20, of 10
    (the floor); every record equals the run's in one chunk."""
    from robustrack.config import scenario as scenario_mod

    sc = Scenario().with_overrides(simulation={"duration_s": 0.5, "trials": 5})
    whole = Collect()
    simulate.run(sc, [whole])
    assert [len(c["t"]) for c in whole.chunks] == [51]
    for bound, lengths in ((100, [20, 20, 11]), (20, [10] * 5 + [1])):
        monkeypatch.setattr(scenario_mod, "CHUNK_TRIAL_STEPS", bound)
        short = Collect()
        simulate.run(sc, [short])
        assert [len(c["t"]) for c in short.chunks] == lengths
        for name in whole.chunks[0]:
            np.testing.assert_array_equal(short[name], whole[name], err_msg=name)


#: Peak RSS [MiB] of JAX runs of the paper's case, 20 s, measured by scripts/bench.py (docs/performance.md, the
#: scaling table): (trials, log every 10 steps) -> MiB.
JAX_PEAKS_MIB = {
    (1, False): 665, (10, False): 679, (100, False): 417, (1000, False): 457, (10_000, False): 724,
    (100_000, False): 3184, (1, True): 681, (10, True): 697, (100, True): 696, (1000, True): 802, (10_000, True): 1397,
}  # fmt: skip


@pytest.mark.unit
def test_the_jax_memory_estimate_is_above_every_measured_peak() -> None:
    """The estimate the run checks before it starts is a bound for JAX: above each peak the scaling table measured
    (no log and a log every 10 steps, 1 to 100,000 trials), and not above it by more than 1 GiB or 2x."""
    for (trials, log), peak in JAX_PEAKS_MIB.items():
        sc = Scenario().with_overrides(simulation={"trials": trials, "log_every": 10})
        est = sc.memory_estimate_bytes("jax", 1, log) / 2**20
        assert peak <= est < max(2 * peak, peak + 1024), (trials, log, peak, est)


@pytest.mark.unit
def test_the_memory_estimate_is_bounded_by_the_chunks_and_knows_jax_without_a_log() -> None:
    """From 1000 to 25,000 trials numpy's records per chunk stay the same (shorter chunks): its estimate grows by
    the carries only (about 7 KB a trial for the paper's 9 states), not by a chunk of records (about 210 KB a
    trial); JAX without a log holds no records, with a full log a chunk of them for every trial."""
    a, b = (Scenario().with_overrides(simulation={"trials": t}) for t in (10_000, 25_000))
    per_trial = (b.memory_estimate_bytes() - a.memory_estimate_bytes()) / 15_000
    assert 5_000 < per_trial < 10_000
    b = Scenario().with_overrides(simulation={"trials": 100_000})
    no_log, log = (b.memory_estimate_bytes("jax", 1, flag) for flag in (False, True))
    assert no_log < 8 * 2**30 and log > 30 * 2**30  # 100,000 trials: about 5 GiB without, 33 GiB with
