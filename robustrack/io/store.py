"""A sweep's results: one xarray Dataset in a Zarr store, written incrementally and resumable.

Layout (docs/sweeps.md): dimensions ``point``, ``trial`` and ``param``; one
coordinate per sweep axis along ``point``; every per-trial metric of
``robustrack run --json`` as a (point, trial) variable with ``units`` and
``long_name``; the per-parameter metrics as ``param_error_final_a`` and so on;
``failure`` codes and times; per point its ``seed``, ``point_status`` and
``point_message``; provenance in the attributes (the sweep file, the resolved
base scenario, versions). Zarr format 2 with consolidated metadata: any Zarr
reader opens it (``xarray.open_zarr(path)``), robustrack or not.

The store is created whole (every variable at its final shape, filled with
NaN or 'pending'), then each finished task's numbers are written into their
region; a point is marked done only after its numbers are written, so an
interrupted sweep resumes at the first point not done. Only the process that
runs the sweep writes, under a lock (``STORE.lock``) that refuses a second
sweep on the same store.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import platform
import shutil
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from robustrack import __version__
from robustrack.io.outpath import Claim, OutputError, lock
from robustrack.loop import closed_loop
from robustrack.loop.metrics import METRICS, PARAM_METRICS, POSE_ONLY, param_unit

__all__ = [
    "STORE_FORMAT",
    "Store",
    "StoreError",
    "check_study",
    "is_store",
    "is_study",
    "open_dataset",
    "open_for",
    "sweep_text",
]

STORE_FORMAT = 1
FAILURE_FLAGS = {-1: "not_run", **closed_loop.Failure.labels()}
POINT_FLAGS = {0: "pending", 1: "done", 2: "done_with_failed_trials", 3: "failed"}
#: Bytes per chunk of a (point, trial) variable: a task's write reads and rewrites about this much per variable.
CHUNK_BYTES = 64 << 10


class StoreError(OutputError):
    """A store that this sweep must not write (another sweep's, another version's, not robustrack's)."""


def _attrs(path: Path) -> dict[str, Any] | None:
    for name in (".zattrs", "zarr.json"):
        f = path / name
        if f.is_file():
            try:
                data = json.loads(f.read_text())
            except (OSError, ValueError):
                return None
            return data.get("attributes", data) if name == "zarr.json" else data
    return None


def is_store(path: Path) -> bool:
    """Whether ``path`` is a robustrack sweep store (a directory with robustrack's store attributes)."""
    attrs = _attrs(Path(path)) if Path(path).is_dir() else None
    return bool(attrs) and attrs.get("robustrack_store") == STORE_FORMAT


def sweep_text(path: Path) -> tuple[str, str]:
    """The sweep file's text and path as recorded in a store."""
    attrs = _attrs(path) or {}
    return attrs["sweep_yaml"], attrs["sweep_source"]


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "robustrack": __version__}
    for pkg in ("numpy", "scipy", "xarray", "zarr", "dask", "distributed", "jax", "h5py", "pydantic"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[pkg] = metadata.version(pkg)
    return out


def _point_chunk(trials: int, points: int) -> int:
    return int(max(1, min(points, CHUNK_BYTES // (8 * trials))))


def _coordinate(values: list[Any]) -> np.ndarray:
    if all(isinstance(v, bool) for v in values):
        return np.asarray(values, dtype=bool)
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return np.asarray(values, dtype=float)
    return np.asarray([v if isinstance(v, str) else json.dumps(v) for v in values], dtype=object)


def build_dataset(resolved: Any, command: str, backend: str) -> Any:
    """The empty store's Dataset: every variable at its final shape, NaN / -1 / 'pending'."""
    import xarray as xr

    spec, P = resolved.spec, len(resolved.points)
    # The base scenario's arm names the parameters (the paper's a, b, d, L1, L2; an arm section's a1, b2, ...).
    names = resolved.base.model_param_names()
    data = {**_metric_variables(resolved.base, P, spec.trials), **_trial_variables(resolved, names)}
    data |= _point_variables(resolved)
    coords: dict[str, Any] = {"point": np.arange(P), "trial": np.arange(spec.trials), "param": list(names)}
    for axis in spec.axes:
        attrs = {"long_name": axis.label}
        attrs.update({"path": axis.path} if axis.path else {"paths": json.dumps(axis.paths)})
        coords[axis.label] = (("point",), _coordinate([p.coords[axis.label] for p in resolved.points]), attrs)
    return xr.Dataset(data, coords=coords, attrs=_store_attrs(resolved, command, backend))


def _metric_variables(base: Any, P: int, T: int) -> dict[str, Any]:
    """Every per-trial metric of the base scenario's mode and arm, (point, trial), NaN until computed."""
    nan = np.full((P, T), np.nan)
    filter_only = ("position_estimate_error_max_m", "position_estimate_error_final_m", "within_3sigma_fraction")
    filter_mode, data = base.mode == "filter", {}
    for name, (units, long_name) in METRICS.items():
        if name in POSE_ONLY and base.n_joints != 3:
            continue
        if filter_mode or name not in (*filter_only, "nees_mean"):
            data[name] = (("point", "trial"), nan.copy(), {"units": units, "long_name": long_name})
    if filter_mode:
        for name, long_name in PARAM_METRICS.items():
            for p in base.model_param_names():
                data[f"{name}_{p}"] = (
                    ("point", "trial"),
                    nan.copy(),
                    {"units": param_unit(p), "long_name": f"{long_name} {p}"},
                )
    return data


def _trial_variables(resolved: Any, names: tuple[str, ...]) -> dict[str, Any]:
    """Each trial's failure code and time and its true parameters."""
    P, T = len(resolved.points), resolved.spec.trials
    flags = " ".join(FAILURE_FLAGS.values())
    return {
        "failure": (
            ("point", "trial"),
            np.full((P, T), -1, np.int8),
            {"long_name": "why the trial stopped counting", "flag_values": list(FAILURE_FLAGS), "flag_meanings": flags},
        ),
        "failure_time_s": (
            ("point", "trial"),
            np.full((P, T), np.nan),
            {"units": "s", "long_name": "time of the failure"},
        ),
        "true_params": (
            ("point", "trial", "param"),
            np.full((P, T, len(names)), np.nan),
            {"long_name": f"the trial's true {', '.join(names)} (base parameters [kg m^2], lengths [m])"},
        ),
    }


def _point_variables(resolved: Any) -> dict[str, Any]:
    """Each point's base seed, status, message and worker time."""
    P = len(resolved.points)
    seed_doc = (
        "the point's base seed: trial j uses seed + j (SeedSequence(sweep seed).spawn, or with seeds: common the "
        "sweep seed)"
    )
    return {
        "seed": (("point",), np.asarray([p.seed for p in resolved.points], dtype=np.int64), {"long_name": seed_doc}),
        "point_status": (
            ("point",),
            np.zeros(P, np.int8),
            {"flag_values": list(POINT_FLAGS), "flag_meanings": " ".join(POINT_FLAGS.values())},
        ),
        "point_message": (("point",), np.full(P, "", dtype=object), {"long_name": "why a point failed"}),
        "point_wall_time_s": (
            ("point",),
            np.full(P, np.nan),
            {"units": "s", "long_name": "worker time of the point's trials"},
        ),
    }


def _store_attrs(resolved: Any, command: str, backend: str) -> dict[str, Any]:
    """The store's attributes: what made it (sweep file, fingerprint, base scenario, versions, command)."""
    spec = resolved.spec
    return {
        "robustrack_store": STORE_FORMAT,
        "title": f"robustrack sweep {Path(resolved.source).name}",
        "sweep_source": resolved.source,
        "sweep_yaml": resolved.text,
        "sweep_json": json.dumps(spec.model_dump(mode="json"), sort_keys=True),
        "fingerprint": resolved.fingerprint,
        "base_scenario_yaml": resolved.base.to_yaml(),
        "design": spec.design,
        "axes": json.dumps(resolved.axis_names),
        "trials_per_point": spec.trials,
        **_provenance(command, backend),
    }


def _provenance(command: str, backend: str) -> dict[str, Any]:
    """What made a store: the backend, robustrack's and its dependencies' versions, when, and the command line."""
    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    return {
        "backend": backend,
        "robustrack_version": __version__,
        "versions": json.dumps(_versions()),
        "created_utc": now,
        "command": command,
        "history": f"{now}: {command}",
    }


class Store:
    """The writer of an open store (use as a context manager: the lock is dropped on exit)."""

    def __init__(self, path: Path, lock: Claim) -> None:
        import zarr

        self.path = path
        self.lock = lock
        self.group = zarr.open_group(str(path), mode="r+", zarr_format=2)
        self._arrays = {name: self.group[name] for name in self.group.array_keys()}

    def done_points(self) -> set[int]:
        status = self._arrays["point_status"][:]
        return {int(i) for i in np.flatnonzero((status == 1) | (status == 2))}

    def write_block(self, point: int, a: int, b: int, res: Any, wall_time_s: float = float("nan")) -> None:
        """Trials a .. b - 1 of ``point`` (a :class:`robustrack.sim.runner.MemberResult`) and their worker time [s]."""
        for name, values in res.metrics.items():
            if name in self._arrays:
                self._arrays[name][point, a:b] = values
        self._arrays["failure"][point, a:b] = res.failure
        self._arrays["failure_time_s"][point, a:b] = res.failure_time_s
        self._arrays["true_params"][point, a:b, :] = res.true_params
        self._failed = getattr(self, "_failed", set())
        if np.any(res.failure != 0):
            self._failed.add(point)
        self._wall = getattr(self, "_wall", {})
        self._wall[point] = self._wall.get(point, 0.0) + wall_time_s

    def finish_point(self, point: int, failed: str | None = None) -> None:
        """Mark ``point`` done (after its numbers), or failed with the reason."""
        if failed is not None:
            self._arrays["point_message"][point] = failed
            self._arrays["point_status"][point] = 3
            return
        self._arrays["point_message"][point] = ""
        self._arrays["point_wall_time_s"][point] = getattr(self, "_wall", {}).get(point, float("nan"))
        self._arrays["point_status"][point] = 2 if point in getattr(self, "_failed", set()) else 1

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.lock.discard()


def _lock(path: Path) -> Claim:
    """An exclusive lock on ``STORE.lock`` beside the store: a second sweep on it is refused at once."""
    return lock(path.with_name(path.name + ".lock"), "sweep store")


def open_for(path: Path, resolved: Any, force: bool = False, command: str = "", backend: str = "numpy") -> Store:
    """Open ``path`` to run ``resolved`` in it: create it, resume it, or refuse (StoreError, exit 2).

    A store of the same sweep (fingerprint) and robustrack version resumes; another sweep's, or another
    version's, is refused unless ``force`` (then it is replaced); a path that is not a robustrack store is
    never replaced.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise StoreError(f"{path}: exists and is a file, not a sweep store; choose another --out")
    if path.is_dir() and any(path.iterdir()) and not is_store(path):
        raise StoreError(
            f"{path}: exists and is not a robustrack sweep store; robustrack does not replace what it did not write"
        )
    lock = _lock(path)
    try:
        if is_store(path):
            attrs = _attrs(path) or {}
            if attrs.get("fingerprint") != resolved.fingerprint or attrs.get("robustrack_version") != __version__:
                what = (
                    "another sweep (its file or base scenario differ)"
                    if attrs.get("fingerprint") != resolved.fingerprint
                    else f"robustrack {attrs.get('robustrack_version')}"
                )
                if not force:
                    raise StoreError(
                        f"{path}: holds the results of {what}; give another --out, or --force to replace them"
                    )
                shutil.rmtree(path)
        if not is_store(path):
            _create(path, resolved, command, backend)
        return Store(path, lock)
    except BaseException:
        lock.discard()
        raise


def _create(path: Path, resolved: Any, command: str, backend: str) -> None:
    ds = build_dataset(resolved, command, backend)
    P, T = len(resolved.points), resolved.spec.trials
    pc = _point_chunk(T, P)
    encoding = {}
    for name, var in ds.data_vars.items():
        chunks = (pc, *var.shape[1:]) if var.dims[0] == "point" else var.shape
        encoding[name] = {"chunks": chunks}
    create_zarr(path, ds, encoding)


def create_zarr(path: Path, ds: Any, encoding: dict[str, Any]) -> None:
    """Write a new store ``path`` whole: into ``NAME.partial``, renamed when complete.

    ``path`` may be an empty directory (given as --out); a non-empty one is never removed (OSError)."""
    partial = path.with_name(path.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    ds.to_zarr(str(partial), mode="w", zarr_format=2, consolidated=True, encoding=encoding)
    if path.exists():
        path.rmdir()
    partial.rename(path)


def replace_zarr(path: Path, ds: Any, encoding: dict[str, Any]) -> None:
    """Write the whole store ``path`` (absent, an empty directory, or a store of the same study kind as ``ds``'s
    ``robustrack_study``: another study's is refused, StoreError), locked against another writer; an old store is
    replaced only once the new one is complete, so a failure or a signal leaves the old one whole (a crash
    between the two renames leaves it as ``NAME.old``)."""
    check_replaceable(path, ds.attrs["robustrack_study"])
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StoreError(f"{path}: cannot create its directory {path.parent} ({exc.strerror or exc})") from None
    claim = lock(path.with_name(path.name + ".lock"), "study store")
    try:
        if not is_study(path):
            create_zarr(path, ds, encoding)
            return
        new = path.with_name(path.name + ".new")
        if new.exists():
            shutil.rmtree(new)
        create_zarr(new, ds, encoding)
        old = path.with_name(path.name + ".old")
        if old.exists():
            shutil.rmtree(old)
        path.rename(old)
        new.rename(path)
        shutil.rmtree(old)
    finally:
        claim.discard()


def open_dataset(path: Path, grid: bool = False) -> Any:
    """The store as an xarray Dataset; ``grid``: one dimension per axis (grid designs)."""
    import xarray as xr

    if not is_store(path):
        raise StoreError(f"{path}: not a robustrack sweep store")
    ds = xr.open_zarr(str(path), consolidated=True)
    if not grid:
        return ds
    if ds.attrs.get("design") != "grid":
        raise StoreError(f"{path}: only a grid design has one dimension per axis (this is '{ds.attrs['design']}')")
    axes = json.loads(ds.attrs["axes"])
    if len(axes) == 1:
        return ds.swap_dims(point=axes[0]).drop_vars("point")
    return ds.set_index(point=axes).unstack("point")


# --- studies of the uncertainty box (robustrack sensitivity, worst-case) ------------------------------------


def is_study(path: Path) -> bool:
    """Whether ``path`` is a store written by robustrack sensitivity, worst-case or identify."""
    attrs = _attrs(Path(path)) if Path(path).is_dir() else None
    return bool(attrs) and attrs.get("robustrack_study") in ("sensitivity", "worst-case", "identify")


def check_study(path: Path) -> None:
    """Raise :class:`StoreError` unless ``path`` is absent, an empty directory, or a study store (replaced)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise StoreError(f"{path}: exists and is a file, not a study store; choose another --out")
    if path.is_dir() and any(path.iterdir()) and not is_study(path):
        raise StoreError(
            f"{path}: exists and is not a robustrack study store; robustrack does not replace what it did not write"
        )
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise StoreError(f"{path}: its parent {parent} is a file, not a directory")


def check_replaceable(path: Path, kind: str) -> None:
    """:func:`check_study`, and a study store at ``path`` must be of ``kind``: robustrack replaces its own
    results of the same command, never another study's (a worst case or a sensitivity study resumes)."""
    check_study(path)
    attrs = _attrs(Path(path)) if Path(path).is_dir() else None
    if attrs and attrs.get("robustrack_study") not in (None, kind):
        raise StoreError(
            f"{path}: holds a robustrack {attrs['robustrack_study']} study; robustrack {kind} does not replace it "
            "(choose another --out)"
        )


def study_attrs(kind: str, scenario_yaml: str, source: str, command: str, backend: str) -> dict[str, Any]:
    """Provenance attributes of a study store (the same as a sweep store's, where they apply)."""
    return {
        "robustrack_study": kind,
        "title": f"robustrack {kind} {Path(source).name}",
        "scenario_source": source,
        "scenario_yaml": scenario_yaml,
        **_provenance(command, backend),
    }
