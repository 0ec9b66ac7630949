"""The CLI's failure paths: signals, bad output paths, full disks, hostile files: one message, the exit code, no loss.

Every test checks the exit code, the message, that there is no traceback,
and what is on disk. The documented codes: 2 a bad input or output path
(before any simulation), 1 a run that fails (every trial, a full disk, no
certified gain), 130/143 SIGINT/SIGTERM.

What needs no second process runs in this one (component: ``conftest.cli``,
the CLI's entry point with its exit codes, messages and usage errors, in 80
columns): hostile scenario files and options, gain files, output paths the
run refuses before its work (read-only, no permission, a FIFO, a file
robustrack did not write, a partial another run holds: ``flock`` locks an
open file description, so this process's lock refuses an in-process run as
another process's would), damaged logs, JSON and the summary table. The rest
runs ``python -m robustrack`` in a subprocess (``@pytest.mark.e2e``): real
signals sent to a child whose SIGINT handler is the default one, SIGKILL,
a full tmpfs, two real runs at one path, a closed pipe or /dev/full as
stdout, and the installed console script. Those that time a deadline
(``seconds < 2``) are ``alone``. No fixed sleeps: each waits for the state
it needs (a partial file's records, the worker processes, a compiled
program in JAX's cache, a library loaded) with a deadline.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import CLI_DEFAULT_SIGINT, cli, one_error

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "robustrack"]


def rr(*args: str, env: dict[str, str] | None = None, timeout: float = 300, cwd: Path | None = None):
    """Run the CLI in a subprocess to completion; return the CompletedProcess (text)."""
    return subprocess.run(
        [*CLI, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "COLUMNS": "80", **(env or {})},
        cwd=cwd,
    )


def _md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


def _start(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [*CLI_DEFAULT_SIGINT, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
    )


def _wait_for(predicate: Callable[[], bool], timeout: float = 60.0, proc: subprocess.Popen | None = None) -> None:
    """Poll ``predicate`` until it holds; fail after ``timeout`` s, or at once when ``proc`` has exited."""
    t0 = time.monotonic()
    while not predicate():
        if proc is not None and proc.poll() is not None:
            _, err = proc.communicate()
            raise AssertionError(f"the run ended (exit {proc.returncode}) before the state the test waits for: {err}")
        if time.monotonic() - t0 > timeout:
            raise TimeoutError("the run never reached the state the test waits for")
        time.sleep(0.02)


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except FileNotFoundError:
        return -1


#: A partial log past this size holds records (its HDF5 header alone is about 100 bytes): the simulation loop runs.
RECORDS_ARRIVING = 16_000


def _loaded(proc: subprocess.Popen, library: str) -> bool:
    """Whether the process has mapped a shared library whose path holds ``library`` (Linux: /proc/PID/maps)."""
    try:
        return library in Path(f"/proc/{proc.pid}/maps").read_text()
    except OSError:
        return False


def _interrupt(proc: subprocess.Popen, sig: int) -> tuple[int, float, str]:
    """Send ``sig``; return (exit code, seconds until exit, stderr)."""
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        raise AssertionError(f"no exit 30 s after {signal.Signals(sig).name}: {err}") from None
    return proc.returncode, time.monotonic() - t0, err


@pytest.fixture(scope="module")
def old_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete log of one step (the shortest run): interrupted runs at its path must leave it as it is."""
    path = tmp_path_factory.mktemp("old") / "x.h5"
    res = cli("run", "--duration", "0.01", "--out", str(path))
    assert res.returncode == 0, res.stderr
    return path


def _mp_processes() -> set[int]:
    """Pids of multiprocessing's helper processes (forkserver, its workers, resource tracker) on the machine."""
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    return {int(line.split()[0]) for line in out.splitlines()[1:] if "from multiprocessing" in line}


def _descendants(pid: int) -> set[int]:
    """Pids of every process below ``pid`` (read before it dies: its children are then re-parented)."""
    out = subprocess.run(["ps", "-eo", "pid,ppid"], capture_output=True, text=True).stdout
    children: dict[int, list[int]] = {}
    for line in out.splitlines()[1:]:
        child, parent = (int(x) for x in line.split())
        children.setdefault(parent, []).append(child)
    found, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            found.add(c)
            todo.append(c)
    return found


def _helpers(proc: subprocess.Popen) -> set[int]:
    """This run's multiprocessing helpers (other programs on the machine may start theirs meanwhile)."""
    return _mp_processes() & _descendants(proc.pid)


