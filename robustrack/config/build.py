"""The model's values built from a validated scenario: its arm model, its state layout and its sensors.

The one place where the model layer (robustrack.model), which knows no scenario, meets the scenario: each
function reads the scenario's resolved description (:meth:`robustrack.config.scenario.Scenario.spec`) and
returns a value of the model. The loop's system (:func:`robustrack.sim.system.loop_params`)
is built from these.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from robustrack.model import arm
from robustrack.model.layout import StateLayout
from robustrack.model.sensors import BUILDERS, Sensor

if TYPE_CHECKING:
    from robustrack.config.scenario import Scenario

__all__ = ["arm_model", "layout", "sensor_every", "sensors"]


def arm_model(sc: Scenario) -> arm.ArmModel:
    """The scenario's arm model: the paper's closed forms, or its ``arm`` section's chain (3 links: the pose)."""
    spec = sc.spec()
    return arm.from_form(spec.form, spec.n)


def layout(sc: Scenario) -> StateLayout:
    """The scenario's state layout: its arm's joints and parameter names, and the filter's estimated parameters."""
    return StateLayout.for_model(arm_model(sc), sc.estimated_params())


def sensor_every(sc: Scenario, rate_hz: float) -> int:
    """Steps between two measurements of a sensor at ``rate_hz`` [Hz] (the validation checks it divides 1/dt)."""
    return max(1, round(1.0 / (sc.simulation.dt_s * rate_hz)))


def sensors(sc: Scenario, state_layout: StateLayout | None = None) -> tuple[Sensor, ...]:
    """The scenario's enabled sensors in update order (none in mode 'perfect'), on ``state_layout`` (default: the
    scenario's)."""
    if sc.mode != "filter":
        return ()
    lay = layout(sc) if state_layout is None else state_layout
    out = []
    for name, make in BUILDERS.items():
        section = getattr(sc.sensors, name)
        if section.enabled:
            std = next(v for k, v in section.model_dump().items() if k.startswith("std_"))  # its one noise std
            out.append(make(float(std), sensor_every(sc, section.rate_hz), lay))
    return tuple(out)
