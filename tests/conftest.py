"""Shared helpers for the tests."""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import io
import os
import signal
import subprocess
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

from robustrack.config.scenario import Scenario


class Collect:
    """A simulation sink that keeps every chunk (tests only; runs are short)."""

    def __init__(self) -> None:
        self.chunks: list[dict[str, np.ndarray]] = []

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        self.chunks.append(chunk)

    def __getitem__(self, name: str) -> np.ndarray:
        return np.concatenate([c[name] for c in self.chunks])


@pytest.fixture
def short_filter() -> Scenario:
    """The paper's both-sensor scenario, 2 s long."""
    return Scenario().with_overrides(simulation={"duration_s": 2.0})


#: ``python -m robustrack`` as a process with SIGINT's default disposition, whatever the test runner's is. A
#: background job of a non-interactive shell starts with SIGINT ignored, an ignored signal survives exec, and
#: robustrack keeps it ignored (as a background job's should be), so a test that sends SIGINT starts the CLI
#: through this: a small Python restores the default, then execs the CLI. No preexec_fn: it would force a plain
#: fork of this multi-threaded test process.
CLI_DEFAULT_SIGINT = [
    sys.executable,
    "-c",
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    "os.execv(sys.executable, [sys.executable, '-m', 'robustrack', *sys.argv[1:]])",
]


@dataclasses.dataclass(frozen=True)
class CliResult:
    """What a finished CLI call left: like ``subprocess.CompletedProcess`` (text), for in-process calls."""

    args: tuple[str, ...]
    returncode: int
    stdout: str
    stderr: str

    @property
    def exit_code(self) -> int:
        """The exit code, by the name Typer's ``CliRunner`` result gives it."""
        return self.returncode

    @property
    def output(self) -> str:
        """stdout then stderr, as ``CliRunner``'s result mixes them (for messages; parse ``stdout``)."""
        return self.stdout + self.stderr


def cli(*args: str, env: dict[str, str] | None = None, cwd: Path | None = None) -> CliResult:
    """Run ``robustrack ARGS`` in this process, as the console script would, and return its code and streams.

    For the cases where nothing needs a second process (validation, options, payloads, gain files): the same
    entry point (``robustrack.cli.app.main``, so usage errors, exit codes and one-line messages are the real ones),
    with the environment of a pipe (80 columns) plus ``env``, in ``cwd``. Python warnings are appended to stderr
    as a process would print them. An exception the CLI lets escape propagates (a process would show its
    traceback). Signal handlers and the interrupt module's state are restored afterwards.
    """
    from robustrack.cli import app as cli_module
    from robustrack.core import interrupt

    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.ExitStack() as stack:
        mp = stack.enter_context(pytest.MonkeyPatch.context())
        for name, value in {"COLUMNS": "80", **(env or {})}.items():
            mp.setenv(name, value)
        if cwd is not None:
            mp.chdir(cwd)
        mp.setattr(sys, "argv", ["robustrack", *args])
        caught = stack.enter_context(warnings.catch_warnings(record=True))
        warnings.simplefilter("default")
        stack.enter_context(contextlib.redirect_stdout(out))
        stack.enter_context(contextlib.redirect_stderr(err))
        try:
            cli_module.main()
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        finally:
            for sig, handler in saved.items():
                signal.signal(sig, handler)
            interrupt.clear()
            interrupt._installed = False
    text = err.getvalue() + "".join(warnings.formatwarning(w.message, w.category, w.filename, w.lineno) for w in caught)
    return CliResult(tuple(args), code, out.getvalue(), text)


def one_error(res: CliResult | subprocess.CompletedProcess, code: int, *needles: str) -> None:
    """Exit ``code``, no traceback, and exactly one 'error:' line; every needle is in stderr."""
    text = (res.stdout or "") + res.stderr
    assert res.returncode == code, text
    assert "Traceback" not in text and "Exception ignored" not in text, text
    errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, res.stderr
    for needle in needles:
        assert needle in res.stderr, res.stderr


#: The test layers (docs/testing.md). A test's layer is its closest layer marker: its module's ``pytestmark``, or
#: its own, which overrides the module's (a module of component tests may hold e2e ones). ``-m "not e2e"`` is exact
#: because e2e is never overridden by another layer (the check below).
LAYERS = {
    "unit": "maths against closed forms, invariants and independent implementations; no files, no CLI",
    "component": "one module's behaviour in this process: files, the CLI called in-process, a local Dask",
    "e2e": "a whole command as a user runs it, or what needs a process or an engine: the CLI in a subprocess "
    "(signals, full disks, locks between processes, the console script), a Dask cluster, Slurm, whole studies, "
    "the reproduction, every figure kind",
}


def pytest_configure(config: pytest.Config) -> None:
    for name, what in LAYERS.items():
        config.addinivalue_line("markers", f"{name}: {what}")
    config.addinivalue_line(
        "markers",
        "alone: timing-sensitive (a signal's 2-s deadline): nothing else runs while it does, on any xdist worker",
    )


def layer(item: pytest.Item) -> str | None:
    """The test's layer: its closest layer marker (None without one)."""
    return next((m.name for m in item.iter_markers() if m.name in LAYERS), None)


def _alone(item: pytest.Item | None) -> bool:
    return item is not None and item.get_closest_marker("alone") is not None


