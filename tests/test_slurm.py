"""Cluster engines: a sweep through a real Slurm (scripts/slurm_local.sh), and engines that cannot be used.

The Slurm tests need the local Slurm running (``scripts/slurm_local.sh start``, as .ci/run does) and are
skipped elsewhere. The failures of unreachable engines run in-process through the CLI's entry point (tests/conftest.py's
``cli``), except the one about a fresh interpreter's signal handler.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import CLI_DEFAULT_SIGINT, cli
from test_sweep import assert_same_results

from robustrack.sim import executor
from robustrack.studies import sweep

pytestmark = pytest.mark.component  # the unreachable engines, in-process; the real Slurm's tests are e2e

# dask_jobqueue merges its defaults into dask.config when first imported. Imported here, before any test's
# dask.config.set: imported inside one, the set's exit removes the whole 'jobqueue' section it found missing,
# defaults included, and a later test of this process fails with KeyError('interface') (seen under xdist).
executor.import_jobqueue()

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "configs" / "robustness" / "both_sensors.yaml"

#: 12 points of 4 trials of 4 s (1600 trial-steps each), one point a task: about 1 s of work a task here.
E2E = """
base: {base}
overrides: {{simulation.duration_s: 4}}
trials: 4
seed: 3
task_trial_steps: 1600
axes:
  - {{path: sensors.position.std_m, values: [0.01, 0.02, 0.04, 0.08]}}
  - {{path: sensors.joint.std_rad, values: [0.001, 0.004, 0.016]}}
"""
SLURM_ARGS = ["--cluster", "slurm", "--workers", "2", "--worker-timeout", "120"]
TINY = """
base: {base}
overrides: {{simulation.duration_s: 0.5}}
trials: 2
seed: 1
axes:
  - {{path: sensors.position.std_m, values: [0.02, 0.08]}}
