"""Time left of a long job from its throughput since it began: the estimate every progress bar shows.

rich's own ``TimeRemainingColumn`` divides the work done by the time between the first and last progress
updates of the last 30 s. A sweep's or study's updates come when tasks finish, and workers running
tasks in parallel finish them moments apart: two updates 0.05 s apart for two tasks of 10 s each gave
a speed 200 times too high (issue 19: ``0:00:03`` with 20 s to go), no estimate at all when the window
held one update, and an estimate that did not move between updates.

* :class:`Eta` (``robustrack run``: one job whose steps are reported often): the finish time extrapolated
  from the mean throughput since the first update, counted down to between updates.
* :class:`ScheduleEta` (sweeps and studies: tasks on W workers): the worker time per unit of work
  measured on the finished tasks, and the tasks left (those running and those queued, in their order,
  a batch starting only after the one before it, as a study's generations do) laid out on the W
  workers. A mean throughput since the start would count the start-up and ignore that the last tasks
  are already half done. Measured error before and after: docs/sweeps.md (scripts/eta_error.py).
"""

from __future__ import annotations

import datetime
import time
from collections.abc import Callable

from rich.progress import ProgressColumn, Task
from rich.text import Text

__all__ = ["Eta", "ScheduleEta", "TimeLeftColumn", "format_seconds"]


class Eta:
    """The time left of ``total`` units of work [s], from the updates of the units done.

    The first :meth:`update` is the baseline (work done before it, e.g. points of a resumed sweep, and
    its time are not extrapolated); each later one sets the estimated finish time
    ``t0 + (t - t0) (total - done0) / (done - done0)``, which :meth:`remaining` counts down to.
    """

    def __init__(self, total: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.total = float(total)
        self.clock = clock
        self.t0: float | None = None
        self.done0 = 0.0
        self.done = 0.0
        self.finish: float | None = None

    def update(self, done: float) -> None:
        """``done`` units are finished now (cumulative, including those before the first update)."""
        now = self.clock()
        self.done = float(done)
        if self.t0 is None:
            self.t0, self.done0 = now, self.done
            return
        work = self.done - self.done0
        if work > 0:
            self.finish = self.t0 + (now - self.t0) * (self.total - self.done0) / work

    def remaining(self) -> float | None:
        """Seconds left (0 when all is done), or None before anything was done since the baseline."""
        if self.done >= self.total:
            return 0.0
        if self.finish is None:
            return None
        return max(0.0, self.finish - self.clock())


class ScheduleEta:
    """The time left of tasks run by ``workers`` workers, in order [s].

    ``tasks``: (batch, units) per task in the order they are handed out; a task starts when a worker is
    free and every task of an earlier batch has finished. :meth:`begin` when the first tasks are handed
    out, :meth:`finished` as each one ends (with its worker's busy time, which excludes the worker's
    start-up and JAX's compilation): the busy seconds per unit of the finished tasks price the others.
    """

    def __init__(self, tasks: list[tuple[int, float]], workers: int, clock: Callable[[], float] = time.monotonic):
        self.batch = [int(b) for b, _ in tasks]
        self.units = [float(u) for _, u in tasks]
        self.workers = max(1, int(workers))
        self.clock = clock
        self.start: list[float | None] = [None] * len(tasks)
        self.ended = [False] * len(tasks)
        self.busy_s = 0.0
        self.units_done = 0.0
        self._seen = 0

    def add(self, tasks: list[tuple[int, float]]) -> list[int]:
        """Append tasks (a batch planned later); their indices."""
        first = len(self.units)
        for b, u in tasks:
            self.batch.append(int(b))
            self.units.append(float(u))
            self.start.append(None)
            self.ended.append(False)
        self._dispatch(self.clock())
        return list(range(first, len(self.units)))

    def begin(self) -> None:
        """The tasks are handed out now."""
        self._dispatch(self.clock())

    def finished(self, index: int, busy_s: float) -> None:
        """Task ``index`` has ended; its worker was busy ``busy_s`` seconds with it."""
        now = self.clock()
        if self.start[index] is None:
            self.start[index] = now - busy_s
        self.ended[index] = True
        self.busy_s += max(0.0, busy_s)
        self.units_done += self.units[index]
        self._dispatch(now)

    def sync(self, finished: list[tuple[int, float]]) -> None:
        """Take the entries of ``finished`` (index, busy time) not seen yet (a progress record's list)."""
        for index, busy_s in finished[self._seen :]:
            self.finished(index, busy_s)
        self._seen = max(self._seen, len(finished))

    def _dispatch(self, now: float) -> None:
        running = sum(1 for s, e in zip(self.start, self.ended, strict=True) if s is not None and not e)
        for i in range(len(self.units)):
            if running >= self.workers:
                return
            if self.start[i] is None:
                if any(not self.ended[j] for j in range(i) if self.batch[j] < self.batch[i]):
                    return
                self.start[i] = now
                running += 1

    def remaining(self) -> float | None:
        """Seconds until the last task ends (0 when all have), or None before one has finished."""
        if all(self.ended):
            return 0.0
        if self.units_done <= 0:
            return None
        per_unit = self.busy_s / self.units_done
        now = self.clock()
        free: list[float] = []
        batch_end: dict[int, float] = {}
        for i, (s, e) in enumerate(zip(self.start, self.ended, strict=True)):
            if s is not None and not e:
                end = max(now, s + per_unit * self.units[i])
                free.append(end)
                batch_end[self.batch[i]] = max(batch_end.get(self.batch[i], now), end)
        free += [now] * (self.workers - len(free))
        free.sort()
        last = max(free)
        for i, (s, e) in enumerate(zip(self.start, self.ended, strict=True)):
            if s is not None or e:
                continue
            ready = max([now, *(t for b, t in batch_end.items() if b < self.batch[i])])
            begin = max(free.pop(0), ready)
            end = begin + per_unit * self.units[i]
            free.append(end)
            free.sort()
            batch_end[self.batch[i]] = max(batch_end.get(self.batch[i], now), end)
            last = max(last, end)
        return max(0.0, last - now)


def format_seconds(s: float | None) -> str:
    """``h:mm:ss``, or ``-:--:--`` when unknown."""
    return "-:--:--" if s is None else str(datetime.timedelta(seconds=round(s)))


class TimeLeftColumn(ProgressColumn):
    """A rich column showing the task's ``eta`` field (an :class:`Eta` or :class:`ScheduleEta`): ``left 0:01:23``."""

    max_refresh = 0.5

    def render(self, task: Task) -> Text:
        eta = task.fields.get("eta")
        left = eta.remaining() if isinstance(eta, (Eta, ScheduleEta)) else None
        return Text(f"left {format_seconds(left)}", style="progress.remaining")
