"""robustrack.sim.eta against schedules whose time left is known exactly (a fake clock)."""

from __future__ import annotations

import pytest

from robustrack.sim.eta import Eta, ScheduleEta, format_seconds

pytestmark = pytest.mark.unit


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_two_workers_finishing_together_give_the_time_of_the_tasks_left() -> None:
    """Six tasks of 10 s on 2 workers: after the first two (0.05 s apart) 20 s are left, and they count down.

    rich's window estimate, fed such updates, divides one task by 0.05 s (issue 19's bug; scripts/eta_error.py).
    """
    clock = Clock()
    eta = ScheduleEta([(0, 1.0)] * 6, workers=2, clock=clock)
    eta.begin()
    assert eta.remaining() is None
    clock.t += 10.0
    eta.finished(0, 10.0)
    clock.t += 0.05
    eta.finished(1, 10.05)
    assert eta.remaining() == pytest.approx(20.0, abs=0.1)
    clock.t += 5.0
    assert eta.remaining() == pytest.approx(15.0, abs=0.1)  # counts down between updates


def test_the_last_task_running_counts_its_own_progress() -> None:
    """Three tasks of 10 s on 2 workers: when the first two end, the third has just started; 10 s left.

    One of 3 unequal parts: tasks of 2, 1 and 1 units, 10 s per unit: the 2-unit task is still running
    (started at 0, ends at 20) when the two 1-unit tasks have ended at 10 and 20.
    """
    clock = Clock()
    eta = ScheduleEta([(0, 2.0), (0, 1.0), (0, 1.0)], workers=2, clock=clock)
    eta.begin()
    clock.t += 10.0
    eta.finished(1, 10.0)  # task 2 starts now on the freed worker
    assert eta.remaining() == pytest.approx(10.0)  # both running tasks end at t0 + 20
    clock.t += 10.0
    eta.finished(2, 10.0)
    assert eta.remaining() == pytest.approx(0.0)  # task 0 is due now
    eta.finished(0, 20.0)
    assert eta.remaining() == 0.0


def test_batches_run_one_after_the_other() -> None:
    """A search's generations: batch b + 1 starts when batch b has ended, whatever the free workers."""
    clock = Clock()
    eta = ScheduleEta([(0, 1.0), (1, 1.0), (2, 1.0), (3, 4.0)], workers=4, clock=clock)
    eta.begin()
    clock.t += 3.0
    eta.finished(0, 3.0)
    assert eta.remaining() == pytest.approx(3.0 + 3.0 + 12.0)


def test_startup_before_the_first_task_is_not_extrapolated() -> None:
    clock = Clock()
    eta = ScheduleEta([(0, 1.0)] * 4, workers=1, clock=clock)
    eta.begin()
    clock.t += 30.0  # 25 s of start-up, then the task's 5 s
    eta.finished(0, 5.0)
    assert eta.remaining() == pytest.approx(15.0)


def test_run_eta_extrapolates_from_its_first_update() -> None:
    clock = Clock()
    eta = Eta(100, clock=clock)
    eta.update(1)  # after JAX's compilation: the baseline
    assert eta.remaining() is None
    clock.t += 10.0
    eta.update(11)
    assert eta.remaining() == pytest.approx(89.0)
    eta.update(100)
    assert eta.remaining() == 0.0
    assert format_seconds(None) == "-:--:--" and format_seconds(3725.4) == "1:02:05"