def _gone(pids: set[int], timeout: float = 5.0) -> bool:
    t0 = time.monotonic()
    while pids & _mp_processes():
        if time.monotonic() - t0 > timeout:
            return False
        time.sleep(0.1)
    return True


def _copy(src: Path, dst_dir: Path) -> Path:
    dst = dst_dir / src.name
    dst.write_bytes(src.read_bytes())
    return dst


# --- signals ----------------------------------------------------------------------------------------------


SIGNAL_CASES = {
    "numpy SIGINT": (["--backend", "numpy"], signal.SIGINT, 130),
    "numpy SIGTERM": (["--backend", "numpy"], signal.SIGTERM, 143),
    "numpy workers SIGINT": (["--backend", "numpy", "--trials", "64", "--workers", "2"], signal.SIGINT, 130),
    "numpy workers SIGTERM": (["--backend", "numpy", "--trials", "64", "--workers", "2"], signal.SIGTERM, 143),
}


@pytest.mark.e2e
@pytest.mark.alone
@pytest.mark.parametrize("case", sorted(SIGNAL_CASES))
def test_signal_stops_the_run_promptly_and_keeps_the_old_log(case: str, old_log: Path, tmp_path: Path) -> None:
    args, sig, code = SIGNAL_CASES[case]
    workers = "--workers" in args
    log = _copy(old_log, tmp_path)
    before = _md5(log)
    proc = _start("run", *args, "--duration", "100", "--out", str(log))
    partial = log.with_name(log.name + ".partial")
    # Into the simulation loop: records arrive in the partial (and, with workers, the forkserver and both workers
    # are up: the three pids below must be gone after the signal).
    _wait_for(lambda: _size(partial) > RECORDS_ARRIVING and (not workers or len(_helpers(proc)) >= 3), proc=proc)
    ours = _helpers(proc)
    rc, seconds, err = _interrupt(proc, sig)
    assert rc == code and seconds < 2.0, (rc, seconds, err)
    assert err.strip().splitlines()[-1].startswith("interrupted: no log written"), err
    assert "Traceback" not in err and "Exception ignored" not in err and "leaked" not in err, err
    assert _md5(log) == before and not partial.exists()
    assert _gone(ours), "worker processes outlived the run"


@pytest.mark.e2e
def test_sigkill_of_a_run_with_workers_leaves_no_worker_behind(tmp_path: Path) -> None:
    proc = _start("run", "--trials", "64", "--workers", "2", "--duration", "100", "--out", str(tmp_path / "k.h5"))
    # The forkserver and two workers (and the resource tracker) started.
    _wait_for(lambda: len(_helpers(proc)) >= 3, proc=proc)
    ours = _helpers(proc)
    assert len(ours) >= 3
    proc.kill()
    proc.communicate()
    assert _gone(ours), "worker processes outlived a SIGKILLed run"


def _jax_run(tmp_path: Path, cache: Path, log: Path) -> subprocess.Popen:
    return _start(
        "run", "--backend", "jax", "--duration", "2000", "--out", str(log), env={"ROBUSTRACK_JAX_CACHE": str(cache)}
    )


def _programs(cache: Path) -> list[str]:
    """The compiled programs in JAX's persistent cache (its files end in '-cache'; robustrack's own do not)."""
    try:
        return [n for n in os.listdir(cache) if n.endswith("-cache")]
    except OSError:
        return []


@pytest.mark.e2e
@pytest.mark.alone
def test_sigint_during_jax_compilation_stops_within_2_s(old_log: Path, tmp_path: Path) -> None:
    pytest.importorskip("jax")
    log = _copy(old_log, tmp_path)
    before = _md5(log)
    cache = tmp_path / "empty-cache"  # an empty cache: the run compiles
    proc = _jax_run(tmp_path, cache, log)
    # JAX is set up and its runtime warmed up (the warm-up's programs, jit__lambda, are cached): the run's own
    # programs are being compiled (the chunk program, a cold compilation of over 10 s here, comes last).
    _wait_for(lambda: any(not n.startswith("jit__lambda") for n in _programs(cache)), proc=proc)
    rc, seconds, err = _interrupt(proc, signal.SIGINT)
    assert rc == 130 and seconds < 2.0, (rc, seconds, err)
    assert "interrupted: no log written" in err and "Traceback" not in err
    assert _md5(log) == before and not log.with_name("x.h5.partial").exists()
    assert not [n for n in _programs(cache) if n.startswith("jit_run_chunk")], "the signal came after compilation"