def _uses_a_module_fixture(item: pytest.Item) -> bool:
    """Whether the test asks for a module-scoped fixture (an expensive result its module's tests share)."""
    info = getattr(item, "_fixtureinfo", None)
    defs = info.name2fixturedefs.values() if info is not None else []
    return any(d and d[-1].scope == "module" for d in defs)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Refuse a test without a layer or an e2e test overridden; xdist groups: the ``alone`` tests, and per module
    the tests that share a module-scoped fixture (under ``--dist loadgroup`` each group runs on one worker)."""
    wrong = []
    for item in items:
        found = layer(item)
        if found is None:
            wrong.append(f"{item.nodeid}: no layer")
        elif found != "e2e" and item.get_closest_marker("e2e") is not None:
            wrong.append(f"{item.nodeid}: {found} inside an e2e module ('-m \"not e2e\"' would drop it)")
        if _alone(item):
            item.add_marker(pytest.mark.xdist_group("alone"))
        elif item.get_closest_marker("xdist_group") is None and _uses_a_module_fixture(item):
            # Its module's fixture is computed once per worker that needs it: these tests share one worker.
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
    if wrong:
        raise pytest.UsageError(
            "every test needs one layer marker (" + ", ".join(LAYERS) + "):\n  " + "\n  ".join(wrong)
        )
    items[:] = _longest_first(items)


def _unit(item: pytest.Item) -> str:
    """What xdist schedules as one piece under ``--dist loadgroup``: the test's group, else the test."""
    mark = item.get_closest_marker("xdist_group")
    return str(mark.args[0] if mark.args else mark.kwargs.get("name", "")) if mark else item.nodeid


def _longest_first(items: list[pytest.Item]) -> list[pytest.Item]:
    """Items by scheduling unit (each unit's items together and in order): the real Slurm's group first (it mostly
    waits on jobs, beside the other worker's tests), then units with an e2e test (the long ones), then the rest,
    and the ``alone`` group last. xdist hands units out in this order as workers come free, so the long ones start
    early and the short ones even out the end; and the ``alone`` block, which waits for the other worker's test
    in progress before it starts, waits behind a short test."""
    units: dict[str, list[pytest.Item]] = {}
    for item in items:
        units.setdefault(_unit(item), []).append(item)

    def rank(name: str) -> int:
        if name == "alone":
            return 3
        if name == "slurm":
            return 0
        return 1 if any(layer(i) == "e2e" for i in units[name]) else 2

    return [item for name in sorted(units, key=rank) for item in units[name]]


#: The gate and lock files this worker holds exclusively while it runs a block of consecutive ``alone`` tests.
_exclusive: list[IO[str]] = []


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    """Run ``alone`` tests with no other test running on any xdist worker; other tests side by side.

    A readers-writer lock between the workers (files in the run's shared temporary folder): other tests hold it
    shared, from their fixtures' setup to their teardown; a block of consecutive ``alone`` tests holds it
    exclusively (one wait for the other worker's running test, not one per test). A gate in front keeps the
    exclusive request from waiting behind an endless stream of shared ones (flock does not queue).
    """
    folder = item.config._tmp_path_factory.getbasetemp()  # type: ignore[attr-defined]
    shared = folder.parent if os.environ.get("PYTEST_XDIST_WORKER") else folder
    if not _alone(item):
        with open(shared / "alone.gate", "a") as gate, open(shared / "alone.lock", "a") as lock:
            fcntl.flock(gate, fcntl.LOCK_SH)
            fcntl.flock(lock, fcntl.LOCK_SH)
            fcntl.flock(gate, fcntl.LOCK_UN)
            yield
        return
    if not _exclusive:
        for name in ("alone.gate", "alone.lock"):
            _exclusive.append(open(shared / name, "a"))  # noqa: SIM115 (held across tests, closed below)
            fcntl.flock(_exclusive[-1], fcntl.LOCK_EX)
    try:
        yield
    finally:
        if not _alone(nextitem):  # the block ends: closing the files releases the locks
            while _exclusive:
                _exclusive.pop().close()


def metrics_of(sc: Any, backend: str, sinks: tuple = (), **kw: Any) -> tuple[list, dict, Any]:
    """Per-trial and run-level metrics of ``sc`` on ``backend`` (and the run's result)."""
    from robustrack.loop.metrics import MetricsAccumulator
    from robustrack.sim import simulate, system

    composed = system.compose([sc])
    p, dt = composed.params, sc.simulation.dt_s
    acc = MetricsAccumulator(
        composed.n_records, composed.trials, dt, p.filter, layout=composed.layout, pose=composed.pose
    )
    acc.set_truth(composed.trial.truth)
    result = simulate.run_system(composed, [acc, *sinks], backend=backend, **kw)
    return acc.per_trial(result.status(dt)), acc.run_level(), result


def assert_same_metrics(ours: list[dict], theirs: list[dict]) -> None:
    """Every per-trial metric of two runs equal to 1e-9 (relative), None in the same places."""
    for a, b in zip(ours, theirs, strict=True):
        assert a.keys() == b.keys()
        for key, va in a.items():
            vb = b[key]
            if isinstance(va, dict):
                assert va.keys() == vb.keys()
                for sub in va:
                    assert (va[sub] is None) == (vb[sub] is None), (key, sub)
                    if va[sub] is not None:
                        assert vb[sub] == pytest.approx(va[sub], rel=1e-9, abs=1e-12), (key, sub)
            elif isinstance(va, float):
                assert vb == pytest.approx(va, rel=1e-9, abs=1e-12), key
            else:
                assert va == vb, key