"""


def _sweep_file(tmp: Path, text: str = TINY) -> Path:
    path = tmp / "s.yaml"
    path.write_text(text.format(base=ROOT / "configs" / "both_sensors.yaml"))
    return path


def _slurm_up() -> str | None:
    """None when the local Slurm answers, else why the Slurm tests are skipped."""
    if shutil.which("sbatch") is None or shutil.which("scontrol") is None:
        return "sbatch is not on PATH (start a local Slurm: scripts/slurm_local.sh start)"
    try:
        ping = subprocess.run(["scontrol", "ping"], capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        return "Slurm's controller did not answer within 60 s (scripts/slurm_local.sh status)"
    if ping.returncode != 0 or "UP" not in ping.stdout:
        return "Slurm's controller does not answer (scripts/slurm_local.sh start)"
    return None


SLURM_MISSING = _slurm_up()
if SLURM_MISSING is not None and os.environ.get("ROBUSTRACK_REQUIRE_SLURM"):
    # .ci/run started a Slurm for this file: a skip there would hide a broken one.
    raise RuntimeError(f"ROBUSTRACK_REQUIRE_SLURM is set, but {SLURM_MISSING}")


def needs_slurm(test: Callable[..., None]) -> Callable[..., None]:
    """An end-to-end test against the real Slurm of scripts/slurm_local.sh: skipped, with the reason, without it.

    One xdist group: one worker runs them one after another (the single node's job slots are shared).
    """
    skip = pytest.mark.skipif(SLURM_MISSING is not None, reason=str(SLURM_MISSING))
    return pytest.mark.xdist_group("slurm")(pytest.mark.e2e(skip(test)))


def _free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _one_error_line(res: Any) -> str:
    text = res.output.strip()
    assert "Traceback" not in text and len(text.splitlines()) == 1, text
    assert text.startswith("error: "), text
    return text


# --- engines that cannot be used: one line, exit 2, nothing on disk ------------------------------------------


@pytest.mark.parametrize("command", ["sweep", "worst-case", "sensitivity"])
def test_a_refused_scheduler_is_one_line_and_exit_2_with_nothing_written(command: str, tmp_path: Path) -> None:
    address = f"tcp://127.0.0.1:{_free_port()}"
    out = tmp_path / "out"
    args = {
        "sweep": ["sweep", str(_sweep_file(tmp_path)), "--out", str(out)],
        "worst-case": ["worst-case", str(STUDY), "--budget", "20", "--seeds", "1", "--out", str(out)],
        "sensitivity": ["sensitivity", str(STUDY), "--n", "2", "--seeds", "1", "--out", str(out)],
    }[command]
    t0 = time.monotonic()
    res = cli(*args, "--scheduler", address)
    assert res.exit_code == 2, res.output
    line = _one_error_line(res)
    assert address in line and "connection refused" in line and "dask scheduler" in line, line
    assert time.monotonic() - t0 < 30  # refused at once, not after a connect timeout
    assert not out.exists() and not list(tmp_path.glob("out*")), list(tmp_path.iterdir())


def test_a_listener_that_is_no_scheduler_and_a_malformed_address_are_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from robustrack.sim import executor

    monkeypatch.setattr(executor, "CONNECT_TIMEOUT_S", 2.0)
    path = _sweep_file(tmp_path)
    with socket.socket() as server:  # the kernel accepts, nothing answers: no Dask handshake
        server.bind(("127.0.0.1", 0))
        server.listen()
        address = f"tcp://127.0.0.1:{server.getsockname()[1]}"
        res = cli("sweep", str(path), "--out", str(tmp_path / "a.zarr"), "--scheduler", address)
    assert res.exit_code == 2, res.output
    assert f"--scheduler {address}: no Dask scheduler (no Dask handshake within 2 s)" in _one_error_line(res)
    res = cli("sweep", str(path), "--out", str(tmp_path / "b.zarr"), "--scheduler", "a:b:c:")
    assert res.exit_code == 2 and "is not a Dask scheduler address" in _one_error_line(res), res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.yaml"]


@pytest.mark.parametrize(("kind", "command"), [("slurm", "sbatch"), ("pbs", "qsub")])
def test_a_missing_submit_command_is_one_line_and_exit_2(
    kind: str, command: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PATH", str(tmp_path))  # no sbatch, no qsub
    store = tmp_path / "d.zarr"
    res = cli("sweep", str(_sweep_file(tmp_path)), "--out", str(store), "--cluster", kind)
    assert res.exit_code == 2, res.output
    line = _one_error_line(res)
    assert f"'{command}' is not on PATH" in line and "--cluster" in line, line
    assert not (tmp_path / "d.zarr").exists()


def test_jobqueue_defaults_fill_only_what_dask_config_leaves_unset() -> None:
    pytest.importorskip("dask_jobqueue")
    import dask

    from robustrack.sim.executor import jobqueue_cluster, jobqueue_options

    opts = jobqueue_options("slurm")
    assert opts["cores"] == 1 and opts["processes"] == 1 and opts["memory"] == "2GiB"
    assert opts["scheduler_options"] == {"host": "127.0.0.1", "dashboard_address": "127.0.0.1:0"}
    assert opts["worker_extra_args"] == ["--host", "127.0.0.1", "--dashboard-address", "127.0.0.1:0"]
    with dask.config.set({"jobqueue.slurm.cores": 4, "jobqueue.slurm.interface": "ib0"}):
        opts = jobqueue_options("slurm", dashboard=True)
        assert "cores" not in opts and opts["processes"] == 1
        assert opts["scheduler_options"] == {} and "worker_extra_args" not in opts  # ib0 for both
    with dask.config.set({"jobqueue.slurm.scheduler-options": {"host": "10.0.0.5"}}):
        opts = jobqueue_options("slurm", dashboard=True)
        assert opts["scheduler_options"] == {"host": "10.0.0.5", "dashboard_address": "10.0.0.5:8787"}
        assert "worker_extra_args" not in opts  # workers on other nodes must not bind to loopback
    cluster = jobqueue_cluster("slurm")
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    # The worker runs this interpreter (this venv), single-threaded, on 127.0.0.1 like its scheduler.
    assert f"{sys.executable} -m distributed.cli.dask_worker tcp://127.0.0.1:" in script, script
    assert (
        "--nthreads 1" in script
        and "--host 127.0.0.1 --dashboard-address 127.0.0.1:0" in script
        and "#SBATCH --mem=" in script
    )
    assert "export OMP_NUM_THREADS=1" in script


def test_importing_dask_jobqueue_keeps_the_sigint_handler_and_works_from_the_main_thread_only() -> None:
    # A fresh interpreter (the import happens once per process): the handler in place before stays.
    code = (
        "import signal, threading\n"
        "from robustrack.core import interrupt\n"
        "from robustrack.sim import executor\n"
        "try:\n"
        "    box = {}\n"
        "    def other():\n"
        "        try: executor.import_jobqueue()\n"
        "        except RuntimeError as exc: box['error'] = str(exc)\n"
        "    t = threading.Thread(target=other); t.start(); t.join()\n"
        "    assert 'main thread' in box['error'], box\n"
        "    interrupt.install()\n"
        "    before = signal.getsignal(signal.SIGINT)\n"
        "    executor.import_jobqueue()\n"
        "    assert signal.getsignal(signal.SIGINT) is before, signal.getsignal(signal.SIGINT)\n"
        "    print('ok')\n"
        "except Exception as exc: print('failed', repr(exc))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.stdout.strip() == "ok", res.stdout + res.stderr


# --- a real Slurm ---------------------------------------------------------------------------------------------


@pytest.fixture
def job_name(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """A job name of this test's own (Dask's config, as jobqueue.yaml's ``name``), its jobs cancelled after."""
    import dask

    name = f"rt-{uuid.uuid4().hex[:8]}"
    monkeypatch.setenv("DASK_JOBQUEUE__SLURM__NAME", name)
    with dask.config.set({"jobqueue.slurm.name": name}):
        yield name
    subprocess.run(["scancel", "-n", name], capture_output=True)


def _jobs(name: str) -> list[tuple[str, str]]:
    """(job id, state) of the jobs called ``name``."""
    out = subprocess.run(["squeue", "-h", "-n", name, "-o", "%i %T"], capture_output=True, text=True).stdout
    return [(r.split()[0], r.split()[1]) for r in out.splitlines() if r.strip()]


def _listeners(pids: set[int]) -> set[tuple[str, int]]:
    """(local address, pid) of every listening TCP socket of the processes ``pids`` (what ss -ltnp shows).

    psutil (a dependency of distributed), not ss: a machine without iproute2 must still run the check."""
    import psutil

    found = set()
    for pid in pids:
        try:
            conns = psutil.Process(pid).net_connections("tcp")
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        found |= {(f"{c.laddr.ip}:{c.laddr.port}", pid) for c in conns if c.status == psutil.CONN_LISTEN}
    return found


def _job_pids(job_ids: list[str]) -> set[int]:
    """The processes of Slurm jobs (scontrol listpids: the batch script, the nanny, the worker)."""
    pids = set()
    for job in job_ids:
        out = subprocess.run(["scontrol", "listpids", job], capture_output=True, text=True).stdout
        pids |= {int(r.split()[0]) for r in out.splitlines()[1:] if r.split() and r.split()[0].isdigit()}
    return pids


def _done_points(store: Path) -> int:
    try:
        return int(np.sum(sweep.open_store(store)["point_status"].values > 0))
    except Exception:  # not created yet
        return 0


def _start_sweep(args: list[str], cwd: Path, job_name: str, **env: str) -> subprocess.Popen[str]:
    """The real CLI as a process whose worker jobs are called ``job_name`` (``env``: more Dask settings)."""
    return subprocess.Popen(
        [*CLI_DEFAULT_SIGINT, *args],  # SIGINT's default disposition, also under a runner that ignores it
        cwd=cwd,  # Slurm writes the jobs' output files (slurm-<id>.out) here
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "DASK_JOBQUEUE__SLURM__NAME": job_name, **env},
    )