@pytest.mark.e2e
@pytest.mark.alone
def test_sigint_after_jax_compilation_stops_within_2_s(old_log: Path, tmp_path: Path) -> None:
    pytest.importorskip("jax")
    cache = tmp_path / "cache"
    # A process of its own: JAX sets its cache folder once per process.
    warm = rr("run", "--backend", "jax", "--duration", "1", "--no-log", env={"ROBUSTRACK_JAX_CACHE": str(cache)})
    assert warm.returncode == 0, warm.stderr
    log = _copy(old_log, tmp_path)
    before = _md5(log)
    partial = log.with_name("x.h5.partial")
    proc = _jax_run(tmp_path, cache, log)
    _wait_for(lambda: _size(partial) > 100_000, proc=proc)  # records arriving: compiled
    rc, seconds, err = _interrupt(proc, signal.SIGINT)
    assert rc == 130 and seconds < 2.0, (rc, seconds, err)
    assert "interrupted: no log written" in err and "Traceback" not in err and "Segmentation" not in err
    assert _md5(log) == before and not partial.exists()


@pytest.mark.e2e
def test_a_partial_left_by_sigkill_is_taken_over_by_the_next_run(tmp_path: Path) -> None:
    log = tmp_path / "k.h5"
    partial = tmp_path / "k.h5.partial"
    proc = _start("run", "--duration", "100", "--out", str(log))
    _wait_for(lambda: partial.is_file() and partial.read_bytes()[:4] == b"\x89HDF", proc=proc)  # the log begun
    proc.kill()
    proc.communicate()
    assert partial.exists() and not log.exists()  # what SIGKILL leaves (README: "what a killed run leaves")
    res = cli("run", "--duration", "0.01", "--out", str(log))  # the next run: in this process
    assert res.returncode == 0, res.stderr
    assert log.exists() and not partial.exists()
    with h5py.File(log) as f:
        assert bool(f.attrs["complete"])


@pytest.mark.e2e
@pytest.mark.alone
def test_sigint_during_reproduce_names_the_complete_outputs(tmp_path: Path) -> None:
    out = tmp_path / "rep"
    proc = _start(
        "reproduce",
        "--out",
        str(out),
        "--trials",
        "2",
        "--duration",
        "10",
        "--configs",
        str(ROOT / "configs"),
        "--backend",
        "numpy",
        "--samples",
        "1000",
    )
    # Gains and the perfect case done, the both-sensor run (2 trials of 10 s) begun.
    _wait_for(lambda: (out / "both_sensors.h5.partial").exists(), timeout=120, proc=proc)
    rc, seconds, err = _interrupt(proc, signal.SIGINT)
    assert rc == 130 and seconds < 2.0, (rc, seconds, err)
    last = err.strip().splitlines()[-1]
    assert last.startswith("interrupted: complete outputs:") and "report.md not written" in last, err
    for name in ("gain.yaml", "paper_gain.yaml", "perfect.h5"):
        assert str(out / name) in last and (out / name).is_file()
    assert not list(out.glob("*.partial")) and not (out / "report.md").exists()


@pytest.mark.e2e
@pytest.mark.alone
def test_sigterm_during_synth_gain_writes_no_gain_file(tmp_path: Path) -> None:
    out = tmp_path / "g.yaml"
    proc = _start("synth-gain", "--samples", "200000", "--out", str(out))
    _wait_for(lambda: _loaded(proc, "clarabel"), proc=proc)  # cvxpy and its solver imported: sampling or solving
    rc, seconds, err = _interrupt(proc, signal.SIGTERM)
    assert rc == 143 and seconds < 2.0, (rc, seconds, err)
    assert err.strip().splitlines()[-1] == "interrupted: no gain file written", err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.e2e
@pytest.mark.alone
def test_sigint_during_plot_leaves_only_complete_figures(old_log: Path, tmp_path: Path) -> None:
    logs = []
    for i in range(12):  # twelve logs of different names (one name twice would be refused: figures collide)
        logs.append(tmp_path / f"log{i}.h5")
        logs[-1].write_bytes(old_log.read_bytes())
    out = tmp_path / "figures"
    proc = _start("plot", *map(str, logs), "--out", str(out))
    # Some figures written, more to come (five a log).
    _wait_for(lambda: out.is_dir() and any(out.glob("*.png")), timeout=60, proc=proc)
    rc, seconds, err = _interrupt(proc, signal.SIGINT)
    assert rc == 130 and seconds < 2.0, (rc, seconds, err)
    assert err.strip().splitlines()[-1].startswith("interrupted: "), err
    assert not list(out.glob("*.partial"))
    for png in out.glob("*.png"):  # every figure left is whole: PNG signature to IEND
        data = png.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and data.rstrip(b"\x00")[-8:-4] == b"IEND", png


