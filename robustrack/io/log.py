"""HDF5 run logs: streaming writer (a simulation sink) and reader. Schema: docs/hdf5.md.

A log is written under ``<name>.partial`` and renamed only when the run has
finished and its metrics are stored, so a file with the final name is always
complete (its root attribute ``complete`` is True). An interrupted run removes
its partial file.
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from robustrack import __version__
from robustrack.core import interrupt
from robustrack.io import jsonout
from robustrack.io.outpath import Claim, DiskFullError, claim, free_bytes, looks_like, printable, write_failure
from robustrack.loop import closed_loop, records
from robustrack.model.layout import StateLayout

__all__ = [
    "SCHEMA_VERSION",
    "LogError",
    "LogWriter",
    "RunLog",
    "is_gain_file",
    "is_log",
    "log_layout",
    "read_log",
    "read_pole_cloud",
    "trailing_shape",
    "write_gain_file",
    "write_pole_cloud",
    "write_text_atomic",
]

#: Bump when the layout changes in a way older readers cannot follow.
SCHEMA_VERSION = 1


def trailing_shape(name: str, layout: StateLayout) -> tuple[int, ...]:
    """The trailing shape of series ``name`` in a run of state layout ``layout`` (:mod:`robustrack.loop.records`)."""
    return records.trailing_shape(name, layout)


def log_layout(attrs: dict[str, Any]) -> StateLayout:
    """The state layout of a log: from its ``state_names`` and ``model_params`` attributes (the paper's 9 states
    in older logs; without ``model_params`` the model is guessed from the state names)."""
    names, model = attrs.get("state_names"), attrs.get("model_params")
    if names is None:
        return StateLayout()
    return StateLayout.from_names(json.loads(names), None if model is None else json.loads(model))


class LogError(Exception):
    """A file that is not a readable, complete robustrack log of this schema."""


class LogWriter:
    """Context manager and sink writing one run to ``path`` (via its locked ``path.partial``).

    Entering claims the path (:func:`robustrack.io.outpath.claim`: checks, lock;
    :class:`~robustrack.io.outpath.OutputError` before any simulation). Each write
    first checks the free space, so a filling disk ends the run with
    :class:`~robustrack.io.outpath.DiskFullError` while HDF5 can still close the
    file cleanly; leaving the block without :meth:`finish` removes the partial.
    """

    #: Free space kept beyond the bytes of a write: HDF5's metadata and the final attributes [bytes]. Writes go
    #: straight to the file (no chunk cache: only whole chunks are written), so nothing else is pending.
    SPACE_MARGIN = 512 << 10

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
        self.n_records = n_records
        self.trials = trials
        self.log_every = log_every
        self.n_logged = (n_records + log_every - 1) // log_every
        self.dtype = np.float32 if float32 else np.float64
        self.dt = dt
        self.attrs = attrs
        self.file: h5py.File | None = None
        self.claim: Claim | None = None
        self._cleanup = None
        # Logged rows not yet written, per series: [first row, arrays].
        self._pending: dict[str, list[Any]] = {}

    @property
    def partial(self) -> Path:
        if self.claim is None:
            raise RuntimeError("LogWriter is used outside its 'with' block")
        return self.claim.partial

    def __enter__(self) -> LogWriter:
        self.claim = claim(self.path, is_log, "log")
        self._cleanup = interrupt.on_hard_exit(self.claim.discard)
        self._cleanup.__enter__()
        try:
            self._guard(self._create)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _create(self) -> None:
        # HDF5's own lock is off: the claim's flock on the partial covers it, and both on one file would clash.
        self.file = h5py.File(self.partial, "w", locking=False, rdcc_nbytes=0)
        f = self.file
        f.attrs["robustrack_schema"] = SCHEMA_VERSION
        f.attrs["complete"] = False
        f.attrs["log_every"] = self.log_every
        f.attrs["dt_s"] = self.dt
        for key, val in self.attrs.items():
            f.attrs[key] = printable(val) if isinstance(val, str) else val  # undecodable file names
        t = f.create_dataset("time", (self.n_logged,), dtype=np.float64, chunks=(min(self.n_logged, 4096),))
        t.attrs["units"] = "s"  # written by finish(), for every record (also those of a run that stopped early)

    def _guard(self, write: Any, nbytes: int = 0) -> Any:
        """Run ``write`` unless the disk cannot take ``nbytes`` more; map a refused write to DiskFullError."""
        if free_bytes(self.partial) < nbytes + self.SPACE_MARGIN:
            self._abandon(clean=True)
            raise DiskFullError(self.path)
        try:
            return write()
        except (OSError, RuntimeError) as exc:
            reason = write_failure(exc)
            if reason is None:
                raise
            self._abandon(clean=False)
            raise DiskFullError(self.path, reason) from None

    def _abandon(self, clean: bool) -> None:
        """Drop the partial file. After a real ENOSPC, truncate it first so that HDF5's close has room."""
        if self.claim is not None and self.claim.fd is not None and not clean:
            with contextlib.suppress(OSError):
                os.ftruncate(self.claim.fd, 0)
        if self.file is not None:
            with contextlib.suppress(Exception):
                self.file.close()
            self.file = None
        if self.claim is not None:
            self.claim.discard()

    def _open(self) -> h5py.File:
        if self.file is None:
            raise RuntimeError("LogWriter is used outside its 'with' block")
        return self.file

    def _dataset(self, name: str, value: np.ndarray) -> h5py.Dataset:
        rec = records.REGISTRY[name]
        f = self._open()
        if rec.path in f:
            return f[rec.path]
        lead = (self.n_logged, self.trials) if rec.per_trial else (self.n_logged,)
        shape = (*lead, *value.shape[len(lead) :])  # the record's own trailing shape (from the run's layout)
        rows = max(1, min(self.n_logged, (1 << 18) // max(1, int(np.prod(shape[1:])))))
        chunks = (min(rows, 1024), *shape[1:])
        ds = f.create_dataset(
            rec.path,
            shape,
            dtype=self.dtype,
            chunks=chunks,
            compression="gzip",
            compression_opts=1,
            shuffle=True,
            fillvalue=np.nan,
        )
        ds.attrs["description"] = rec.description
        ds.attrs["units"] = rec.unit
        ds.attrs["axes"] = "record, trial, ..." if rec.per_trial else "record, ..."
        return ds

    @property
    def stride(self) -> int:
        """The sink reads only the records whose index is a multiple of this (:class:`robustrack.sim.driver.Sink`)."""
        return self.log_every

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        # A strided chunk names its records (k); a full one runs from start.
        idx = chunk["k"] if "k" in chunk else np.arange(start, start + chunk["t"].shape[0])
        keep = idx % self.log_every == 0
        if not keep.any():
            return
        lo = int(idx[keep][0]) // self.log_every
        values = {name: v[keep].astype(self.dtype, copy=False) for name, v in chunk.items() if name not in ("t", "k")}
        nbytes = sum(v.nbytes for v in values.values())
        self._guard(lambda: self._write(lo, values), nbytes)

    def _write(self, lo: int, values: dict[str, np.ndarray]) -> None:
        for name, value in values.items():
            ds = self._dataset(name, value)
            pending = self._pending.setdefault(name, [lo, []])
            pending[1].append(value)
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
        pending_bytes = sum(sum(a.nbytes for a in p[1]) for p in self._pending.values())
        self._guard(lambda: self._finish(true_params, failure, failure_step, status, metrics), pending_bytes)
        assert self.claim is not None
        self.claim.commit()

    def _finish(
        self,
        true_params: np.ndarray,
        failure: np.ndarray,
        failure_step: np.ndarray,
        status: list[str],
        metrics: dict[str, Any],
    ) -> None:
        f = self._open()
        for name, pending in self._pending.items():
            self._flush(f[records.REGISTRY[name].path], pending, final=True)
        f["time"][:] = (np.arange(self.n_logged) * self.log_every) * self.dt  # as the chunks' k dt
        tg = f.create_group("trials")
        tg.create_dataset("true_params", data=true_params).attrs["description"] = (
            "true model parameters, as the root attribute model_params names them"
        )
        tg.create_dataset("failure", data=failure).attrs["description"] = ", ".join(
            f"{code} {name}" for code, name in closed_loop.Failure.labels().items()
        )
        tg.create_dataset("failure_step", data=failure_step).attrs["description"] = "step of failure, -1 if none"
        tg.create_dataset("status", data=np.asarray(status, dtype=object), dtype=h5py.string_dtype())
        f.attrs["metrics_json"] = jsonout.dumps(metrics)
        f.attrs["complete"] = True
        f.close()
        self.file = None

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if self.file is not None:  # finish() was not reached: drop the partial file
            with contextlib.suppress(Exception):
                self.file.close()
            self.file = None
        if self.claim is not None:
            self.claim.discard()  # a no-op after commit()
        if self._cleanup is not None:
            self._cleanup.__exit__(None, None, None)
            self._cleanup = None


def is_log(path: Path) -> bool:
    """Whether ``path`` is an HDF5 file written by robustrack (complete or not; a log, a pole cloud)."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            return "robustrack_schema" in f.attrs or "robustrack_poles" in f.attrs
    except Exception:  # not HDF5, unreadable, damaged: not ours
        return False


@dataclass
class RunLog:
    """A log read back: ``series`` maps record names (:data:`robustrack.loop.records.REGISTRY`) to arrays."""

    path: Path
    time: np.ndarray
    series: dict[str, np.ndarray]
    attrs: dict[str, Any]
    metrics: dict[str, Any]
    true_params: np.ndarray
    status: list[str]

    @property
    def layout(self) -> StateLayout:
        """The layout of the estimated states (:func:`log_layout`)."""
        return log_layout(self.attrs)

    @property
    def scenario_yaml(self) -> str:
        return str(self.attrs["scenario_yaml"])

    @property
    def filter_mode(self) -> bool:
        return "x_hat" in self.series


def _open_h5(path: Path) -> h5py.File:
    """Open an HDF5 file for reading, or raise :class:`LogError` (missing file, not HDF5)."""
    if path.is_dir():
        raise LogError(f"{path}: is a directory, not a log")
    if not path.is_file():
        raise LogError(f"{path}: no such file")
    try:
        return h5py.File(path, "r", locking=False)
    except OSError:
        raise LogError(f"{path}: not an HDF5 file (or damaged beyond reading)") from None


def _damaged(path: Path, exc: BaseException) -> LogError:
    detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return LogError(f"{path}: damaged or incomplete robustrack file ({detail}); re-run to write it again")


def read_log(path: str | Path) -> RunLog:
    """Read a complete log into arrays, or raise :class:`LogError` naming the file and the reason."""
    path = Path(path)
    with _open_h5(path) as f:
        if "robustrack_schema" not in f.attrs:
            raise LogError(f"{path}: not a robustrack log (no 'robustrack_schema' attribute)")
        try:
            schema = int(f.attrs["robustrack_schema"])
        except (TypeError, ValueError) as exc:
            raise _damaged(path, exc) from None
        if schema != SCHEMA_VERSION:
            raise LogError(
                f"{path}: log schema version {schema}, this robustrack reads version {SCHEMA_VERSION}; "
                "re-run the scenario with this version"
            )
        if f.attrs.get("complete", False) is not True and not (
            isinstance(f.attrs.get("complete"), np.bool_) and bool(f.attrs["complete"])
        ):
            raise LogError(f"{path}: the log is unfinished (its run was interrupted or crashed), or damaged")
        try:
            return _read_complete(path, f)
        except (KeyError, OSError, RuntimeError, ValueError, TypeError) as exc:  # flipped bytes, missing datasets
            raise _damaged(path, exc) from None


def _read_complete(path: Path, f: h5py.File) -> RunLog:
    series = {name: f[rec.path][()] for name, rec in records.REGISTRY.items() if rec.path in f}
    for needed in ("q", "w", "z", "z_ref", "u"):
        if needed not in series:
            raise KeyError(f"dataset {records.REGISTRY[needed].path!r} is missing")
    attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    status = [s.decode() if isinstance(s, bytes) else str(s) for s in f["trials/status"][()]]
    time = np.asarray(f["time"][()], dtype=float)
    true_params = np.asarray(f["trials/true_params"][()], dtype=float)
    R, T = series["q"].shape[:2]
    layout = log_layout(attrs)
    # Shapes that belong together (a crafted or damaged file need not have them).
    if time.shape != (R,) or true_params.shape != (T, layout.n_model) or len(status) != T:
        raise ValueError(
            f"inconsistent shapes: time {time.shape}, q {series['q'].shape}, true_params "
            f"{true_params.shape}, {len(status)} statuses"
        )
    for name, rec in records.REGISTRY.items():
        if name in series and series[name].shape != ((R, T) if rec.per_trial else (R,)) + rec.trailing_shape(layout):
            raise ValueError(f"{rec.path} has shape {series[name].shape}")
    metrics = json.loads(attrs["metrics_json"])
    if not isinstance(metrics, dict):
        raise ValueError("metrics_json is not a mapping")
    return RunLog(
        path=path, time=time, series=series, attrs=attrs, metrics=metrics, true_params=true_params, status=status
    )


POLES_FORMAT = 1

#: A gain file's first line (write_gain_file): how robustrack knows it wrote a file it may replace.
GAIN_HEADER = "# Robust gain K = [K2 K1 K0] written by 'robustrack synth-gain'"
is_gain_file = looks_like(b"robustrack_gain:")


def write_gain_file(path: Path, report: dict[str, Any]) -> None:
    """Write a gain file (YAML) that ``controller.gain_file`` accepts; atomically (locked partial, then rename)."""
    import yaml

    from robustrack.config.scenario import GAIN_FILE_FORMAT

    doc = {"robustrack_gain": GAIN_FILE_FORMAT, "robustrack_version": __version__, **report}
    text = (
        GAIN_HEADER
        + "; use it with\n# 'controller: {gain_file: <this file>}' in a scenario.\n"
        + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)
    )
    write_text_atomic(path, text, is_gain_file, "gain file")


def write_text_atomic(path: Path, text: str, ours: Any, what: str) -> None:
    """Write ``text`` to ``path`` through a claimed partial file; raise OutputError or WriteError."""
    with claim(Path(path), ours, what) as c, interrupt.on_hard_exit(c.discard):
        data = text.encode("utf-8", "surrogateescape")
        if free_bytes(c.partial) < len(data) + (64 << 10):
            raise DiskFullError(c.path)
        try:
            with open(c.partial, "wb") as fh:
                fh.write(data)
        except OSError as exc:
            reason = write_failure(exc)
            if reason is None:
                raise
            raise DiskFullError(c.path, reason) from None
        c.commit()


def write_pole_cloud(path: Path, poles: np.ndarray, report: dict[str, Any]) -> None:
    """Store the Monte Carlo pole cloud (N, 6) and its statistics for ``robustrack plot`` (Fig. 2).

    Like the log writer: free space checked first, and a refused write truncates the partial before HDF5
    closes it (HDF5 would otherwise retry its writes on close, and may crash).
    """
    with claim(Path(path), is_log, "pole-cloud file") as c, interrupt.on_hard_exit(c.discard):
        if free_bytes(c.partial) < 2 * poles.nbytes + (1 << 20):
            raise DiskFullError(c.path)
        f = h5py.File(c.partial, "w", locking=False, rdcc_nbytes=0)
        try:
            f.attrs["robustrack_poles"] = POLES_FORMAT
            f.attrs["robustrack_version"] = __version__
            f.attrs["report_json"] = jsonout.dumps(report)
            f.create_dataset("poles_real", data=poles.real, compression="gzip", compression_opts=1)
            f.create_dataset("poles_imag", data=poles.imag, compression="gzip", compression_opts=1)
            f.attrs["complete"] = True
            f.close()
        except (OSError, RuntimeError) as exc:
            reason = write_failure(exc)
            if reason is None:
                with contextlib.suppress(Exception):
                    f.close()
                raise
            with contextlib.suppress(OSError):
                os.ftruncate(c.fd, 0)  # type: ignore[arg-type]
            with contextlib.suppress(Exception):
                f.close()
            raise DiskFullError(c.path, reason) from None
        c.commit()


def read_pole_cloud(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """The pole cloud (N, 3 n_out) complex (n_out = 2: (N, 6)) and the gain report, or :class:`LogError`."""
    path = Path(path)
    with _open_h5(path) as f:
        if f.attrs.get("robustrack_poles", -1) != POLES_FORMAT:
            raise LogError(f"{path}: not a robustrack pole-cloud file (format {POLES_FORMAT})")
        try:
            poles = f["poles_real"][()] + 1j * f["poles_imag"][()]
            report = json.loads(f.attrs["report_json"])
            if poles.ndim != 2 or poles.shape[1] not in (6, 9) or not isinstance(report, dict):
                raise ValueError(f"poles of shape {poles.shape}")
            for key in ("K", "poles", "certificate"):
                if key not in report:
                    raise KeyError(f"the report has no {key!r}")
            return poles, report
        except (KeyError, OSError, RuntimeError, ValueError, TypeError) as exc:
            raise _damaged(path, exc) from None
