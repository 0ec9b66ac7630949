"""Issue 11's fault cases, each against the real CLI: exit code, the message's last line, what is on disk.

    python scripts/fault_table.py            # a Markdown table on stdout (about two minutes)

Each case runs ``python -m robustrack ...`` in a fresh temporary folder that
holds an older complete log ``old.h5`` at the output path where it matters, so
"old log intact" can be checked by checksum. Full-disk and read-only cases
mount a small tmpfs (root); without root they are reported as skipped. The
signal cases are timed by scripts/interrupt_trials.py; here each runs once.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "80"}
STARTER = (
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    "os.execv(sys.executable, [sys.executable, '-m', 'robustrack', *sys.argv[1:]])"
)


@dataclass
class Case:
    name: str
    args: list[str]
    files: dict[str, str | bytes] | None = None  # written into the folder first
    env: dict[str, str] | None = None
    signal_after: tuple[int, Callable[[Path], bool]] | None = None  # send this signal once the predicate holds
    mount: str | None = None  # 'full' or 'ro': a tmpfs at ./fs
    pick: str | None = None  # report the output line holding this text, not the last line


def md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest() if path.is_file() else "-"


def disk(folder: Path, old_md5: str) -> str:
    """What is in ``folder`` afterwards: partial files, the old log's state, new files."""
    names = sorted(
        str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file() and not p.name.startswith("input")
    )
    partial = [n for n in names if n.endswith(".partial")]
    old = folder / "old.h5"
    parts = ["old log intact" if md5(old) == old_md5 else "OLD LOG CHANGED"]
    new = [n for n in names if n not in ("old.h5", "input.yaml") and not n.endswith(".partial")]
    if new:
        parts.append("new: " + ", ".join(new[:3]))
    parts.append("no .partial" if not partial else "LEFT: " + ", ".join(partial))
    return "; ".join(parts)


@contextlib.contextmanager
def mounted(path: Path, kind: str | None) -> Iterator[bool]:
    if kind is None:
        yield True
        return
    path.mkdir()
    opts = "size=3m" if kind == "full" else "size=1m,ro"
    ok = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True).returncode == 0
    try:
        yield ok
    finally:
        if ok:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)