# --- output paths -----------------------------------------------------------------------------------------


def test_out_naming_a_directory_is_refused_before_the_run(tmp_path: Path) -> None:
    t0 = time.monotonic()
    res = cli("run", "--duration", "100", "--out", str(tmp_path))
    one_error(res, 2, f"{tmp_path}: is a directory")
    assert time.monotonic() - t0 < 20 and list(tmp_path.iterdir()) == []


def test_a_file_robustrack_did_not_write_is_never_replaced(tmp_path: Path) -> None:
    foreign = tmp_path / "notes.h5"
    foreign.write_text("my notes")
    one_error(cli("run", "--duration", "1", "--out", str(foreign)), 2, "is not a robustrack log")
    gain = tmp_path / "notes.yaml"
    gain.write_text("my notes: 1\n")
    one_error(cli("synth-gain", "--samples", "100", "--out", str(gain)), 2, "is not a robustrack gain file")
    assert foreign.read_text() == "my notes" and gain.read_text() == "my notes: 1\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.h5", "notes.yaml"]


@pytest.mark.parametrize("hdf5_locking", ["TRUE", "FALSE"])
def test_a_path_another_run_is_writing_is_refused(hdf5_locking: str, tmp_path: Path) -> None:
    # Another run holds the partial's lock (here: this test, as a robustrack run would). The run below is in this
    # process and still refused: flock locks belong to an open file description, and the run opens its own.
    partial = tmp_path / "x.h5.partial"
    fd = os.open(partial, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.write(fd, b"the other run's data")
    try:
        res = cli(
            "run", "--duration", "1", "--out", str(tmp_path / "x.h5"), env={"HDF5_USE_FILE_LOCKING": hdf5_locking}
        )
        one_error(res, 2, "another robustrack run is writing this log")
        assert partial.read_bytes() == b"the other run's data" and not (tmp_path / "x.h5").exists()
    finally:
        os.close(fd)


@pytest.mark.e2e
def test_two_real_runs_at_one_path_one_wins_and_the_log_is_readable(tmp_path: Path) -> None:
    log = tmp_path / "x.h5"
    partial = log.with_name("x.h5.partial")
    env = {"HDF5_USE_FILE_LOCKING": "FALSE"}
    first = _start("run", "--duration", "5", "--out", str(log), env=env)
    try:
        # The first run has locked its partial and begun the log; stopped there, it is certainly still running
        # (holding its lock) when the second one tries: no race on how long either takes to start.
        _wait_for(lambda: _size(partial) > 0, proc=first)
        first.send_signal(signal.SIGSTOP)
        second = rr("run", "--duration", "1", "--out", str(log), env=env)
        one_error(second, 2, "another robustrack run is writing")
    finally:
        first.send_signal(signal.SIGCONT)
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    assert cli("plot", str(log), "--out", str(tmp_path / "fig")).returncode == 0


def _mount_tmpfs(path: Path, size: str, options: str = "") -> bool:
    if os.geteuid() != 0:
        return False
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (f",{options}" if options else "")
    return subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True).returncode == 0


@contextlib.contextmanager
def tmpfs(path: Path, size: str, options: str = "") -> Iterator[Path]:
    if not _mount_tmpfs(path, size, options):
        pytest.skip("needs root and tmpfs (mount -t tmpfs) for a real small or read-only filesystem")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def test_read_only_filesystem_is_refused_before_the_run(tmp_path: Path) -> None:
    with tmpfs(tmp_path / "ro", "1m", "ro") as ro:
        res = cli("run", "--duration", "100", "--out", str(ro / "x.h5"))
        one_error(res, 2, "read-only")


def test_missing_permission_is_refused_before_the_run(tmp_path: Path) -> None:
    target = tmp_path / "locked"
    target.mkdir(mode=0o555)
    immutable = False
    if os.geteuid() == 0:  # root ignores modes; an immutable directory refuses it too (EPERM)
        immutable = subprocess.run(["chattr", "+i", str(target)], capture_output=True).returncode == 0
        if not immutable:
            pytest.skip("running as root and chattr +i is not available here")
    try:
        res = cli("run", "--duration", "100", "--out", str(target / "x.h5"))
        one_error(res, 2, "permission denied")
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(target)], capture_output=True)