@needs_slurm
def test_a_sweep_through_slurm_equals_the_local_run_and_survives_a_cancelled_worker_job(
    tmp_path: Path, job_name: str
) -> None:
    path = _sweep_file(tmp_path, E2E)
    store = tmp_path / "slurm.zarr"
    proc = _start_sweep(["sweep", str(path), "--out", str(store), *SLURM_ARGS], tmp_path, job_name)
    try:
        deadline = time.monotonic() + 150
        # Mid-sweep: a point done, others not, both jobs running. Cancel one of them.
        while not (0 < _done_points(store) < 12 and [j for j, s in _jobs(job_name) if s == "RUNNING"][1:]):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the sweep never had a point done and two jobs running"
            time.sleep(0.2)
        jobs = [j for j, _ in _jobs(job_name)]
        opened = _listeners({proc.pid} | _job_pids(jobs))
        victim = next(j for j, s in _jobs(job_name) if s == "RUNNING")
        subprocess.run(["scancel", victim], check=True)
        kept = _done_points(store)
        assert kept < 12, "the sweep ended before a worker job could be cancelled"
        out, err = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "12 of 12 points done (0 failed) on slurm jobs (2) through dask-jobqueue" in " ".join(out.split()), out
    assert "waiting for Slurm to start 2 Dask worker jobs" in err and "Traceback" not in err, err
    # Every listener of the sweep (scheduler, its HTTP server; each job's nanny, worker, worker's HTTP server)
    # is on 127.0.0.1 only.
    assert len(opened) >= 2 + 3 * len(jobs) and all(addr.startswith("127.0.0.1:") for addr, _ in opened), opened
    # The cancelled job's points were rerun on the other worker: the store equals one process's run.
    with ThreadPoolExecutor(1) as ex:
        sweep.run_sweep(sweep.load_sweep(path), tmp_path / "local.zarr", ex)
    ds = sweep.open_store(store)
    assert np.all(ds["point_status"].values == 1)
    assert_same_results(sweep.open_store(tmp_path / "local.zarr"), ds)
    jobs_out = "".join(p.read_text() for p in tmp_path.glob("slurm-*.out"))
    assert f"JOB {victim} ON localhost CANCELLED" in jobs_out, jobs_out[-2000:]


