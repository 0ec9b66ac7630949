"""Output paths claimed before any work: checks, an exclusive lock, and an atomic commit.

Every file robustrack writes (logs, gain files, pole clouds, figures, reports)
goes through :func:`claim` before the work that produces it starts:

* a directory, an uncreatable parent, a missing permission or a read-only
  filesystem is an :class:`OutputError` (the CLI's exit code 2) *before*
  start-up work, not after a run;
* a file at the path that robustrack did not write is never replaced;
* the data goes to ``NAME.partial``, which the claim holds under an exclusive
  ``flock``: a second run aimed at the same path is refused at once, also
  when HDF5's own file locking is off (``HDF5_USE_FILE_LOCKING=FALSE``; the
  log writer opens the partial with HDF5 locking off, since ours covers it);
* a partial left by a killed run (SIGKILL, power loss) holds no lock, so the
  next run at that path takes it over and truncates it;
* :meth:`Claim.commit` renames the partial to the final name inside
  :func:`robustrack.core.interrupt.critical`, so a file with the final name is
  always complete, and an interrupted run leaves an existing file untouched.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robustrack.core import interrupt

__all__ = [
    "Claim",
    "DiskFullError",
    "OutputError",
    "WriteError",
    "check",
    "claim",
    "free_bytes",
    "is_disk_full",
    "lock",
    "looks_like",
    "printable",
    "write_failure",
]


class OutputError(Exception):
    """A path robustrack must not or cannot write; the message names it and says why (exit code 2)."""


class WriteError(OSError):
    """Writing ``path`` failed during the work (full disk, size limit, its folder removed): exit code 1."""

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(reason)
        self.path = path
        self.reason = reason

    def __str__(self) -> str:
        return f"{self.reason} writing {printable(self.path)}"


class DiskFullError(WriteError):
    """The filesystem filled up while writing ``path`` (the partial file was removed)."""

    def __init__(self, path: Path, reason: str = "no space left on device") -> None:
        super().__init__(path, reason)


def printable(path: Any) -> str:
    """A path as text that survives UTF-8 output: undecodable bytes of the file name shown as U+FFFD."""
    return os.fsencode(str(path)).decode("utf-8", "replace")


def write_failure(exc: BaseException) -> str | None:
    """Why a write failed when it is the filesystem's doing (full, quota, size limit), else None.

    Reads OSError's errno, or HDF5's text inside h5py's RuntimeError.
    """
    reasons = {
        errno.ENOSPC: "no space left on device",
        errno.EDQUOT: "disk quota exceeded",
        errno.EFBIG: "file size limit exceeded (ulimit -f)",
    }
    if isinstance(exc, OSError) and exc.errno in reasons:
        return reasons[exc.errno]
    text = str(exc)
    for code, reason in reasons.items():
        if os.strerror(code) in text or f"errno = {code}," in text:
            return reason
    return None


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` is a write that the filesystem refused (:func:`write_failure`)."""
    return write_failure(exc) is not None


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged user may still write on the filesystem holding ``path`` (or its nearest parent)."""
    p = Path(path).absolute()
    while not p.exists():
        p = p.parent
    st = os.statvfs(p)
    return st.f_bavail * st.f_frsize


def _regular(path: Path) -> bool:
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        return False


def looks_like(marker: bytes, limit: int = 1 << 16) -> Callable[[Path], bool]:
    """A test of 'robustrack wrote this file': a regular file with ``marker`` among its first ``limit`` bytes."""

    def test(path: Path) -> bool:
        if not _regular(path):  # a FIFO or a device would block or never end
            return False
        try:
            with open(path, "rb") as f:
                return marker in f.read(limit)
        except OSError:
            return False

    return test


#: What the partial file of a killed robustrack run starts with or holds (HDF5 logs, text and figure files).
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def _stale_partial(path: Path) -> bool:
    """Whether an existing, unlocked ``NAME.partial`` is one robustrack left (so it may be taken over)."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return True
    if not stat.S_ISREG(st.st_mode):
        return False
    if st.st_size == 0:
        return True
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return False
    return head.startswith(_HDF5_SIGNATURE) or b"robustrack" in head


def _reason(exc: OSError) -> str:
    if exc.errno == errno.EROFS:
        return "the filesystem is read-only"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return "permission denied"
    if exc.errno == errno.ENOSPC:
        return "no space left on device"
    return exc.strerror or str(exc)


@dataclass
class Claim:
    """A locked ``NAME.partial`` for ``path``; commit it or release it (a ``with`` block does the latter)."""

    path: Path
    partial: Path
    fd: int | None

    def commit(self) -> None:
        """Rename the partial to the final name (atomic; not cut by a signal), then drop the lock."""
        with interrupt.critical():
            if self.path.is_dir():
                # A directory created at the path during the run: do not move the data into it.
                raise WriteError(self.path, "a directory appeared at the output path during the run")
            try:
                same = self.fd is not None and os.stat(self.partial).st_ino == os.fstat(self.fd).st_ino
            except OSError:
                same = False
            if not same:
                raise WriteError(self.path, "its partial file (or its folder) was removed during the run")
            try:
                os.replace(self.partial, self.path)
            except OSError as exc:
                raise WriteError(self.path, _reason(exc)) from None
            self._unlock()

    def discard(self) -> None:
        """Remove the partial (if still ours) and drop the lock."""
        if self.fd is not None:
            with contextlib.suppress(OSError):
                if os.stat(self.partial).st_ino == os.fstat(self.fd).st_ino:
                    if self.partial.is_dir():
                        shutil.rmtree(self.partial)
                    else:
                        self.partial.unlink()
        self._unlock()

    def _unlock(self) -> None:
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.close(self.fd)  # closing the descriptor drops the flock
            self.fd = None

    def __enter__(self) -> Claim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.discard()