@pytest.mark.e2e
def test_full_disk_mid_run_removes_the_partial_and_says_so(tmp_path: Path) -> None:
    with tmpfs(tmp_path / "small", "1m") as small:
        # Fits the pre-run estimate (compressed about 0.8x), not the disk.
        res = rr("run", "--duration", "20", "--trials", "2", "--out", str(small / "x.h5"))
        one_error(res, 1, f"no space left on device writing {small / 'x.h5'}")
        assert list(small.iterdir()) == []
        # A run that clearly cannot fit is refused before it starts, with what shrinks it.
        res = cli("run", "--duration", "100", "--trials", "50", "--out", str(small / "y.h5"))  # no work: in here
        one_error(res, 2, "--log-every", "log_float32", "--no-log")
        assert list(small.iterdir()) == []


@pytest.mark.e2e
def test_full_disk_inside_hdf5_itself_is_one_error_not_a_crash(tmp_path: Path) -> None:
    """With the free-space check disabled, HDF5 meets ENOSPC itself: still one exception, no segfault, no file."""
    with tmpfs(tmp_path / "small", "1m") as small:
        code = (
            "import sys; from pathlib import Path\n"
            "from robustrack.config.scenario import Scenario; from robustrack.io.log import LogWriter\n"
            "from robustrack.io.outpath import DiskFullError; from robustrack.sim.runner import execute\n"
            "LogWriter.SPACE_MARGIN = -(1 << 40)\n"
            "try:\n"
            "    execute(Scenario().with_overrides(simulation={'duration_s': 10, 'trials': 8}), Path(sys.argv[1]))\n"
            "except DiskFullError as e:\n"
            "    print('caught', e)\n"
        )
        res = subprocess.run([sys.executable, "-c", code, str(small / "z.h5")], capture_output=True, text=True)
        assert res.returncode == 0 and res.stdout.startswith("caught no space left on device"), res.stderr
        assert res.stderr == "" and list(small.iterdir()) == []


def test_a_foreign_or_symlinked_partial_file_is_never_destroyed(tmp_path: Path) -> None:
    user = tmp_path / "notes.h5.partial"
    user.write_text("user data keep me")
    one_error(cli("run", "--duration", "1", "--out", str(tmp_path / "notes.h5")), 2, "not a partial file robustrack")
    assert user.read_text() == "user data keep me"
    precious = tmp_path / "precious.txt"
    precious.write_text("precious")
    (tmp_path / "sym.h5.partial").symlink_to(precious)
    one_error(cli("run", "--duration", "1", "--out", str(tmp_path / "sym.h5")), 2, "symbolic link")
    assert precious.read_text() == "precious" and not (tmp_path / "sym.h5").exists()


@pytest.mark.parametrize("command", ["run", "synth-gain"])
def test_a_fifo_as_output_is_refused_at_once(command: str, tmp_path: Path) -> None:
    fifo = tmp_path / ("f.h5" if command == "run" else "f.yaml")
    os.mkfifo(fifo)
    # Both ends held open with a few bytes in the pipe: a run that opened the FIFO would read them and fail the
    # test, not block this process forever (there is no subprocess timeout in here).
    ends = os.open(fifo, os.O_RDWR | os.O_NONBLOCK)
    os.write(ends, b"not a log")
    args = ["run", "--duration", "1"] if command == "run" else ["synth-gain", "--samples", "100"]
    t0 = time.monotonic()
    try:
        one_error(cli(*args, "--out", str(fifo)), 2, "not a regular file")
    finally:
        os.close(ends)
    assert time.monotonic() - t0 < 30


@pytest.mark.parametrize("out", [".", ""])
def test_an_output_without_a_file_name_is_refused(out: str, tmp_path: Path) -> None:
    one_error(cli("run", "--duration", "1", "--out", out, cwd=tmp_path), 2, "is a directory")


@pytest.mark.e2e
def test_synth_gain_on_a_full_disk_is_one_error_not_a_crash(tmp_path: Path) -> None:
    # The pole cloud's free-space check wants twice its size plus 1 MiB: 1 MiB holds no cloud at all.
    with tmpfs(tmp_path / "small", "1m") as small:
        res = rr("synth-gain", "--samples", "500", "--out", str(small / "g.yaml"))
        one_error(res, 1, "no space left on device writing")
        assert list(small.iterdir()) == []