@needs_slurm
def test_a_queue_that_never_starts_a_worker_is_one_line_and_exit_2(tmp_path: Path, job_name: str) -> None:
    import dask

    store = tmp_path / "d.zarr"
    with dask.config.set({"jobqueue.slurm.queue": "down"}):  # scripts/slurm_local.sh's partition in state DOWN
        args = ["sweep", str(_sweep_file(tmp_path)), "--out", str(store), "--cluster", "slurm"]
        res = cli(*args, "--worker-timeout", "2")
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert lines[0].startswith("waiting for Slurm to start 1 Dask worker job (at most 2 s)"), lines
    assert len(lines) == 2 and "Traceback" not in res.output, res.output
    assert lines[1].startswith("error: --cluster slurm: no job started a Dask worker within 2 s (job "), lines
    assert "PENDING (PartitionDown)" in lines[1] and "--worker-timeout" in lines[1], lines
    assert not store.exists() and _jobs(job_name) == []  # the pending job was cancelled


@needs_slurm
def test_ctrl_c_while_waiting_for_a_worker_job_leaves_no_store_and_no_job(tmp_path: Path, job_name: str) -> None:
    """SIGINT to the real CLI while its only job pends in the DOWN partition: exit 130, one line, nothing left."""
    store = tmp_path / "d.zarr"
    args = ["sweep", str(_sweep_file(tmp_path)), "--out", str(store), "--cluster", "slurm", "--worker-timeout", "300"]
    # PYTHONFAULTHANDLER: a sweep that outlives the signal prints every thread's stack on SIGABRT (below).
    proc = _start_sweep(args, tmp_path, job_name, DASK_JOBQUEUE__SLURM__QUEUE="down", PYTHONFAULTHANDLER="1")
    try:
        deadline = time.monotonic() + 120
        while not _jobs(job_name) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _jobs(job_name), "no worker job was submitted"
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            status = Path(f"/proc/{proc.pid}/status").read_text().splitlines()
            signals = [line for line in status if line.startswith(("SigPnd", "ShdPnd", "SigBlk", "SigIgn"))]
            proc.send_signal(signal.SIGABRT)
            _, err = proc.communicate(timeout=30)
            raise AssertionError(f"the sweep outlived SIGINT by 60 s ({signals}); its threads then:\n{err}") from None
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("interrupted"), err
    assert not store.exists() and not list(tmp_path.glob("d.zarr*")), list(tmp_path.iterdir())
    deadline = time.monotonic() + 30
    while _jobs(job_name) and time.monotonic() < deadline:  # the pending job is cancelled with the cluster
        time.sleep(0.2)
    assert _jobs(job_name) == []


@needs_slurm
def test_a_job_slurm_refuses_is_one_line_and_exit_2(tmp_path: Path, job_name: str) -> None:
    import dask

    store = tmp_path / "d.zarr"
    with dask.config.set({"jobqueue.slurm.queue": "no-such-partition"}):
        res = cli("sweep", str(_sweep_file(tmp_path)), "--out", str(store), "--cluster", "slurm")
    assert res.exit_code == 2, res.output
    line = _one_error_line(res)
    assert "Slurm refuses robustrack's worker job (allocation failure: Invalid partition name" in line, line
    assert not store.exists() and _jobs(job_name) == []


@needs_slurm
def test_the_only_worker_job_cancelled_is_replaced_and_the_sweep_completes(tmp_path: Path, job_name: str) -> None:
    path = _sweep_file(tmp_path, E2E.replace("[0.01, 0.02, 0.04, 0.08]", "[0.01, 0.08]"))  # 6 points
    store = tmp_path / "one.zarr"
    args = ["--cluster", "slurm", "--workers", "1", "--worker-timeout", "120"]
    proc = _start_sweep(["sweep", str(path), "--out", str(store), *args], tmp_path, job_name)
    try:
        deadline = time.monotonic() + 150
        while not (0 < _done_points(store) < 6 and _jobs(job_name)):
            assert proc.poll() is None and time.monotonic() < deadline, "no point done while the job ran"
            time.sleep(0.2)
        (first, _), *_ = _jobs(job_name)
        subprocess.run(["scancel", first], check=True)
        out, err = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0 and "6 of 6 points done (0 failed)" in " ".join(out.split()), out + err
    outputs = {p.name: p.read_text() for p in tmp_path.glob("slurm-*.out")}
    assert f"JOB {first} ON localhost CANCELLED" in outputs.pop(f"slurm-{first}.out")
    assert any("Start worker at" in text for text in outputs.values()), outputs  # a new job's worker finished it
    assert np.all(sweep.open_store(store)["point_status"].values == 1)
