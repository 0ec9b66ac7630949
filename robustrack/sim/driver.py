"""The chunk loop of a run, written once for every backend: pipelined chunks of records handed to sinks.

A backend (the numpy one of :mod:`robustrack.sim.simulate`, the JAX one of
:mod:`robustrack.sim.backend_jax`) owns its trials' carries and supplies only how
to advance them by one chunk (:class:`Backend`); :func:`drive` runs the
chunks: it launches chunk n + 1 before it hands chunk n to the sinks, so the
workers or devices compute while this process accumulates metrics and writes
the log (a backend that can queue chunks, JAX's, keeps ``ahead`` = 2 in
flight, so that its devices never wait for this process), calls
``progress`` after every chunk, stops after the chunk in which the last
trial failed, and is interruptible at every chunk
(:func:`robustrack.core.interrupt.checkpoint`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from robustrack.core import interrupt

__all__ = ["Backend", "Chunks", "NoiseDraw", "Sink", "drive", "stride"]


class NoiseDraw(Protocol):
    """A chunk's noise for the trials ``trials`` (a slice of the batch): (steps, T_slice, dim) per sensor name;
    with ``out`` (per sensor a C-ordered buffer (T_slice, S >= steps, dim)), drawn into its rows ``[k, :steps]``
    and ``out`` returned (:func:`robustrack.sim.simulate._draw_noise`)."""

    def __call__(
        self, steps: int, trials: slice = ..., out: dict[str, np.ndarray] | None = None
    ) -> dict[str, np.ndarray]: ...


class Sink(Protocol):
    """Receives the records ``start .. start + len(chunk['t'])`` of a run.

    A sink with a ``stride`` attribute (int) reads only the records whose index is a multiple of it
    (a log's ``log_every``); when every sink has one, a backend may send only those records
    (the JAX driver does): the chunk then names them, ``k`` (S',) [record index], with ``t`` their times.
    """

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None: ...


def stride(sinks: Sequence[Sink]) -> int:
    """The records every sink of ``sinks`` is served by: multiples of this (1: all; no sinks: 1)."""
    strides = [getattr(s, "stride", 1) for s in sinks]
    return math.gcd(*strides) if strides else 1


class Backend(Protocol):
    """What a backend supplies to :func:`drive`: its trials' carries advanced one chunk at a time.

    A backend with an ``ahead`` attribute (int, default 1) keeps that many
    chunks in flight: with 2, chunk n + 1 is already launched when chunk n is
    waited for (so the launch cannot need chunk n's carries on the host), and
    a run that stops after chunk n discards chunk n + 1: its ``all_failed``,
    ``finish`` and results are those of the chunk last waited for.
    """

    def launch(self, c0: int, steps: int) -> Any:
        """Start the records ``c0 .. c0 + steps - 1``; may return before they are computed (a handle)."""
        ...

    def wait(self, pending: Any) -> Any:
        """Make ``pending`` the chunk last waited for; may block until it is computed (numpy: the carries are
        then those after it; JAX, with a chunk ahead, blocks only where its results are read)."""
        ...

    def all_failed(self) -> bool:
        """Whether every trial has failed by the end of the chunk last waited for."""
        ...

    def records(self, done: Any) -> dict[str, np.ndarray]:
        """The waited-for chunk's records on the host: (S, T, ...) each, (S, ...) the shared ones."""
        ...

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        """Each trial's failure code and failure step (T,) after the chunk last waited for."""
        ...


@dataclass(frozen=True)
class Chunks:
    """A :class:`Backend` made of functions (a backend whose state lives in closures)."""

    launch: Callable[[int, int], Any]
    wait: Callable[[Any], Any]
    all_failed: Callable[[], bool]
    records: Callable[[Any], dict[str, np.ndarray]]
    finish: Callable[[], tuple[np.ndarray, np.ndarray]]
    ahead: int = 1


def drive(
    backend: Backend,
    n_records: int,
    chunk_steps: int,
    dt: float,
    sinks: Sequence[Sink],
    progress: Callable[[int], None] | None,
) -> int:
    """Run records 0 .. n_records - 1 in chunks of ``chunk_steps``; return the records run.

    Each chunk's records, with its times ``t`` (S,) [s] = k ``dt`` added, go to
    every sink in order, then ``progress(records_done)``. The run stops after
    the chunk in which the last trial failed (the rest would only be NaN), so
    fewer than ``n_records`` may be run.
    """
    starts = range(0, n_records, chunk_steps)
    ahead = max(1, getattr(backend, "ahead", 1))
    queue = deque(backend.launch(c, min(chunk_steps, n_records - c)) for c in starts[:ahead])
    for n, c0 in enumerate(starts):
        interrupt.checkpoint()
        S = min(chunk_steps, n_records - c0)
        done = backend.wait(queue.popleft())
        stop = backend.all_failed()
        if n + ahead < len(starts) and not stop:  # it computes while this one goes to the sinks
            nxt = starts[n + ahead]
            queue.append(backend.launch(nxt, min(chunk_steps, n_records - nxt)))
        chunk = backend.records(done)
        chunk["t"] = (chunk["k"] if "k" in chunk else np.arange(c0, c0 + S)) * dt
        for sink in sinks:
            sink(c0, chunk)
        if progress is not None:
            progress(c0 + S)
        if stop:
            return c0 + S
    return n_records