def test_reproduce_checks_every_output_before_any_work(tmp_path: Path) -> None:
    out = tmp_path / "rep"
    (out / "figures").mkdir(parents=True)
    (out / "figures" / "comparison.png").write_text("mine")
    t0 = time.monotonic()
    res = cli("reproduce", "--out", str(out), "--trials", "1", "--duration", "1", "--configs", str(ROOT / "configs"))
    one_error(res, 2, "comparison.png", "not a robustrack figure")
    assert time.monotonic() - t0 < 15  # refused before the synthesis
    assert sorted(p.name for p in out.rglob("*")) == ["comparison.png", "figures"]


def test_plot_refuses_inputs_whose_figures_would_collide(old_log: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    _copy(old_log, a)
    _copy(old_log, b)
    res = cli("plot", str(a / "x.h5"), str(b / "x.h5"), "--out", str(tmp_path / "fig"))
    one_error(res, 2, "the same figures")
    assert not (tmp_path / "fig").exists()


GAIN_FILE_CASES = {
    "number": ("controller: {gain_file: 5}\n", "gain_file must be the path"),
    "list": ("controller: {gain_file: [a, b]}\n", "gain_file must be the path"),
    "directory": ("controller: {gain_file: .}\n", "is a directory"),
    "K a mapping": ("controller: {gain_file: g.yaml}\n", "2x6 matrix"),
}


@pytest.mark.parametrize("case", sorted(GAIN_FILE_CASES))
def test_bad_gain_file_values_are_one_message(case: str, tmp_path: Path) -> None:
    text, reason = GAIN_FILE_CASES[case]
    (tmp_path / "g.yaml").write_text("robustrack_gain: 1\nK: {a: 1}\n")
    (tmp_path / "s.yaml").write_text(text)
    one_error(cli("run", str(tmp_path / "s.yaml"), "--no-log"), 2, reason)


def test_usage_errors_are_one_error_line() -> None:
    for args, needle in ((["run", "--duration", "abc"], "--duration"), (["nosuch"], "nosuch")):
        res = cli(*args)
        assert res.returncode == 2 and res.stderr.startswith("error: ") and needle in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and "Usage:" not in res.stderr


@pytest.mark.e2e
def test_output_to_a_closed_pipe_or_full_device_is_handled(tmp_path: Path) -> None:
    # A reader that stops early (| head -1): the run is done, no error.
    proc = subprocess.Popen(
        [*CLI, "run", "--duration", "0.01", "--no-log"], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    assert proc.stdout is not None
    proc.stdout.readline()
    proc.stdout.close()
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0 and b"Traceback" not in err, err
    with open("/dev/full", "w") as full:
        res = subprocess.run(
            [*CLI, "run", "--duration", "0.01", "--no-log", "--json"],
            stdout=full,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
        )
    one_error(res, 1, "cannot write the results to standard output")


def _console_script() -> str | None:
    """The installed ``robustrack`` command: beside this interpreter (a virtualenv's bin/), else on PATH."""
    return shutil.which("robustrack", path=os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]]))


