"""The records a step returns, declared once: name, HDF5 path, shape, trial axis, units, description.

:func:`robustrack.loop.closed_loop.step` returns one array per record; the drivers
(:mod:`robustrack.sim.driver`) stack them into chunks, (S, T, *shape) or, for a
record shared by every trial, (S, *shape); the HDF5 writer and reader
(:mod:`robustrack.io.log`, docs/hdf5.md), the metrics and the figures read
paths, shapes, units and descriptions from :data:`REGISTRY`. A record's shape
names sizes of the run's :class:`~robustrack.model.layout.StateLayout` ("n_joints",
"n_task", "n_state"), so it follows the layout. Which records a step returns
depends on the run's structure (:attr:`Record.when`, :func:`expected`);
tests/test_records.py checks a step's records against this registry.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

from robustrack.model.layout import StateLayout

__all__ = ["REGISTRY", "SHARED", "Record", "expected", "label", "trailing_shape", "unit"]

#: When a step returns a record: always; in mode 'filter'; in mode 'filter' with
#: ``simulation.log_full_covariance``; when an enabled sensor measures into it (``Sensor.record``).
When = Literal["always", "filter", "full_cov", "sensor"]


@dataclass(frozen=True)
class Record:
    """One record of a step.

    ``shape`` is its trailing shape (after the record and trial axes): sizes,
    or names of :class:`~robustrack.model.layout.StateLayout` sizes. ``unit`` is
    the UDUNITS-style text written as the HDF5 ``units`` attribute ("1":
    dimensionless); ``description`` (without units) as ``description``.
    """

    name: str
    path: str  # the HDF5 dataset (group/name)
    shape: tuple[int | str, ...]
    per_trial: bool  # False: the same for every trial (no trial axis)
    unit: str
    description: str
    when: When = "always"

    def trailing_shape(self, layout: StateLayout) -> tuple[int, ...]:
        """The trailing shape in a run of state layout ``layout``."""
        return tuple(d if isinstance(d, int) else int(getattr(layout, d)) for d in self.shape)


#: What a 3-link arm's pose task adds to the task records (robustrack.model.arm: x, y, then theta).
_POSE = " (x, y; a 3-link arm's pose adds theta [rad])"
_POSE_RATE = " (x, y; a pose adds theta's, in rad)"
# The estimated states' units, by state (state_names: q, w, then model parameters).
_STATES = "rad, rad/s, kg m^2 or m by state"
_SQUARES = "squares of the states' units"
_PRODUCTS = "products of the states' units"

#: Every record, by name, in the order the log lists them.
REGISTRY: dict[str, Record] = {
    r.name: r
    for r in (
        Record("q", "truth/q", ("n_joints",), True, "rad", "true joint angles"),
        Record("w", "truth/w", ("n_joints",), True, "rad/s", "true joint rates"),
        Record("z", "truth/z", ("n_task",), True, "m", "true end-effector position" + _POSE),
        Record("z_ref", "reference/z", ("n_task",), False, "m", "reference position" + _POSE),
        Record("dz_ref", "reference/dz", ("n_task",), False, "m/s", "reference velocity" + _POSE_RATE),
        Record("ddz_ref", "reference/ddz", ("n_task",), False, "m/s^2", "reference acceleration" + _POSE_RATE),
        Record("u", "control/u", ("n_joints",), True, "N m", "joint torque applied from this record to the next"),
        Record("e_int", "control/e_int", ("n_task",), True, "m s", "integral of the estimated task error" + _POSE),
        Record("x_hat", "estimate/x", ("n_state",), True, _STATES, "estimate of the states state_names", "filter"),
        Record("P_diag", "estimate/P_diag", ("n_state",), True, _SQUARES, "estimate covariance diagonal", "filter"),
        Record("P", "estimate/P", ("n_state", "n_state"), True, _PRODUCTS, "full estimate covariance", "full_cov"),
        Record("nees", "estimate/nees", (), True, "1", "normalised estimation error squared", "filter"),
        Record("z_hat", "estimate/z", ("n_task",), True, "m", "estimated end-effector position" + _POSE, "filter"),
        Record("y_joint", "measurements/joint", ("n_joints",), True, "rad", "joint measurement, NaN if none", "sensor"),
        Record("y_pos", "measurements/position", (2,), True, "m", "position measurement, NaN if none", "sensor"),
        Record(
            "y_rate", "measurements/tachometer", ("n_joints",), True, "rad/s", "rate measurement, NaN if none", "sensor"
        ),
        Record(
            "y_theta", "measurements/orientation", (1,), True, "rad", "orientation measurement, NaN if none", "sensor"
        ),
    )
}

#: Records without a trial axis (the reference is the same for every trial).
SHARED: tuple[str, ...] = tuple(n for n, r in REGISTRY.items() if not r.per_trial)


def trailing_shape(name: str, layout: StateLayout) -> tuple[int, ...]:
    """The trailing shape of record ``name`` in a run of state layout ``layout``."""
    return REGISTRY[name].trailing_shape(layout)


def expected(filter: bool, full_cov: bool, sensor_records: Iterable[str]) -> tuple[str, ...]:
    """The records a step returns in mode 'filter' (``filter``) or 'perfect', with the full covariance logged
    (``full_cov``) and the enabled sensors' records ``sensor_records``."""
    sensed = set(sensor_records)
    on = {"always": True, "filter": filter, "full_cov": filter and full_cov}
    return tuple(n for n, r in REGISTRY.items() if (n in sensed if r.when == "sensor" else on[r.when]))


def unit(name: str) -> str:
    """The unit of record ``name``."""
    return REGISTRY[name].unit


def label(name: str, text: str) -> str:
    """An axis label in the units of record ``name``: ``label("q", "angle")`` is 'angle [rad]' ('-': unit 1)."""
    u = unit(name)
    return f"{text} [{'-' if u == '1' else u}]"
