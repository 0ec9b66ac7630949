"""The backend policy: what changes process-wide JAX state and when, which XLA flags are set, which primitive forms run.

Process-wide state is checked in fresh subprocesses: a test process has usually imported and configured JAX already.
Those tests are end-to-end (``e2e``): each starts a Python that imports robustrack and JAX, seconds each.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import Collect

from robustrack.config.scenario import Scenario
from robustrack.core import primitives
from robustrack.core import trials_last as tl
from robustrack.core.xp import namespace
from robustrack.sim import simulate, xla_flags

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]
MADE_UP = "xla_robustrack_made_up_flag_for_tests"
KNOWN = "xla_force_host_platform_device_count"

# Imports every robustrack module, then checks that none of them touched JAX's process-wide state.
IMPORT_ALL_AND_CHECK = """
import importlib, os, pkgutil, sys
after_import = globals().get("after_import", lambda name: None)
flags_before = os.environ.get("XLA_FLAGS")
import robustrack
names = sorted(m.name for m in pkgutil.walk_packages(robustrack.__path__, "robustrack."))
for name in names:
    importlib.import_module(name)
    after_import(name)
assert len(names) >= 30 and "robustrack.sim.backend_jax" in names and "robustrack.cli.app" in names, names
import jax
from jax._src import xla_bridge
problems = []
if jax.config.jax_enable_x64:
    problems.append("jax_enable_x64 is True")
if os.environ.get("XLA_FLAGS") != flags_before:
    problems.append(f"XLA_FLAGS changed: {flags_before!r} -> {os.environ.get('XLA_FLAGS')!r}")
if jax.config.jax_compilation_cache_dir is not None:
    problems.append(f"compilation cache dir set: {jax.config.jax_compilation_cache_dir}")
if xla_bridge.backends_are_initialized():
    problems.append("JAX's backends started (XLA_FLAGS can no longer take effect)")
assert not problems, "; ".join(problems)
print("imported", len(names), "modules")
"""


def _python(code: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    # Not this process's XLA_FLAGS: an in-process JAX test has set them.
    inherited = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    full_env = {**inherited, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu", **(env or {})}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], env=full_env, capture_output=True, text=True, timeout=600
    )


@pytest.mark.e2e
def test_importing_every_module_changes_no_jax_state() -> None:
    """x64 off, XLA_FLAGS as it was, no compilation cache folder, XLA not started, after importing all of robustrack."""
    pytest.importorskip("jax")
    res = _python(IMPORT_ALL_AND_CHECK, env={"XLA_FLAGS": "--xla_cpu_use_thunk_runtime=true"})
    assert res.returncode == 0, res.stderr[-2000:]
    assert "imported" in res.stdout


@pytest.mark.e2e
def test_the_import_check_catches_setup_at_import(tmp_path: Path) -> None:
    """The same check fails when backend_jax.setup() runs at import time (the bug it guards against)."""
    pytest.importorskip("jax")
    # As if backend_jax called setup() at module level: it runs as soon as that module is imported.
    hook = "def after_import(name):\n    if name == 'robustrack.sim.backend_jax':\n        sys.modules[name].setup()\n"
    injected = "import sys\n" + hook + IMPORT_ALL_AND_CHECK
    res = _python(injected, env={"ROBUSTRACK_JAX_CACHE": str(tmp_path)})
    assert res.returncode != 0
    for problem in ("jax_enable_x64 is True", "XLA_FLAGS changed", "compilation cache dir set"):
        assert problem in res.stderr


def test_flag_lookup_knows_a_real_flag_and_not_a_made_up_one(tmp_path: Path) -> None:
    pytest.importorskip("jax")
    assert xla_flags.libraries(), "no jaxlib library with an XLA_FLAGS parser found"
    cache = tmp_path / "flags.json"
    got = xla_flags.known({KNOWN: "2", "xla_cpu_experimental_ynn_fusion_type": "-reduce", MADE_UP: "1"}, cache)
    assert got == {KNOWN: True, "xla_cpu_experimental_ynn_fusion_type": True, MADE_UP: False}
    # A prefix of a real flag is not a flag: both NUL delimiters are required.
    assert xla_flags.known({KNOWN[:-3]: "1"}, None) == {KNOWN[:-3]: False}
    assert json.loads(cache.read_text())["flags"][MADE_UP] is False


def test_flag_lookup_answers_from_its_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("jax")
    cache = tmp_path / "flags.json"
    xla_flags.known({KNOWN: "2", MADE_UP: "1"}, cache)
    monkeypatch.setattr(xla_flags, "_contains", lambda *a: pytest.fail("searched the library again"))
    assert xla_flags.known({KNOWN: "2", MADE_UP: "1"}, cache) == {KNOWN: True, MADE_UP: False}
    # Another jaxlib (its library changed): the cache no longer applies.
    data = json.loads(cache.read_text())
    cache.write_text(json.dumps({**data, "key": "jaxlib 0.0.1", "flags": {MADE_UP: True}}))
    monkeypatch.undo()
    assert xla_flags.known({MADE_UP: "1"}, cache) == {MADE_UP: False}


@pytest.mark.e2e  # a fresh Python starting XLA per flag
def test_flag_probe_fallback(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Without a library to search, each flag is tried once in a subprocess (an unknown one aborts XLA)."""
    pytest.importorskip("jax")
    monkeypatch.setattr(xla_flags, "libraries", lambda: [])
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    cache = tmp_path / "flags.json"
    assert xla_flags.known({KNOWN: "1", MADE_UP: "1"}, cache) == {KNOWN: True, MADE_UP: False}
    monkeypatch.setattr(xla_flags, "probe", lambda name, value: pytest.fail("probed again"))
    assert xla_flags.known({MADE_UP: "1"}, cache) == {MADE_UP: False}