@pytest.mark.e2e
def test_the_installed_console_script_runs_end_to_end(tmp_path: Path) -> None:
    """``robustrack`` itself (the entry point pip installs, not ``python -m``): a run, its log and its summary."""
    script = _console_script()
    if script is None:
        pytest.skip("the robustrack console script is not installed")
    res = subprocess.run(
        [script, "run", "--duration", "0.01", "--out", "x.h5"],  # a short name: the summary wraps at 80 columns
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "COLUMNS": "80"},
        cwd=tmp_path,
    )
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr
    assert "tracking_error_max_m" in res.stdout and "log: x.h5 (" in res.stdout, res.stdout
    with h5py.File(tmp_path / "x.h5") as f:
        assert bool(f.attrs["complete"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.h5"]


def test_a_run_shorter_than_one_step_is_refused() -> None:
    one_error(cli("run", "--duration", "1e-300", "--no-log"), 2, "shorter than one step")


# --- hostile input ----------------------------------------------------------------------------------------

HOSTILE_FILES = {
    "duration inf": ("simulation: {duration_s: .inf}\n", "simulation.duration_s", "finite"),
    "duration 1e9": ("simulation: {duration_s: 1e9}\n", "simulation.duration_s", "less than or equal"),
    "dt 1e-9": ("simulation: {dt_s: 1e-9}\n", "simulation.dt_s", "greater than or equal"),
    "trials 1e9": ("simulation: {trials: 1000000000}\n", "simulation.trials", "less than or equal"),
    "trials over memory": ("simulation: {trials: 10000000}\n", "simulation.trials", "GiB of memory"),
    "std 1e300": ("sensors: {position: {std_m: 1e300}}\n", "sensors.position.std_m", "less than or equal"),
    "seed 2^64": ("simulation: {seed: 18446744073709551616}\n", "simulation.seed", "2^63"),
    "nan estimate": ("prior: {a: {estimate: .nan, std: 0.06}}\n", "prior.a.estimate", "finite"),
    "inf q0": ("plant: {q0_rad: [.inf, 1.0]}\n", "plant.q0_rad.0", "finite"),
    "nan kappa": ("filter: {kappa: .nan}\n", "filter.kappa", "finite"),
    "nan omega0": ("reference: {omega0_rad_s: .nan}\n", "reference.omega0_rad_s", "finite"),
    "inf sensor std": ("sensors: {joint: {std_rad: .inf}}\n", "sensors.joint.std_rad", "finite"),
    "inf prior std": ("prior: {L1: {offset_pct: -10, std: .inf}}\n", "prior.L1.std", "finite"),
    "boolean trials": ("simulation: {trials: true}\n", "simulation.trials", "boolean"),
    "boolean duration": ("simulation: {duration_s: false}\n", "simulation.duration_s", "boolean"),
    "duplicate key": ("simulation: {trials: 2}\nsimulation: {trials: 3}\n", "", "duplicate key 'simulation'"),
    "base-60 trials": ("simulation: {trials: 1:30}\n", "simulation.trials", "got '1:30'"),  # YAML 1.1: 90
    "alias bomb": ('a: &a ["x","x"]\nb: &b [*a,*a]\nc: [*b,*b]\n', "", "aliases"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE_FILES))
def test_hostile_scenario_file_is_one_message_exit_2(case: str, tmp_path: Path) -> None:
    text, field, reason = HOSTILE_FILES[case]
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    res = cli("run", str(path), "--no-log")
    one_error(res, 2, str(path), reason, *([f"{field}:"] if field else []))


def test_duplicate_key_message_gives_both_lines(tmp_path: Path) -> None:
    path = tmp_path / "dup.yaml"
    path.write_text("mode: filter\nsimulation:\n  trials: 2\n  seed: 1\n  trials: 3\n")
    one_error(cli("run", str(path), "--no-log"), 2, "duplicate key 'trials' (first given at line 3)", "line 5")


@pytest.mark.parametrize(
    ("name", "payload", "reason"),
    [
        ("binary", bytes(range(256)) * 4, "not UTF-8 text"),
        ("utf16", "simulation: {trials: 2}\n".encode("utf-16"), "UTF-16"),
        ("nul", b"simulation:\x00 {}\n", "NUL"),
    ],
)
def test_non_text_scenario_file_is_refused(name: str, payload: bytes, reason: str, tmp_path: Path) -> None:
    path = tmp_path / f"{name}.yaml"
    path.write_bytes(payload)
    one_error(cli("run", str(path), "--no-log"), 2, str(path), reason)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--duration", "inf"], "simulation.duration_s"),
        (["--duration", "nan"], "simulation.duration_s"),
        (["--seed", str(2**64)], "--seed"),
        (["--trials", "0"], "simulation.trials"),
        (["--backend", "cuda"], "--backend"),
        (["--workers", "2", "--backend", "jax"], "--workers"),
    ],
)
def test_hostile_run_options_are_one_message_exit_2(args: list[str], needle: str) -> None:
    res = cli("run", "--no-log", *args)
    one_error(res, 2, needle)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--decay", "nan"], "--decay"),
        (["--decay", "-1"], "--decay"),
        (["--min-damping", "2"], "--min-damping"),
        (["--max-pole", "inf"], "--max-pole"),
        (["--decay", "3", "--max-pole", "2"], "--max-pole"),
        (["--samples", "5"], "--samples"),
        (["--seed", "-1"], "--seed"),
    ],
)
def test_synth_gain_options_out_of_range_are_exit_2(args: list[str], needle: str, tmp_path: Path) -> None:
    res = cli("synth-gain", *args, "--out", str(tmp_path / "g.yaml"))
    one_error(res, 2, needle)
    assert list(tmp_path.iterdir()) == []