def check(path: Path, ours: Callable[[Path], bool], what: str) -> None:
    """Raise :class:`OutputError` if robustrack must not or cannot write ``path`` (no lock, nothing written).

    Refused: an empty name, a directory, anything but a regular file (a FIFO would block), a file
    robustrack did not write (``ours``), a parent that is a file, a name the filesystem rejects.
    """
    path = Path(path)
    if path.name in ("", ".", ".."):
        raise OutputError(f"{printable(path)}: is a directory; give a file name for the {what}")
    try:
        st = os.stat(path) if os.path.lexists(path) else None
        if st is not None and stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{printable(path)}: is a directory; give a file name for the {what}")
        if st is not None and not stat.S_ISREG(st.st_mode):
            raise OutputError(f"{printable(path)}: exists and is not a regular file (a pipe or a device?)")
        if st is not None and not ours(path):
            raise OutputError(
                f"{printable(path)}: exists and is not a robustrack {what} (or is damaged); robustrack does "
                "not replace files it did not write (move it away or choose another path)"
            )
        parent = path.parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        if parent.exists() and not parent.is_dir():
            raise OutputError(f"{printable(path)}: its parent {printable(parent)} is a file, not a directory")
    except OSError as exc:
        raise OutputError(f"{printable(path)}: {_reason(exc)}") from None


def claim(path: Path, ours: Callable[[Path], bool], what: str) -> Claim:
    """Check ``path`` (:func:`check`) and lock its partial file; raise :class:`OutputError` naming the problem.

    ``ours(path)`` says whether an existing file at ``path`` was written by
    robustrack (only such a file may be replaced); ``what`` names the kind of
    file in messages ("log", "gain file", ...). An existing ``NAME.partial``
    is taken over only when it is unlocked and robustrack's (a killed run's);
    it is never followed if it is a symbolic link.
    """
    path = Path(path)
    check(path, ours, what)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{printable(path)}: cannot create its directory: {_reason(exc)}") from None
    partial = path.with_name(path.name + ".partial")
    for _ in range(10):
        fd = _open_locked(path, partial, what)
        if fd is not None:
            break
    else:  # pragma: no cover - ten renames under our feet in a row
        raise OutputError(f"{printable(path)}: its partial file keeps being replaced by another process")
    if not _stale_partial(partial):
        os.close(fd)
        raise OutputError(
            f"{printable(partial)}: exists and is not a partial file robustrack left; move it away "
            "(robustrack writes there while it writes the file)"
        )
    try:
        os.ftruncate(fd, 0)  # a stale partial of a killed run is replaced
    except OSError as exc:
        os.close(fd)
        raise OutputError(f"cannot write {printable(path)}: {_reason(exc)}") from None
    return Claim(path=path, partial=partial, fd=fd)


def lock(path: Path, what: str) -> Claim:
    """Hold an exclusive ``flock`` on the file ``path`` (created if missing): a directory being written, say.

    Raise :class:`OutputError` when another process holds it. ``discard()`` removes the file and unlocks.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{path}: cannot create its directory {path.parent}: {_reason(exc)}") from None
    for _ in range(10):
        fd = _open_locked(path, path, what)
        if fd is not None:
            return Claim(path=path, partial=path, fd=fd)
    raise OutputError(f"{path}: keeps being replaced by another process")  # pragma: no cover


def _open_locked(path: Path, partial: Path, what: str) -> int | None:
    """Open and lock ``partial``; None when it was renamed or removed while we locked it (try again)."""
    try:
        st = os.lstat(partial)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise OutputError(f"cannot write {printable(path)}: {_reason(exc)}") from None
    if st is not None and stat.S_ISLNK(st.st_mode):
        raise OutputError(f"{printable(partial)}: is a symbolic link; robustrack does not write through it: remove it")
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise OutputError(f"{printable(partial)}: exists and is not a regular file; remove it")
    try:
        fd = os.open(partial, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
    except OSError as exc:
        raise OutputError(f"cannot write {printable(path)}: {_reason(exc)}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise OutputError(
            f"{path}: another robustrack run is writing this {what} (its {partial.name} is locked); "
            "wait for it to finish or choose another path"
        ) from None
    except OSError as exc:
        os.close(fd)
        raise OutputError(f"cannot lock {partial}: {_reason(exc)}") from None
    try:
        same = os.stat(partial).st_ino == os.fstat(fd).st_ino
    except FileNotFoundError:
        same = False
    if not same:  # the run that held it committed (renamed) or removed it meanwhile
        os.close(fd)
        return None
    return fd