def run_case(case: Case, old_log: Path) -> tuple[str, str, str]:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "old.h5").write_bytes(old_log.read_bytes())
        for name, content in (case.files or {}).items():
            data = content.encode() if isinstance(content, str) else content
            (folder / name).write_bytes(data)
        with mounted(folder / "fs", case.mount) as ok:
            if not ok:
                return "skipped", "needs root for tmpfs", "-"
            t0 = time.monotonic()
            proc = subprocess.Popen(
                [sys.executable, "-c", STARTER, *case.args],
                cwd=folder,
                env={**ENV, **(case.env or {})},
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            stopped = ""
            if case.signal_after is not None:
                sig, ready = case.signal_after
                while not ready(folder) and proc.poll() is None and time.monotonic() - t0 < 120:
                    time.sleep(0.05)
                t1 = time.monotonic()
                proc.send_signal(sig)
                out, err = proc.communicate(timeout=60)
                stopped = f" ({time.monotonic() - t1:.2f} s)"
            else:
                out, err = proc.communicate(timeout=600)
            lines = [ln for ln in (err or out).strip().splitlines() if ln.strip()]
            if case.pick is not None:
                lines = [ln for ln in out.splitlines() if case.pick in ln]
            last = lines[-1] if lines else ""
            if "Traceback" in err:
                last = "TRACEBACK: " + last
            return f"{proc.returncode}{stopped}", last[:150], disk(folder, md5(old_log))


def partial_exists(folder: Path) -> bool:
    return any(folder.glob("*.partial"))


def cases() -> list[Case]:
    long = ["run", "--trials", "50", "--duration", "100", "--out", "old.h5"]
    sc = "input.yaml"

    def bad(name: str, yaml_text: str | bytes) -> Case:
        return Case(name, ["run", sc, "--out", "old.h5"], files={sc: yaml_text})

    return [
        Case("Ctrl-C, numpy", long, signal_after=(signal.SIGINT, partial_exists)),
        Case("Ctrl-C, numpy --workers 2", [*long, "--workers", "2"], signal_after=(signal.SIGINT, partial_exists)),
        Case(
            "Ctrl-C, JAX",
            [*long, "--backend", "jax"],
            signal_after=(signal.SIGINT, partial_exists),
        ),
        Case("SIGTERM, numpy", long, signal_after=(signal.SIGTERM, partial_exists)),
        Case(
            "SIGINT during reproduce",
            ["reproduce", "--trials", "2", "--duration", "20", "--configs", str(ROOT / "configs"), "--out", "rep"],
            signal_after=(signal.SIGINT, lambda f: any((f / "rep").glob("*.h5"))),
        ),
        Case(
            "full disk mid-run (3 MB tmpfs)",
            ["run", "--duration", "60", "--trials", "2", "--out", "fs/x.h5"],
            mount="full",
        ),
        Case("a run that cannot fit (3 MB tmpfs)", ["run", "--trials", "50", "--out", "fs/x.h5"], mount="full"),
        Case("read-only output filesystem", ["run", "--out", "fs/x.h5"], mount="ro"),
        Case("--out an existing directory", ["run", "--out", "."]),
        Case("--duration inf", ["run", "--duration", "inf", "--out", "old.h5"]),
        bad("duration_s: .inf", "simulation: {duration_s: .inf}\n"),
        bad("duration_s: 1e9", "simulation: {duration_s: 1e9}\n"),
        bad("dt_s: 1e-9", "simulation: {dt_s: 1e-9}\n"),
        bad("trials: 1e9", "simulation: {trials: 1e9}\n"),
        bad("trials: true", "simulation: {trials: true}\n"),
        bad("seed: 2^64", "simulation: {seed: 18446744073709551616}\n"),
        bad("std_m: 1e300", "sensors: {position: {std_m: 1e300}}\n"),
        bad("std_m: .inf", "sensors: {position: {std_m: .inf}}\n"),
        bad("prior estimate: .nan", "prior: {a: {estimate: .nan, std: 0.01}}\n"),
        bad("q0_rad: .inf", "plant: {q0_rad: [.inf, 0.5]}\n"),
        bad("kappa: .nan", "filter: {kappa: .nan}\n"),
        bad("omega0_rad_s: .inf", "reference: {omega0_rad_s: .inf}\n"),
        bad("duplicate YAML key", "simulation: {trials: 2}\nsimulation: {trials: 3}\n"),
        bad("binary file", bytes(range(256))),
        bad("UTF-16 file", "simulation: {trials: 2}\n".encode("utf-16")),
        Case(
            "another run writing the path (HDF5 locking off)",
            long,
            env={"HDF5_USE_FILE_LOCKING": "FALSE"},
        ),
        Case("plot of a log with flipped bytes", ["plot", "flipped.h5", "--out", "figs"]),
        Case("synth-gain --decay nan", ["synth-gain", "--decay", "nan", "--out", "g.yaml"]),
        Case("synth-gain --min-damping 2", ["synth-gain", "--min-damping", "2", "--out", "g.yaml"]),
        Case("synth-gain --decay -1", ["synth-gain", "--decay", "-1", "--samples", "500", "--out", "g.yaml"]),
        Case(
            "run --duration 5 (too short for a 10 s metric)", ["run", "--duration", "5", "--no-log"], pick="after_10s"
        ),
        Case(
            "a file robustrack did not write at --out",
            ["run", "--duration", "1", "--out", "notes.h5"],
            files={"notes.h5": "my notes"},
        ),
        Case("SIGKILL, then the next run at that path", ["run", "--duration", "100", "--out", "k.h5"]),
    ]


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        old_log = Path(tmp) / "old.h5"
        subprocess.run(
            [sys.executable, "-m", "robustrack", "run", "--duration", "2", "--trials", "2", "--out", str(old_log)],
            env=ENV,
            check=True,
            capture_output=True,
        )
        print("| case | exit code | message (last line) | on disk |")
        print("| --- | --- | --- | --- |")
        for case in cases():
            if case.name.startswith("plot of a log"):
                case.files = {}
                data = bytearray(old_log.read_bytes())
                for i in range(2048, len(data), 97):
                    data[i] ^= 0xFF
                case.files["flipped.h5"] = bytes(data)
            if case.name.startswith("another run"):
                code, msg, where = run_locked(case, old_log)
            elif case.name.startswith("SIGKILL"):
                code, msg, where = run_killed(case, old_log)
            else:
                code, msg, where = run_case(case, old_log)
            print(f"| {case.name} | {code} | `{msg.replace('|', '/')}` | {where} |", flush=True)


def run_locked(case: Case, old_log: Path) -> tuple[str, str, str]:
    """A second run at a path the first is writing: start one, wait for its partial, run the other."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "old.h5").write_bytes(old_log.read_bytes())
        env = {**ENV, **(case.env or {})}
        first = subprocess.Popen(
            [sys.executable, "-c", STARTER, *case.args],
            cwd=folder,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        try:
            t0 = time.monotonic()
            while not partial_exists(folder) and time.monotonic() - t0 < 60:
                time.sleep(0.05)
            res = subprocess.run(
                [sys.executable, "-m", "robustrack", *case.args], cwd=folder, env=env, capture_output=True, text=True
            )
        finally:
            first.send_signal(signal.SIGINT)
            first.communicate(timeout=60)
        lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
        return str(res.returncode), (lines[-1] if lines else "")[:150], disk(folder, md5(old_log))


def run_killed(case: Case, old_log: Path) -> tuple[str, str, str]:
    """SIGKILL leaves NAME.partial (nothing can remove it); the next run at that path takes it over."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "old.h5").write_bytes(old_log.read_bytes())
        proc = subprocess.Popen([sys.executable, "-m", "robustrack", *case.args], cwd=folder, env=ENV)
        while not partial_exists(folder):
            time.sleep(0.05)
        time.sleep(0.5)
        proc.kill()
        proc.wait()
        left = ", ".join(sorted(p.name for p in folder.glob("*.partial")))
        args = [a if a != "100" else "1" for a in case.args]
        res = subprocess.run([sys.executable, "-m", "robustrack", *args], cwd=folder, env=ENV, capture_output=True)
        return (
            f"-9, then {res.returncode}",
            f"SIGKILL left {left}; the next run replaced it",
            disk(folder, md5(old_log)),
        )


if __name__ == "__main__":
    main()