def test_synth_gain_writes_only_a_certified_gain(tmp_path: Path) -> None:
    unstable = tmp_path / "unstable.yaml"
    unstable.write_text("robustrack_gain: 1\nK: [[3.7, 0, 2.4, 0, 0.41, 0], [0, 3.7, 0, 2.4, 0, 0.41]]\n")
    out = tmp_path / "checked.yaml"
    res = cli("synth-gain", "--check", str(unstable), "--samples", "500", "--out", str(out))
    one_error(res, 1, "no gain file was written", "--allow-uncertified")
    assert not out.exists() and not out.with_name("checked.poles.h5").exists()
    res = cli("synth-gain", "--check", str(unstable), "--samples", "500", "--out", str(out), "--allow-uncertified")
    assert res.returncode == 0 and "warning:" in res.stderr and out.exists()


def test_check_never_replaces_the_synthesised_gain(tmp_path: Path) -> None:
    assert cli("synth-gain", "--samples", "500", cwd=tmp_path).returncode == 0
    synthesised = tmp_path / "results" / "gain.yaml"
    before = synthesised.read_text()
    res = cli("synth-gain", "--check", "paper", "--samples", "500", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert synthesised.read_text() == before and (tmp_path / "results" / "paper_gain.yaml").is_file()


def test_plot_of_damaged_files_is_one_message_exit_2(old_log: Path, tmp_path: Path) -> None:
    flipped = tmp_path / "flipped.h5"
    data = bytearray(old_log.read_bytes())
    rng = np.random.default_rng(0)
    for i in rng.integers(4096, len(data), 2000):  # flip bytes past the superblock: datasets, not the header
        data[i] ^= 0xFF
    flipped.write_bytes(bytes(data))
    one_error(cli("plot", str(flipped), "--out", str(tmp_path / "f1")), 2, str(flipped))
    hollow = tmp_path / "hollow.h5"
    with h5py.File(hollow, "w") as f:
        f.attrs["robustrack_schema"] = 1
        f.attrs["complete"] = True
    one_error(cli("plot", str(hollow), "--out", str(tmp_path / "f2")), 2, "damaged or incomplete")
    assert not (tmp_path / "f1").exists() and not (tmp_path / "f2").exists()


# --- honest numbers and presentation ----------------------------------------------------------------------


def test_json_is_strict_and_uncomputable_metrics_are_null(tmp_path: Path) -> None:
    res = cli("run", "--duration", "2", "--trials", "2", "--json", "--no-log")
    assert res.returncode == 0, res.stderr

    def no_constants(name: str) -> None:
        raise ValueError(f"bare {name} in JSON")

    report = json.loads(res.stdout, parse_constant=no_constants)
    assert all(m["tracking_error_max_after_10s_m"] is None for m in report["per_trial"])
    assert report["summary"]["tracking_error_max_after_10s_m"]["median"] is None
    assert report["run"]["backend_reason"].startswith("auto: ")


def test_every_trial_failing_stops_the_run_early(tmp_path: Path) -> None:
    path = tmp_path / "tight.yaml"
    path.write_text("filter: {divergence_sigma: 0.01}\nsimulation: {duration_s: 1000, trials: 2}\n")
    t0 = time.monotonic()
    res = cli("run", str(path), "--no-log", "--backend", "numpy")
    one_error(res, 1, "every trial failed", "the run stopped at t = ")
    assert time.monotonic() - t0 < 30  # not 100 000 steps


def test_help_shows_brackets_units_and_defaults() -> None:
    res = cli("run", "--help")
    assert res.returncode == 0
    for text in ("[s]", "pip install 'robustrack[jax]'", "[default: results/<scenario>.h5 for", "[default: auto]"):
        assert text in res.stdout, text
    version = cli("--version")
    assert version.returncode == 0 and version.stdout.startswith("robustrack ")


def test_summary_table_fits_80_columns_without_truncation(monkeypatch: pytest.MonkeyPatch) -> None:
    from robustrack.cli import common

    # As in a process started with COLUMNS=80 (the console's width read from it), whatever this one's was at import.
    monkeypatch.setattr(common.out_console, "_width", None)
    monkeypatch.setenv("COLUMNS", "80")
    assert common.out_console.width == 80
    res = cli("run", "--duration", "10.5", "--trials", "3", "--no-log", "--backend", "numpy")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert max(len(line.rstrip()) for line in lines) <= 80 and "…" not in res.stdout
    row = next(line for line in lines if line.startswith("position_estimate_error_final_m"))
    assert len(row.split()) == 6  # name, median, mean, std, worst, trial: nothing cut
