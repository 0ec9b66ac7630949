"""SIGINT and SIGTERM as a prompt, clean stop of every command.

Python's default SIGINT handler raises ``KeyboardInterrupt`` wherever the main
thread happens to be: inside a weakref callback or ``__del__`` it is printed
and ignored ("Exception ignored in ..."), inside a C call (a JAX compilation,
an XLA execution, a solver) it waits until that call returns, and a process
torn down with XLA threads still running may segfault. So robustrack handles
the two signals itself:

* the handlers (:func:`install`) only record the signal; the numerical work
  calls :func:`checkpoint` at safe points (every step of the numpy loop, every
  chunk of the JAX loop, between solves and figures), which raises
  :class:`Interrupted` there, and the ``with`` blocks on the way out remove
  partial files;
* the command's work runs in a thread (:func:`run_interruptible`) so that the
  main thread stays free to see the signal; if the work has not unwound
  within :data:`GRACE_S` (it is stuck in a long C call), the main thread runs
  the registered emergency cleanups (:func:`on_hard_exit`), prints the
  command's message and leaves with ``os._exit``;
* a second signal leaves at once the same way.

The exit code is the shell's: 128 + the signal number (130 for SIGINT, 143
for SIGTERM). A SIGINT that is ignored when the process starts (a background
job of a non-interactive shell, ``nohup``) stays ignored, as it would without
these handlers.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

__all__ = [
    "GRACE_S",
    "Interrupted",
    "checkpoint",
    "critical",
    "hard_exit",
    "install",
    "on_hard_exit",
    "requested",
    "run_interruptible",
]

T = TypeVar("T")

#: How long the work may take to unwind after a signal before the process leaves without it [s].
GRACE_S = 1.0

_stop = threading.Event()
_signum: int | None = None
_cleanups: list[Callable[[], None]] = []
_critical = threading.Lock()
_message: Callable[[], str] = lambda: "interrupted"  # noqa: E731
_installed = False


class Interrupted(BaseException):
    """Raised at a checkpoint after SIGINT or SIGTERM (a BaseException: ``except Exception`` does not eat it)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)  # the args pickle: a worker process's Interrupted reaches the parent
        self.signum = signum

    def __str__(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def _handler(signum: int, frame: Any) -> None:
    global _signum
    if _stop.is_set():  # the second signal: do not wait for the work any longer
        hard_exit()
    _signum = signum
    _stop.set()


def install() -> None:
    """Route SIGINT and SIGTERM to :func:`requested` / :func:`checkpoint` (main thread only; idempotent)."""
    global _installed
    if _installed or threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    _installed = True


def requested() -> int | None:
    """The signal received so far, or None."""
    return _signum if _stop.is_set() else None


def checkpoint() -> None:
    """Raise :class:`Interrupted` if a signal has arrived (about 50 ns when none has; 1 us in a worker)."""
    if _stop.is_set():
        raise Interrupted(_signum or signal.SIGINT)
    if _shared is not None and _shared.is_set():
        raise Interrupted(signal.SIGINT)


#: In a worker process: the parent's stop flag (a multiprocessing.Event), set when the parent is interrupted.
_shared: Any = None


def stop_here(signum: int) -> None:
    """Act as if ``signum`` had arrived (a worker told to stop by its client)."""
    global _signum
    _signum = signum
    _stop.set()


def clear() -> None:
    """Forget a stop request (a worker process that goes on to its next task)."""
    global _signum
    _stop.clear()
    _signum = None


def follow(event: Any) -> None:
    """In a worker process: let :func:`checkpoint` also stop when the parent sets ``event``."""
    global _shared
    _shared = event


@contextlib.contextmanager
def on_hard_exit(cleanup: Callable[[], None]) -> Iterator[None]:
    """Register ``cleanup`` (remove a partial file, stop worker processes) for a hard exit, within the block."""
    _cleanups.append(cleanup)
    try:
        yield
    finally:
        with contextlib.suppress(ValueError):
            _cleanups.remove(cleanup)


@contextlib.contextmanager
def critical() -> Iterator[None]:
    """A section a hard exit waits for (committing a file by rename); a checkpoint first."""
    with _critical:
        checkpoint()
        yield


def set_message(message: Callable[[], str]) -> None:
    """The one line printed when the command is interrupted (evaluated then, so it can say what is on disk)."""
    global _message
    _message = message


def hard_exit(code: int | None = None) -> None:
    """Run the emergency cleanups, print the command's message and leave now (``os._exit``)."""
    # Wait briefly for a commit in progress so that a rename is never cut in half.
    _critical.acquire(timeout=2.0)
    for cleanup in reversed(_cleanups):
        with contextlib.suppress(BaseException):
            cleanup()
    _leave(code if code is not None else 128 + (_signum or signal.SIGINT))


def _leave(code: int, hard: bool = True) -> None:
    with contextlib.suppress(BaseException):
        sys.stdout.flush()
    with contextlib.suppress(BaseException):
        sys.stderr.write(_message() + "\n")
        sys.stderr.flush()
    if hard or "jax" in sys.modules:
        # No interpreter teardown: work still in C (a compilation, XLA's threads running a chunk, an HDF5 call)
        # is not unwound, so nothing can crash on the way out. multiprocessing's own finalizers of priority
        # >= 0 run first (they unlink the worker pools' semaphores and never wait), else its resource tracker
        # would report them as leaked.
        mp_util = sys.modules.get("multiprocessing.util")
        if mp_util is not None:
            with contextlib.suppress(BaseException):
                mp_util._run_finalizers(0)
        os._exit(code)
    # Everything unwound: a normal exit, so multiprocessing's and HDF5's exit handlers release their resources.
    raise SystemExit(code)


def exit_interrupted(exc: Interrupted) -> None:
    """Leave after the work unwound from :class:`Interrupted` (its cleanups done): message, exit code."""
    _leave(exc.exit_code, hard=False)


def run_interruptible(work: Callable[[], T], grace_s: float = GRACE_S) -> T:
    """Run ``work()`` in a thread and return its result; signals stop it (see the module docstring).

    Exceptions from ``work`` are re-raised here, :class:`Interrupted` among them.
    """
    install()
    checkpoint()
    box: dict[str, Any] = {}

    def target() -> None:
        # SIGINT blocked here (it goes to the main thread), and so in every process this thread starts (worker
        # pools, Dask's nannies): a Ctrl-C in a terminal reaches the whole process group, and the workers are
        # stopped by this process instead.
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            box["result"] = work()
        except BaseException as exc:  # handed to the main thread
            box["error"] = exc

    thread = threading.Thread(target=target, name="robustrack-work", daemon=True)
    thread.start()
    deadline = None
    while thread.is_alive():
        thread.join(0.05)
        if _stop.is_set():
            deadline = deadline or time.monotonic() + grace_s
            if time.monotonic() > deadline:
                hard_exit()
    if "error" in box:
        raise box["error"]
    return box["result"]
