"""``--backend auto``: the pure cost prediction with numbers, the record beside JAX's cache, and a real JAX cache.

The measured figures quoted are docs/performance.md's ("--backend auto"): the same commands on this 2-core VM.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from robustrack.config.scenario import Scenario, load_scenario
from robustrack.sim import backend_costs as bc
from robustrack.sim.runner import choose_backend, decide

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]
PAPER, CHAIN = bc.DEFAULTS["paper"], bc.DEFAULTS["chain"]


@pytest.mark.unit
def test_padded_trials_are_the_jax_drivers_blocks() -> None:
    assert [bc.padded_trials(t, 2) for t in (1, 2, 3, 20, 100, 1000, 1024, 1500, 10_000, 100_000)] == [
        2, 2, 4, 20, 100, 1000, 1200, 1600, 10_000, 100_000
    ]  # fmt: skip
    assert bc.padded_trials(5, 1) == 5 and bc.padded_trials(3000, 4) == 3200


@pytest.mark.unit
def test_block_shapes_are_few_pad_little_and_avoid_4_kB_rows() -> None:
    """Per device: never a multiple of 512 trials (rows of 4 kB alias in L1), at most a third of padding, ten
    shapes per decade; round counts exact."""
    sizes = {n: bc.per_device(n) for n in range(1, 20_000)}
    assert all(s >= n and s % 512 != 0 for n, s in sizes.items())
    assert all(s <= n * 4 / 3 for n, s in sizes.items())
    assert len({s for n, s in sizes.items() if 1000 < n <= 10_000}) == 10
    assert bc.per_device(8_000_000) == 8_000_016  # the one multiple of 512 in the series
    assert all(bc.per_device(n) == n for n in (1, 5, 10, 50, 100, 500, 1000))
    # The cap's padding: a batch a little over one block is split evenly, not into two full blocks.
    assert all(bc.padded_trials(t, 2) <= t * 4 / 3 + 2 for t in range(1, 20_000, 7))


@pytest.mark.unit
def test_prediction_of_the_papers_arm() -> None:
    """One trial of 100 s: numpy 6.5 s; JAX 10.5 s compiling (numpy chosen), 3.0 s from the cache (JAX chosen)."""
    numpy_s, cold = bc.predict(10_000, 1, 2, PAPER, cached=False)
    _, warm = bc.predict(10_000, 1, 2, PAPER, cached=True)
    assert numpy_s == pytest.approx(10_000 * 650e-6)
    assert cold == pytest.approx(2.0 + 8.0 + 10_000 * 50e-6)
    assert warm == pytest.approx(2.0 + 0.5 + 10_000 * 50e-6)
    assert decide(numpy_s, cold) == "numpy" and decide(numpy_s, warm) == "jax"
    # 1000 trials x 20 s: JAX either way (measured: numpy 20.6 s, JAX 14.5 s cold and 8.3 s warm).
    numpy_s, cold = bc.predict(2000, 1000, 2, PAPER, cached=False)
    assert numpy_s == pytest.approx(2000 * 1000 * 10e-6) and cold == pytest.approx(10.0 + 2000 * 1000 * 3e-6)
    assert decide(numpy_s, cold) == "jax"
    # JAX prices the trials it computes: 1500 run as two blocks of 2 x 400 (1000 above fits exactly, 2 x 500).
    assert bc.predict(2000, 1500, 2, PAPER, cached=False)[1] == pytest.approx(10.0 + 2000 * 1600 * 3e-6)
    # Short runs stay on numpy whatever JAX would take.
    assert decide(4.9, 0.1) == "numpy"


@pytest.mark.unit
def test_prediction_of_the_3_link_arm_matches_its_measured_times() -> None:
    """20 trials x 100 s (the issue's case): measured numpy 36.1 s, JAX 45.5 s compiling, 13.1 s from the cache."""
    numpy_s, cold = bc.predict(10_000, 20, 2, CHAIN, cached=False)
    _, warm = bc.predict(10_000, 20, 2, CHAIN, cached=True)
    for predicted, measured in ((numpy_s, 36.1), (cold, 45.5), (warm, 13.1)):
        assert predicted == pytest.approx(measured, rel=0.25)
    assert decide(numpy_s, cold) == "numpy" and decide(numpy_s, warm) == "jax"


@pytest.mark.unit
def test_measured_figures_replace_the_defaults() -> None:
    # numpy measured twice as slow as the default at 20 trials: every trial count scales by the nearest point.
    slow = bc.Measured(numpy=((20, 2 * max(CHAIN.numpy_step_floor_s, 20 * CHAIN.numpy_trial_step_s)),))
    base_20, _ = bc.predict(1000, 20, 2, CHAIN, cached=False)
    base_200, _ = bc.predict(1000, 200, 2, CHAIN, cached=False)
    assert bc.predict(1000, 20, 2, CHAIN, False, slow)[0] == pytest.approx(2 * base_20)
    assert bc.predict(1000, 200, 2, CHAIN, False, slow)[0] == pytest.approx(2 * base_200)
    # JAX not measured yet: its steps take numpy's factor (the machine's speed), its one-offs stay the defaults'.
    jax_steps = 1000 * max(CHAIN.jax_step_floor_s, 20 * CHAIN.jax_trial_step_s)
    once_s = CHAIN.jax_startup_s + CHAIN.jax_compile_s
    assert bc.predict(1000, 20, 2, CHAIN, False, slow)[1] == pytest.approx(once_s + 2 * jax_steps)
    assert bc.predict(1000, 20, 2, CHAIN, False)[1] == pytest.approx(once_s + jax_steps)
    # The nearest measured trial count (in log) is the one used.
    two = bc.Measured(numpy=((1, 10 * CHAIN.numpy_step_floor_s), (200, 200 * CHAIN.numpy_trial_step_s)))
    assert bc.predict(1000, 150, 2, CHAIN, False, two)[0] == pytest.approx(bc.predict(1000, 150, 2, CHAIN, False)[0])
    # JAX's one-offs: the measured compilation for a cold cache, the measured load for a warm one.
    once = bc.Measured(jax_startup_s=1.0, jax_compile_s=60.0, jax_load_s=4.0)
    steps_s = 1000 * max(CHAIN.jax_step_floor_s, 20 * CHAIN.jax_trial_step_s)
    assert bc.predict(1000, 20, 2, CHAIN, False, once)[1] == pytest.approx(61.0 + steps_s)
    assert bc.predict(1000, 20, 2, CHAIN, True, once)[1] == pytest.approx(5.0 + steps_s)


def test_the_record_round_trip_and_the_cache_file_it_trusts(tmp_path: Path) -> None:
    cache = tmp_path / "jax"
    program = bc.program_key("m1", 20, 2)
    assert bc.read(cache) == {"models": {}, "programs": {}}
    once = {
        "startup_s": 2.1,
        "compile_s": 33.0,
        "cold": True,
        "cache_file": "jit_run_chunk-abc-cache",
        "program": program,
    }
    bc.record(cache, "m1", "jax", 20, 8e-4, once)
    bc.record(cache, "m1", "numpy", 20, 3.6e-3)
    bc.record(cache, "m1", "numpy", 20, 3.7e-3)  # the same trial count: replaced, not added
    bc.record(cache, "m1", "jax", 20, None, {**once, "compile_s": 3.2, "cold": False, "cache_file": None})
    data = bc.read(cache)
    m = bc.measured(data, "m1")
    assert m == bc.Measured(
        numpy=((20, 3.7e-3),), jax=((20, 8e-4),), jax_startup_s=2.1, jax_compile_s=33.0, jax_load_s=3.2
    )
    assert bc.measured(data, "other") == bc.Measured()
    assert not bc.in_cache(data, cache, program)  # JAX never wrote that file
    (cache / "jit_run_chunk-abc-cache").write_bytes(b"x")
    assert bc.in_cache(data, cache, program)
    assert not bc.in_cache(data, cache, bc.program_key("m1", 40, 2))  # another padded shape: another program
    # A program loaded from a cache the record did not see written: cached while the cache holds chunk programs.
    other = bc.program_key("m2", 20, 2)
    bc.record(cache, "m2", "jax", 20, None, {**once, "program": other, "cold": False, "cache_file": None})
    data = bc.read(cache)
    assert data["programs"][other] == bc.LOADED and data["programs"][program] == "jit_run_chunk-abc-cache"
    assert bc.in_cache(data, cache, other)
    (cache / "jit_run_chunk-abc-cache").unlink()
    assert not bc.in_cache(data, cache, other) and not bc.in_cache(data, cache, program)
    (cache / bc.RECORD_NAME).write_text("{not json")
    assert bc.read(cache) == {"models": {}, "programs": {}}


def test_model_keys_tell_models_apart_and_are_stable() -> None:
    from robustrack.sim.runner import _model_key
    from robustrack.sim.system import loop_params

    def key(sc: Scenario) -> str:
        return _model_key(loop_params(sc))

    three = load_scenario(ROOT / "configs" / "three_link.yaml")
    paper, chain = key(Scenario()), key(three)
    assert Scenario().spec().label == "the paper's arm" and three.spec().label == "the 3-link arm" and paper != chain
    assert key(Scenario().with_overrides(simulation={"trials": 7, "duration_s": 3.0})) == paper
    assert key(Scenario().with_overrides(sensors={"position": {"enabled": False}})) != paper


def test_choose_backend_reads_the_record(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("jax")
    from robustrack.sim.runner import _model_key
    from robustrack.sim.system import loop_params

    monkeypatch.setenv("ROBUSTRACK_JAX_CACHE", str(tmp_path))
    monkeypatch.setenv("ROBUSTRACK_JAX_HOST_DEVICES", "2")
    sc = load_scenario(ROOT / "configs" / "three_link.yaml").with_overrides(simulation={"trials": 20})
    backend, why = choose_backend(sc, "auto")
    assert backend == "numpy" and "of the 3-link arm" in why and "compiling its program" in why, why
    key = _model_key(loop_params(sc))
    once = {
        "startup_s": 2.0,
        "compile_s": 35.0,
        "cold": True,
        "cache_file": "jit_run_chunk-x-cache",
        "program": bc.program_key(key, 20, 2),
    }
    bc.record(tmp_path, key, "jax", 20, None, once)
    bc.record(tmp_path, key, "jax", 20, None, {**once, "compile_s": 3.0, "cold": False})
    (tmp_path / "jit_run_chunk-x-cache").write_bytes(b"x")
    backend, why = choose_backend(sc, "auto")
    assert backend == "jax" and "loading its program from the compilation cache (measured here before)" in why, why
    assert choose_backend(sc, "numpy") == ("numpy", "as asked")
    assert choose_backend(sc, "auto", workers=2)[0] == "numpy"


def _run_json(cache: Path, *args: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    env.update(ROBUSTRACK_JAX_CACHE=str(cache), PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    res = subprocess.run(
        [sys.executable, "-m", "robustrack", "run", "--no-log", "--json", *args],
        capture_output=True, text=True, timeout=600, env=env,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout)["run"]


@pytest.mark.e2e
def test_a_real_cache_is_told_cold_from_warm_and_recorded(tmp_path: Path) -> None:
    """Two JAX runs on an empty persistent cache: the first compiles (a new file), the second loads it; auto then
    knows the program is cached and uses the two times measured. A copy of the cache at another path serves it too
    (no key holds the folder's path). In subprocesses: JAX's cache folder is set once per process."""
    pytest.importorskip("jax")
    cache = tmp_path / "cache"
    args = ("--trials", "1", "--duration", "0.5", "--backend", "jax")
    first, second = _run_json(cache, *args), _run_json(cache, *args)
    assert first["jax_program"] == "compiled" and second["jax_program"] == "cache", (first, second)
    moved = tmp_path / "elsewhere"
    shutil.copytree(cache, moved)
    assert _run_json(moved, *args)["jax_program"] == "cache"
    data = bc.read(cache)
    (model,) = data["models"].values()
    assert model["jax_compile_s"] == pytest.approx(first["jax_program_s"])
    assert model["jax_load_s"] == pytest.approx(second["jax_program_s"])
    assert "numpy" not in model and "jax" not in model  # 50 steps: too short to price a step
    (cached_file,) = data["programs"].values()
    assert (cache / cached_file).is_file()
    auto = _run_json(cache, "--trials", "1", "--duration", "0.5")
    assert "loading its program from the compilation cache (measured here before)" in auto["backend_reason"]
