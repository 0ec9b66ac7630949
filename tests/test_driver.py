"""The one chunk loop (robustrack.sim.driver.drive) on a scripted backend: chunks, pipelining, early stop, Ctrl-C."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from robustrack.core import interrupt
from robustrack.sim import driver

pytestmark = pytest.mark.component


class Scripted:
    """A backend whose chunk from c0 holds c0 in every record and whose trials have all failed after ``fail_at``."""

    def __init__(self, fail_at: int | None = None) -> None:
        self.fail_at = fail_at
        self.events: list[tuple[str, int]] = []
        self.last = -1

    def launch(self, c0: int, steps: int) -> tuple[int, int]:
        self.events.append(("launch", c0))
        return c0, steps

    def wait(self, pending: tuple[int, int]) -> tuple[int, int]:
        self.events.append(("wait", pending[0]))
        self.last = pending[0] + pending[1]  # the carries are now those after this chunk
        return pending

    def all_failed(self) -> bool:
        return self.fail_at is not None and self.last > self.fail_at

    def records(self, done: tuple[int, int]) -> dict[str, np.ndarray]:
        c0, steps = done
        self.events.append(("records", c0))
        return {"x": np.full((steps, 2), float(c0)), "shared": np.full((steps,), float(c0))}

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(2, dtype=np.int8), np.full(2, -1)


def _run(backend: Scripted, n_records: int, chunk: int, **kw: Any) -> tuple[int, list[Any], list[int]]:
    seen: list[Any] = []
    done: list[int] = []

    def sink(start: int, c: dict[str, np.ndarray]) -> None:
        backend.events.append(("sink", start))
        seen.append((start, {k: v.copy() for k, v in c.items()}))

    return driver.drive(backend, n_records, chunk, 0.5, [sink], done.append, **kw), seen, done


def test_every_record_once_in_order_with_times_and_progress() -> None:
    b = Scripted()
    run, seen, done = _run(b, 10, 4)
    assert run == 10 and done == [4, 8, 10] and [s for s, _ in seen] == [0, 4, 8]
    t = np.concatenate([c["t"] for _, c in seen])
    np.testing.assert_array_equal(t, np.arange(10) * 0.5)
    for start, c in seen:
        assert c["x"].shape == (len(c["t"]), 2) and np.all(c["x"] == start) and np.all(c["shared"] == start)


def test_the_next_chunk_is_launched_before_this_one_goes_to_the_sinks() -> None:
    b = Scripted()
    _run(b, 10, 4)
    ev = b.events
    for c0, nxt in ((0, 4), (4, 8)):
        # waited for (its failures known), then the next launched, then its records built and handed on
        assert ev.index(("wait", c0)) < ev.index(("launch", nxt)) < ev.index(("records", c0)) < ev.index(("sink", c0))
    assert ev.count(("launch", 0)) == 1 and len([e for e in ev if e[0] == "launch"]) == 3


def test_run_stops_after_the_chunk_in_which_the_last_trial_failed() -> None:
    b = Scripted(fail_at=5)  # all failed by the end of the chunk 4 .. 7
    run, seen, done = _run(b, 12, 4)
    assert run == 8 and done == [4, 8] and [s for s, _ in seen] == [0, 4]
    assert ("launch", 8) not in b.events  # nothing computed that would only be thrown away


def test_a_signal_stops_the_loop_at_the_next_chunk() -> None:
    b = Scripted()

    def sink(start: int, c: dict[str, np.ndarray]) -> None:
        b.events.append(("sink", start))
        interrupt.stop_here(2)

    try:
        with pytest.raises(interrupt.Interrupted):
            driver.drive(b, 12, 4, 0.5, [sink], None)
    finally:
        interrupt.clear()
    assert [e for e in b.events if e[0] == "sink"] == [("sink", 0)]


class Ahead(Scripted):
    """A backend that queues chunks (as JAX does): two in flight."""

    ahead = 2


def test_two_chunks_in_flight_the_next_is_queued_before_this_one_is_waited_for() -> None:
    b = Ahead()
    run, seen, done = _run(b, 14, 4)
    assert run == 14 and done == [4, 8, 12, 14] and [s for s, _ in seen] == [0, 4, 8, 12]
    ev = b.events
    for c0 in (0, 4, 8):
        # chunk c0 + 4 is already running when chunk c0 is waited for; c0 + 8 is queued before c0's records
        assert ev.index(("launch", c0 + 4)) < ev.index(("wait", c0))
        if c0 + 8 < 14:
            assert ev.index(("wait", c0)) < ev.index(("launch", c0 + 8)) < ev.index(("records", c0))
    assert [e[1] for e in ev if e[0] == "launch"] == [0, 4, 8, 12]  # each chunk launched once


def test_two_in_flight_a_run_that_stops_discards_the_chunk_after_and_hands_on_none_of_it() -> None:
    b = Ahead(fail_at=5)  # all failed by the end of the chunk 4 .. 7
    run, seen, done = _run(b, 20, 4)
    assert run == 8 and done == [4, 8] and [s for s, _ in seen] == [0, 4]
    assert ("launch", 8) in b.events and ("launch", 12) not in b.events  # one chunk ahead, no more
    assert ("wait", 8) not in b.events and ("records", 8) not in b.events
