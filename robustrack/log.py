"""HDF5 run logs: streaming writer (a simulation sink) and reader. Schema: docs/hdf5.md.

A log is written under ``<name>.partial`` and renamed only when the run has
finished and its metrics are stored, so a file with the final name is always
complete (its root attribute ``complete`` is True). An interrupted run removes
its partial file.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from robustrack import __version__

__all__ = [
    "SCHEMA_VERSION",
    "LogError",
    "LogWriter",
    "RunLog",
    "read_log",
    "read_pole_cloud",
    "write_gain_file",
    "write_pole_cloud",
]

#: Bump when the layout changes in a way older readers cannot follow.
SCHEMA_VERSION = 1

# Per-record series: name -> (group/dataset path, trailing shape, description with units).
SERIES: dict[str, tuple[str, tuple[int, ...], str, bool]] = {
    # name: (path, trailing shape, description, per-trial)
    "q": ("truth/q", (2,), "true joint angles [rad]", True),
    "w": ("truth/w", (2,), "true joint rates [rad/s]", True),
    "z": ("truth/z", (2,), "true end-effector position [m]", True),
    "z_ref": ("reference/z", (2,), "reference position [m]", False),
    "dz_ref": ("reference/dz", (2,), "reference velocity [m/s]", False),
    "ddz_ref": ("reference/ddz", (2,), "reference acceleration [m/s^2]", False),
    "u": ("control/u", (2,), "applied joint torque [N m]", True),
    "e_int": ("control/e_int", (2,), "integral of the estimated position error [m s]", True),
    "x_hat": ("estimate/x", (9,), "estimate [q1, q2, w1, w2, a, b, d, L1, L2]", True),
    "P_diag": ("estimate/P_diag", (9,), "diagonal of the estimate covariance", True),
    "P": ("estimate/P", (9, 9), "full estimate covariance", True),
    "nees": ("estimate/nees", (), "normalised estimation error squared of the 9 states [-]", True),
    "z_hat": ("estimate/z", (2,), "estimated end-effector position g(q^; L1^, L2^) [m]", True),
    "y_joint": ("measurements/joint", (2,), "joint-sensor measurement [rad], NaN where none", True),
    "y_pos": ("measurements/position", (2,), "position-sensor measurement [m], NaN where none", True),
}


class LogError(Exception):
    """A file that is not a readable, complete robustrack log of this schema."""


class LogWriter:
    """Context manager and sink writing one run to ``path`` (via ``path.partial``)."""

    def __init__(
        self,
        path: Path,
        *,
        n_records: int,
        trials: int,
        dt: float,
        log_every: int,
        float32: bool,
        attrs: dict[str, Any],
    ):
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.n_records = n_records
        self.trials = trials
        self.log_every = log_every
        self.n_logged = (n_records + log_every - 1) // log_every
        self.dtype = np.float32 if float32 else np.float64
        self.dt = dt
        self.attrs = attrs
        self.file: h5py.File | None = None
        # Logged rows not yet written, per series: [first row, arrays].
        self._pending: dict[str, list[Any]] = {}

    def __enter__(self) -> LogWriter:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.file = h5py.File(self.partial, "w")
        f = self.file
        f.attrs["robustrack_schema"] = SCHEMA_VERSION
        f.attrs["complete"] = False
        f.attrs["log_every"] = self.log_every
        f.attrs["dt_s"] = self.dt
        for key, val in self.attrs.items():
            f.attrs[key] = val
        t = f.create_dataset("time", (self.n_logged,), dtype=np.float64, chunks=(min(self.n_logged, 4096),))
        t.attrs["units"] = "s"
        return self

    def _open(self) -> h5py.File:
        if self.file is None:
            raise RuntimeError("LogWriter is used outside its 'with' block")
        return self.file

    def _dataset(self, name: str, value: np.ndarray) -> h5py.Dataset:
        path, trail, desc, per_trial = SERIES[name]
        f = self._open()
        if path in f:
            return f[path]
        lead = (self.n_logged, self.trials) if per_trial else (self.n_logged,)
        shape = (*lead, *trail)
        rows = max(1, min(self.n_logged, (1 << 18) // max(1, int(np.prod(shape[1:])))))
        chunks = (min(rows, 1024), *shape[1:])
        ds = f.create_dataset(
            path,
            shape,
            dtype=self.dtype,
            chunks=chunks,
            compression="gzip",
            compression_opts=1,
            shuffle=True,
            fillvalue=np.nan,
        )
        ds.attrs["description"] = desc
        ds.attrs["axes"] = "record, trial, ..." if per_trial else "record, ..."
        return ds

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        f = self._open()
        idx = np.arange(start, start + chunk["t"].shape[0])
        keep = idx % self.log_every == 0
        if not keep.any():
            return
        lo = int(idx[keep][0]) // self.log_every
        hi = lo + int(keep.sum())
        f["time"][lo:hi] = chunk["t"][keep]
        for name, value in chunk.items():
            if name == "t":
                continue
            ds = self._dataset(name, value)
            pending = self._pending.setdefault(name, [lo, []])
            pending[1].append(value[keep].astype(self.dtype, copy=False))
            self._flush(ds, pending, final=False)

    def _flush(self, ds: h5py.Dataset, pending: list[Any], final: bool) -> None:
        # Whole HDF5 chunks only (the last one at the end): a partial write of a compressed
        # chunk would make HDF5 decompress and recompress it at every later write.
        lo, parts = pending
        n = sum(len(a) for a in parts)
        rows = ds.chunks[0]
        upto = n if final else n - (lo + n) % rows
        if upto <= 0:
            return
        data = np.concatenate(parts) if len(parts) > 1 else parts[0]
        ds[lo : lo + upto] = data[:upto]
        pending[0] = lo + upto
        pending[1] = [data[upto:]] if upto < n else []

    def finish(
        self,
        *,
        true_params: np.ndarray,
        failure: np.ndarray,
        failure_step: np.ndarray,
        status: list[str],
        metrics: dict[str, Any],
    ) -> None:
        """Store the per-trial results and metrics, mark complete, rename to the final name."""
        f = self._open()
        for name, pending in self._pending.items():
            self._flush(f[SERIES[name][0]], pending, final=True)
        tg = f.create_group("trials")
        tg.create_dataset("true_params", data=true_params).attrs["description"] = "true [a, b, d, L1, L2]"
        tg.create_dataset("failure", data=failure).attrs["description"] = (
            "0 ok, 1 covariance_not_pd, 2 diverged, 3 jacobian_singular"
        )
        tg.create_dataset("failure_step", data=failure_step).attrs["description"] = "step of failure, -1 if none"
        tg.create_dataset("status", data=np.asarray(status, dtype=object), dtype=h5py.string_dtype())
        f.attrs["metrics_json"] = json.dumps(metrics, allow_nan=True)
        f.attrs["complete"] = True
        f.close()
        self.file = None
        os.replace(self.partial, self.path)

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if self.file is not None:  # finish() was not reached: drop the partial file
            self.file.close()
            self.file = None
            self.partial.unlink(missing_ok=True)


@dataclass
class RunLog:
    """A log read back: ``series`` maps the names of :data:`SERIES` to arrays."""

    path: Path
    time: np.ndarray
    series: dict[str, np.ndarray]
    attrs: dict[str, Any]
    metrics: dict[str, Any]
    true_params: np.ndarray
    status: list[str]

    @property
    def scenario_yaml(self) -> str:
        return str(self.attrs["scenario_yaml"])

    @property
    def filter_mode(self) -> bool:
        return "x_hat" in self.series


def _open_h5(path: Path) -> h5py.File:
    """Open an HDF5 file for reading, or raise :class:`LogError` (missing file, not HDF5)."""
    if not path.is_file():
        raise LogError(f"{path}: no such file")
    try:
        return h5py.File(path, "r")
    except OSError:
        raise LogError(f"{path}: not an HDF5 file") from None


def read_log(path: str | Path) -> RunLog:
    """Read a complete log into arrays, or raise :class:`LogError` naming the file and the reason."""
    path = Path(path)
    with _open_h5(path) as f:
        if "robustrack_schema" not in f.attrs:
            raise LogError(f"{path}: not a robustrack log (no 'robustrack_schema' attribute)")
        schema = int(f.attrs["robustrack_schema"])
        if schema != SCHEMA_VERSION:
            raise LogError(
                f"{path}: log schema version {schema}, this robustrack reads version {SCHEMA_VERSION}; "
                "re-run the scenario with this version"
            )
        if not bool(f.attrs.get("complete", False)):
            raise LogError(f"{path}: the log is unfinished (its run was interrupted or crashed)")
        series = {name: f[spec[0]][()] for name, spec in SERIES.items() if spec[0] in f}
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        status = [s.decode() if isinstance(s, bytes) else str(s) for s in f["trials/status"][()]]
        return RunLog(
            path=path,
            time=f["time"][()],
            series=series,
            attrs=attrs,
            metrics=json.loads(attrs["metrics_json"]),
            true_params=f["trials/true_params"][()],
            status=status,
        )


POLES_FORMAT = 1


def write_gain_file(path: Path, report: dict[str, Any]) -> None:
    """Write a gain file (YAML) that ``controller.gain_file`` accepts; atomically (temp name, then rename)."""
    import yaml

    from robustrack.config import GAIN_FILE_FORMAT

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"robustrack_gain": GAIN_FILE_FORMAT, "robustrack_version": __version__, **report}
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(
        "# Robust gain K = [K2 K1 K0] written by 'robustrack synth-gain'; use it with\n"
        "# 'controller: {gain_file: <this file>}' in a scenario.\n"
        + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)
    )
    os.replace(tmp, path)


def write_pole_cloud(path: Path, poles: np.ndarray, report: dict[str, Any]) -> None:
    """Store the Monte Carlo pole cloud (N, 6) and its statistics for ``robustrack plot`` (Fig. 2)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    with h5py.File(tmp, "w") as f:
        f.attrs["robustrack_poles"] = POLES_FORMAT
        f.attrs["robustrack_version"] = __version__
        f.attrs["report_json"] = json.dumps(report)
        f.create_dataset("poles_real", data=poles.real, compression="gzip", compression_opts=1)
        f.create_dataset("poles_imag", data=poles.imag, compression="gzip", compression_opts=1)
        f.attrs["complete"] = True
    os.replace(tmp, path)


def read_pole_cloud(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """The pole cloud (N, 6) complex and the gain report, or :class:`LogError`."""
    path = Path(path)
    with _open_h5(path) as f:
        if int(f.attrs.get("robustrack_poles", -1)) != POLES_FORMAT:
            raise LogError(f"{path}: not a robustrack pole-cloud file (format {POLES_FORMAT})")
        return f["poles_real"][()] + 1j * f["poles_imag"][()], json.loads(f.attrs["report_json"])
