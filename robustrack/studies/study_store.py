"""A study's Zarr store (robustrack sensitivity, worst-case), written as its evaluations finish and resumable.

The store is created whole, like a sweep's (robustrack.io.store): every variable at its final shape, the
closed-loop results NaN, ``failure`` -1 and ``point_status`` 0 ('pending'); each finished task's points
are written into their rows and only then marked done, so a study stopped at any moment (Ctrl-C, a
killed process) keeps every finished task. Rerun with the same command, the study replays: points done
are read back instead of simulated (their box point checked against the one asked for, bit for bit),
and the rest are computed. A study's every batch of points is a deterministic function of its
settings and of the results before it (a Sobol or Morris design; differential evolution's generations
from its seeded generator and the earlier generations' values), so the replay reaches the same
points, the same worst case and the same store as an uninterrupted run.

The store's ``fingerprint`` attribute hashes what fixes the numbers (the resolved scenario, the
study's settings, the backend, robustrack's version); a store of another study is refused (exit 2)
unless ``--force``, and a directory robustrack did not write is never replaced.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from robustrack import __version__
from robustrack.io.outpath import Claim, lock
from robustrack.io.store import StoreError, check_study, create_zarr, is_study

__all__ = ["STUDY_FORMAT", "StudyStore", "fingerprint", "open_study"]

STUDY_FORMAT = 2
#: Points per chunk of a (point, ...) variable: a task's write rewrites one or two chunks of each variable.
POINT_CHUNK = 1024


def fingerprint(kind: str, scenario_yaml: str, settings: dict[str, Any]) -> str:
    """What fixes a study's numbers, hashed: ``kind``, the resolved scenario, ``settings``, the version."""
    text = json.dumps(
        {"format": STUDY_FORMAT, "kind": kind, "scenario": scenario_yaml, "settings": settings, "version": __version__},
        sort_keys=True,
    )
    return hashlib.sha256(text.encode()).hexdigest()


class StudyStore:
    """The writer of an open study store (a context manager: the lock is dropped on exit)."""

    def __init__(self, path: Path, claim: Claim, metrics: tuple[str, ...]) -> None:
        import zarr

        self.path, self.lock, self.metrics = path, claim, metrics
        self.group = zarr.open_group(str(path), mode="r+", zarr_format=2)
        self.arrays = {name: self.group[name] for name in self.group.array_keys()}
        self.status = np.asarray(self.arrays["point_status"][:])

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.group.attrs)

    def done(self, index: np.ndarray) -> np.ndarray:
        """Which of the points ``index`` (n,) are done (n,) bool."""
        return self.status[np.asarray(index, dtype=int)] == 1

    def read(self, index: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The values (n, K, m) and failure codes (n, K) of done points ``index``, asked for at box points ``X``.

        Raises StoreError when a stored point is not the one asked for (the store was written by other
        code: robustrack's or scipy's version changed the sequence of points).
        """
        index = np.asarray(index, dtype=int)
        stored = np.asarray(self.arrays["X"].oindex[index, :])
        if not np.array_equal(stored, X):
            raise StoreError(
                f"{self.path}: its points differ from the ones this study asks for (written by other code?); "
                "give another --out, or --force to replace it"
            )
        values = np.stack([np.asarray(self.arrays[m].oindex[index, :]) for m in self.metrics], axis=-1)
        return values, np.asarray(self.arrays["failure"].oindex[index, :])

    def write(
        self, index: np.ndarray, X: np.ndarray, values: np.ndarray, failure: np.ndarray, true: np.ndarray
    ) -> None:
        """Points ``index`` (n,): box points (n, k), values (n, K, m), failure codes (n, K), truth (n, 5); done."""
        index = np.asarray(index, dtype=int)
        self.arrays["X"].oindex[index, :] = X
        for j, m in enumerate(self.metrics):
            self.arrays[m].oindex[index, :] = values[:, :, j]
        self.arrays["failure"].oindex[index, :] = failure
        self.arrays["true_params"].oindex[index, :] = true
        self.arrays["point_status"].oindex[index] = 1  # last: a point is done only once its numbers are in
        self.status[index] = 1

    def put(self, name: str, values: Any) -> None:
        """A whole variable of the store's final results (an index, the search's history)."""
        self.arrays[name][...] = np.asarray(values)

    def finish(self, **attrs: Any) -> None:
        """Record the results' attributes and mark the study complete (consolidated metadata rewritten)."""
        import zarr

        self.group.attrs.update({**attrs, "complete": True})
        zarr.consolidate_metadata(str(self.path), zarr_format=2)

    def __enter__(self) -> StudyStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.lock.discard()


def open_study(path: Path, ds_factory: Any, fp: str, metrics: tuple[str, ...], force: bool = False) -> StudyStore:
    """Open ``path`` for a study of fingerprint ``fp``: resume it, create it from ``ds_factory()``, or refuse.

    A study store of another fingerprint is refused (StoreError) unless ``force`` (then replaced); a path that
    is not a study store is never replaced (robustrack.io.store.check_study).
    """
    path = Path(path)
    check_study(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    claim = lock(path.with_name(path.name + ".lock"), "study store")
    try:
        if is_study(path):
            attrs = json.loads((path / ".zattrs").read_text()) if (path / ".zattrs").is_file() else {}
            if attrs.get("fingerprint") != fp:
                if not force:
                    what = (
                        f"robustrack {attrs.get('robustrack_version')}"
                        if attrs.get("robustrack_version") != __version__
                        else "another study (its scenario, options or backend differ)"
                    )
                    raise StoreError(
                        f"{path}: holds the results of {what}; give another --out, or --force to replace them"
                    )
                shutil.rmtree(path)
        if not is_study(path):
            _create(path, ds_factory())
        return StudyStore(path, claim, metrics)
    except BaseException:
        claim.discard()
        raise


def _create(path: Path, ds: Any) -> None:
    encoding = {}
    for name, var in ds.data_vars.items():
        chunks = tuple(min(POINT_CHUNK, n) if d == "point" else n for d, n in zip(var.dims, var.shape, strict=True))
        encoding[name] = {"chunks": chunks}
    create_zarr(path, ds, encoding)