SETUP_WITH_MADE_UP_FLAG = f"""
import os, sys
{{before}}
from robustrack.sim import backend_jax
backend_jax.XLA_FLAG_VALUES["{MADE_UP}"] = lambda: "1"
jax = backend_jax.setup()
assert len(jax.devices()) == 3, jax.devices()  # XLA started: the made-up flag did not abort it
assert "{MADE_UP}" not in os.environ["XLA_FLAGS"], os.environ["XLA_FLAGS"]
assert "--{KNOWN}=3" in os.environ["XLA_FLAGS"], os.environ["XLA_FLAGS"]
assert backend_jax.FLAG_REPORT["skipped"] == ["{MADE_UP} (unknown to the installed jaxlib)"], backend_jax.FLAG_REPORT
assert jax.config.jax_enable_x64
print("ok")
"""


@pytest.mark.e2e
@pytest.mark.parametrize("before", ["", "import cvxpy  # imports jax, which must not stop the flags"])
def test_setup_skips_an_unknown_flag_and_sets_known_ones(tmp_path: Path, before: str) -> None:
    pytest.importorskip("jax")
    env = {"ROBUSTRACK_JAX_HOST_DEVICES": "3", "ROBUSTRACK_JAX_CACHE": str(tmp_path)}
    res = _python(SETUP_WITH_MADE_UP_FLAG.replace("{before}", before), env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    assert (tmp_path / "robustrack_xla_flags.json").exists()


@pytest.mark.e2e
def test_a_run_reports_a_skipped_flag(tmp_path: Path) -> None:
    """``run --json``'s run.xla_flags_skipped names the flag (a 0.05 s JAX run in a subprocess).

    In mode perfect: without the filter XLA compiles a program of about half the time, in a cache that starts empty.
    """
    pytest.importorskip("jax")
    code = f"""
    import json
    from robustrack.sim import backend_jax
    from robustrack.sim import runner
    from robustrack.config.scenario import Scenario
    backend_jax.XLA_FLAG_VALUES["{MADE_UP}"] = lambda: "1"
    sc = Scenario(mode="perfect").with_overrides(simulation={{"duration_s": 0.05, "trials": 1}})
    print(json.dumps(runner.execute(sc, None, backend="jax")["run"]["xla_flags_skipped"]))
    """
    res = _python(code, env={"ROBUSTRACK_JAX_CACHE": str(tmp_path)})
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads(res.stdout.strip().splitlines()[-1]) == [f"{MADE_UP} (unknown to the installed jaxlib)"]


@pytest.fixture
def restore_forms() -> Iterator[None]:
    yield
    primitives.configure("")


def test_platform_table_and_its_override(restore_forms: None, monkeypatch: pytest.MonkeyPatch) -> None:
    library, elementwise = (
        dict.fromkeys(primitives.PRIMITIVES, "library"),
        dict.fromkeys(primitives.PRIMITIVES, "elementwise"),
    )
    default = primitives.configure("")
    assert default == {"numpy": library, "xla-cpu": elementwise, "xla-gpu": library, "other": library}
    assert primitives.platform(np) == "numpy"
    assert primitives.platform(namespace(tl.wrap(np.zeros((3, 2)), np))) == "numpy"  # trials last on numpy
    assert all(f == library for f in primitives.configure("library").values())
    got = primitives.configure("xla-gpu:elementwise, xla-cpu:cholesky=library, sincos=library")
    assert got["xla-gpu"] == {**elementwise, "sincos": "library"}
    assert got["xla-cpu"] == {**elementwise, "cholesky": "library", "sincos": "library"}
    assert got["numpy"] == library
    monkeypatch.setenv("ROBUSTRACK_PRIMITIVES", "numpy:matmul=elementwise")
    assert primitives.configure()["numpy"] == {**library, "matmul": "elementwise"}
    assert primitives.forms() == primitives.configure()
    for bad in ("gpu:library", "cholesky=fast", "qr=library", "xla-cpu:"):
        with pytest.raises(ValueError, match="ROBUSTRACK_PRIMITIVES"):
            primitives.configure(bad)


def _steps() -> dict[str, np.ndarray]:
    # 0.2 s: every primitive runs at every step; the elementwise forms are slow on numpy.
    sc = Scenario().with_overrides(simulation={"trials": 3, "duration_s": 0.2})
    sink = Collect()
    simulate.run(sc, [sink])
    return {k: sink[k] for k in ("x_hat", "P_diag", "u", "q", "nees")}


def test_dispatch_follows_the_table(restore_forms: None, monkeypatch: pytest.MonkeyPatch) -> None:
    """On numpy the library forms run by default, the elementwise ones when the override asks, with equal results."""
    calls: Counter[str] = Counter()
    for name in ("sincos_poly", "cholesky_columns", "matmul_unrolled", "weighted_cov_unrolled"):
        original = getattr(primitives, name)
        monkeypatch.setattr(primitives, name, lambda *a, _f=original, _n=name: calls.update([_n]) or _f(*a))
    primitives.configure("")
    ref = _steps()
    assert not calls
    primitives.configure("numpy:elementwise")
    got = _steps()
    assert set(calls) == {"sincos_poly", "cholesky_columns", "matmul_unrolled", "weighted_cov_unrolled"}
    for k in ref:
        np.testing.assert_allclose(got[k], ref[k], rtol=1e-9, atol=1e-12, err_msg=k)
    calls.clear()
    primitives.configure("numpy:sincos=elementwise")
    _steps()
    assert set(calls) == {"sincos_poly"}


def test_library_forms_on_jax_equal_numpy(restore_forms: None) -> None:
    """The forms an XLA GPU takes, run on XLA CPU: equal to numpy; a change of forms is a new compiled program."""
    pytest.importorskip("jax")
    sc = Scenario().with_overrides(simulation={"trials": 3, "duration_s": 1.0})
    ref = _records(sc, "numpy")
    primitives.configure("")
    elementwise, r1 = _records(sc, "jax")
    primitives.configure("xla-cpu:library")
    library, r2 = _records(sc, "jax")
    primitives.configure("")
    again, r3 = _records(sc, "jax")
    assert r1["primitives"] == r3["primitives"] == dict.fromkeys(primitives.PRIMITIVES, "elementwise")
    assert r2["primitives"] == dict.fromkeys(primitives.PRIMITIVES, "library")
    for name in ("x_hat", "P_diag", "u", "q"):
        np.testing.assert_allclose(library[name], ref[0][name], rtol=0, atol=1e-10, err_msg=name)
        np.testing.assert_array_equal(again[name], elementwise[name])
    # Rounding tells the two programs apart (a compiled program reused across forms would give equal bits).
    assert any(not np.array_equal(library[n], elementwise[n]) for n in ("x_hat", "P_diag", "u"))


@pytest.mark.unit
def test_a_covariance_past_the_elementwise_limit_is_one_product_on_xla_cpu(restore_forms: None) -> None:
    """Where the table asks for the elementwise covariance (XLA CPU), it is taken up to COV_ELEMENTWISE_MAX states
    (the paper's arm: 9) and one product above it (the 3-link arm's 14: as fast, compiles 15 % shorter), with the
    product's numbers; traced, not compiled."""
    pytest.importorskip("jax")
    from robustrack.sim import backend_jax

    jax = backend_jax.setup()
    primitives.configure("")
    w = jax.numpy.asarray(np.linspace(0.1, 1.0, 29))
    for m, product in ((9, False), (primitives.COV_ELEMENTWISE_MAX, False), (14, True)):
        dev = np.random.default_rng(m).normal(size=(3, 29, m))
        jaxpr = str(jax.make_jaxpr(primitives.weighted_cov)(jax.numpy.asarray(dev), w))
        assert ("dot_general" in jaxpr) == product, m
        want = np.einsum("n,tna,tnb->tab", np.asarray(w), dev, dev)
        got = np.asarray(primitives.weighted_cov(jax.numpy.asarray(dev), w))
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-14)
        np.testing.assert_array_equal(got, np.swapaxes(got, -1, -2))


def _records(sc: Scenario, backend: str) -> tuple[Collect, dict[str, object]]:
    sink = Collect()
    result = simulate.run(sc, [sink], backend=backend)
    return sink, result.extras
