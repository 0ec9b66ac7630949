"""Sensors as data: what each measures, how noisy, how often, and which filter update it takes.

A :class:`Sensor` is a frozen record the loop (:func:`robustrack.loop.closed_loop.step`)
iterates over: a static Python loop, so each sensor is compiled in on JAX and
a disabled one costs nothing. Its measurement function ``h(x, p, layout, arm)``
takes states ``x`` (..., n) whose first 2n entries are ``[q, w]`` (the true
plant state or the filter's sigma points, :class:`~robustrack.model.layout.StateLayout`),
the model's parameter vector ``p`` (..., n_model) and the arm model
(:class:`~robustrack.model.arm.ArmModel`), in the array namespace of its inputs.
A *linear* sensor measures the states ``select`` (H picks them;
the exact Kalman update, :func:`robustrack.estimation.ukf.selected_update`); any other
takes the unscented update.

Each sensor's noise is its own stream (:func:`noise_seed`), spawned from the
trial's seed by the sensor's name, so enabling a sensor leaves every other
sensor's draws bit for bit as they were.

Adding a sensor: a builder ``f(std, every, layout) -> Sensor`` in :data:`BUILDERS`
and its section under ``sensors`` in the scenario (robustrack.config.scenario), which
:func:`robustrack.config.build.sensors` reads. The joint-rate tachometer below is the example.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from robustrack.model.arm import ORIENTATION, ArmModel
from robustrack.model.layout import StateLayout

__all__ = ["BUILDERS", "Sensor", "noise_seed"]

Array = Any


@dataclass(frozen=True)
class Sensor:
    """One sensor of the loop.

    ``std`` (dim,) the scenario's noise std per component (a trial may carry
    its own: ``TrialParams.std``); ``every`` measures at steps k with
    ``k % every == 0``; ``record`` the name of its measurement record (NaN
    where it does not fire); ``select`` the measured states of a linear sensor.
    """

    name: str
    record: str
    h: Callable[[Array, Array, StateLayout, ArmModel], Array]
    std: tuple[float, ...]
    every: int
    linear: bool
    select: tuple[int, int] | None = None  # [start, stop) of the measured states (a tuple: hashable, for JAX)
    unit: str = ""

    @property
    def dim(self) -> int:
        return len(self.std)

    @property
    def states(self) -> slice:
        """The states a linear sensor measures (H selects them)."""
        if self.select is None:
            raise ValueError(f"sensor {self.name!r} is not linear")
        return slice(*self.select)


def measure_q(x: Array, p: Array, layout: StateLayout, arm: ArmModel) -> Array:
    """Joint angles q (..., n)."""
    return x[..., layout.q]


def measure_w(x: Array, p: Array, layout: StateLayout, arm: ArmModel) -> Array:
    """Joint rates w (..., n)."""
    return x[..., layout.w]


def end_effector(x: Array, p: Array, layout: StateLayout, arm: ArmModel) -> Array:
    """End-effector position g(q; lengths) (..., 2) [m], each row with its own link lengths."""
    return arm.position(x[..., layout.q], p[..., layout.model_lengths])


def orientation(x: Array, p: Array, layout: StateLayout, arm: ArmModel) -> Array:
    """End-effector orientation theta = q1 + ... + qn (..., 1) [rad] (the pose task's third output)."""
    return arm.forward_kinematics(x[..., layout.q], p[..., layout.model_lengths])[..., ORIENTATION]


def _pair(s: slice) -> tuple[int, int]:
    return (s.start, s.stop)


def joint_encoders(std: float, every: int, layout: StateLayout) -> Sensor:
    return Sensor("joint", "y_joint", measure_q, (std,) * layout.n_joints, every, True, _pair(layout.q), "rad")


def position(std: float, every: int, layout: StateLayout) -> Sensor:
    # (x, y) whatever the task
    return Sensor("position", "y_pos", end_effector, (std,) * 2, every, False, None, "m")


def tachometer(std: float, every: int, layout: StateLayout) -> Sensor:
    return Sensor("tachometer", "y_rate", measure_w, (std,) * layout.n_joints, every, True, _pair(layout.w), "rad/s")


def orientation_sensor(std: float, every: int, layout: StateLayout) -> Sensor:
    return Sensor("orientation", "y_theta", orientation, (std,), every, False, None, "rad")


#: Scenario section name -> builder ``f(std, every, layout)`` (the section's noise std per component in its
#: unit, measuring every ``every`` steps), in the order the updates are applied each step (the paper's:
#: position, then joints).
BUILDERS: dict[str, Callable[[float, int, StateLayout], Sensor]] = {
    "position": position,
    "joint": joint_encoders,
    "tachometer": tachometer,
    "orientation": orientation_sensor,
}


def noise_seed(seed: int, name: str) -> np.random.SeedSequence:
    """The noise stream of sensor ``name`` in the trial of ``seed``.

    A grandchild of ``SeedSequence(seed)``: under its first child (the noise
    child; the second draws the truth), keyed by the CRC-32 of the name, so it
    depends on nothing but the seed and the name.
    """
    return np.random.SeedSequence(seed, spawn_key=(0, zlib.crc32(name.encode())))
