"""Readable names for figures, in one place: metrics, parameters, sensor cases, sweep axes and their units.

A figure never shows a code name (``tracking_error_final_m``, ``both_sensors``, ``sensor_group``): every
title, axis label and legend entry asks here. Units come from the metric table
(:data:`robustrack.loop.metrics.METRICS`), the parameters' units (:func:`robustrack.loop.metrics.param_unit`) or a
store variable's ``units`` attribute; :func:`tex_unit` writes them for matplotlib ("kg m^2" -> kg m$^2$).
"""

from __future__ import annotations

import re

from robustrack.loop.metrics import METRICS, PARAM_METRICS, param_unit

__all__ = [
    "AXES",
    "CASES",
    "METRIC_TEXT",
    "axis",
    "case",
    "metric",
    "metric_text",
    "metric_unit",
    "param",
    "tex_unit",
    "uncertain",
    "value",
    "with_unit",
]

#: A metric's name in words (its unit is METRICS'), short enough for an axis label.
METRIC_TEXT = {
    "tracking_error_max_m": "largest tracking error",
    "tracking_error_max_after_10s_m": "largest tracking error after 10 s",
    "tracking_error_final_m": "final tracking error",
    "torque_max_Nm": "largest joint torque",
    "elbow_min_rad": "smallest elbow angle",
    "elbow_max_rad": "largest elbow angle",
    "link1_turns": "turns of the first link",
    "position_estimate_error_max_m": "largest position estimation error",
    "position_estimate_error_final_m": "final position estimation error",
    "within_3sigma_fraction": "fraction of records inside $3\\sigma$",
    "nees_mean": "mean NEES",
    "orientation_error_max_after_10s_rad": "largest orientation error after 10 s",
}
#: The per-parameter metrics' words, before the parameter's symbol.
PARAM_METRIC_TEXT = {"param_error_final": "final estimation error of", "param_std_final": "final std of"}

#: Sensor cases (the paper's scenario files, a sweep's ``sensor_group`` values) in words.
CASES = {
    "perfect": "all states known",
    "both_sensors": "both sensors",
    "both": "both sensors",
    "position_only": "position sensor only",
    "joint_only": "joint encoders only",
    "pose_only": "position and orientation sensors",
    "three_link": "3-link arm",
    "paper_gain": "the paper's K",
    "gain": "synthesised K",
    "worst": "worst case",
    "nominal": "nominal plant",
}
#: An uncertainty section's names (robustrack.config.scenario.ArmSpec.uncertain_units) that are not a parameter's
#: symbol: a sensor's noise std, and a link's inertia.
UNCERTAIN_PATTERNS = ((re.compile(r"([a-z]+)_std_[a-z_]+"), r"\1 noise std"), (re.compile(r"I(\d+)_kgm2"), r"$I_{\1}$"))

#: The shipped sweeps' named axes: (words, unit or None).
AXES: dict[str, tuple[str, str | None]] = {
    "noise_scale": ("sensor noise, times the paper's", "1"),
    "offset_pct": ("prior offset of every parameter", "%"),
    "sensor_group": ("sensors", None),
}
#: A field name's unit suffix (the scenario's convention: ``std_m``, ``rate_hz``) -> the unit.
_SUFFIX_UNITS = {"m": "m", "rad": "rad", "s": "s", "hz": "Hz", "pct": "%", "nm": "N m", "deg": "deg", "kg": "kg"}
_SECTIONS = {"sensors": "sensor", "prior": "prior", "plant": "plant", "filter": "filter", "control": "control"}


def tex_unit(unit: str) -> str:
    """A UDUNITS-style unit as matplotlib text: '1' -> '-', 'kg m^2' -> 'kg m$^2$', 'm/s^2' -> 'm/s$^2$'."""
    if unit in ("1", ""):
        return "-"
    return re.sub(r"\^(-?\d+)", r"$^{\1}$", unit)


def with_unit(text: str, unit: str | None) -> str:
    """'text [unit]' ('text' when unit is None)."""
    return text if unit is None else f"{text} [{tex_unit(unit)}]"


def param(name: str) -> str:
    """A model parameter's symbol as TeX: 'a' -> '$a$', 'L1' -> '$L_1$', 'a2' -> '$a_2$'."""
    m = re.fullmatch(r"([A-Za-z]+)(\d+)", name)
    return f"${m[1]}_{{{m[2]}}}$" if m else f"${name}$"


def uncertain(name: str) -> str:
    """An uncertain parameter (an uncertainty section's name) in words: 'L1_m' -> '$L_1$', 'joint_std_rad' ->
    'joint noise std'; the unit is left out (it is the axis's or the table's)."""
    for pattern, text in UNCERTAIN_PATTERNS:
        if pattern.fullmatch(name):
            return pattern.sub(text, name)
    stem, _, suffix = name.rpartition("_")
    return param(stem) if stem and suffix.lower() in _SUFFIX_UNITS else param(name) if "_" not in name else case(name)


def _param_metric(name: str) -> tuple[str, str] | None:
    for base, words in PARAM_METRIC_TEXT.items():
        if name.startswith(base + "_") and base in PARAM_METRICS:
            p = name[len(base) + 1 :]
            return f"{words} {param(p)}", param_unit(p)
    return None


def metric_text(name: str) -> str:
    """A metric's name in words, without its unit (unknown names: underscores become spaces)."""
    if name in METRIC_TEXT:
        return METRIC_TEXT[name]
    pm = _param_metric(name)
    return pm[0] if pm else name.replace("_", " ")


def metric_unit(name: str) -> str | None:
    """A metric's unit (None if unknown)."""
    if name in METRICS:
        return METRICS[name][0]
    pm = _param_metric(name)
    return pm[1] if pm else None


def metric(name: str, units: str | None = None) -> str:
    """An axis label for a metric: 'final tracking error [m]'. ``units`` (a store's attribute) wins."""
    return with_unit(metric_text(name), units if units is not None else metric_unit(name))


def case(name: str) -> str:
    """A sensor case or run name in words: 'both_sensors' -> 'both sensors'; other names with spaces."""
    return CASES.get(name, name.replace("_", " "))


def value(v: object) -> str:
    """An axis value for a legend: a case in words, a number plainly ('0.25', 'True')."""
    return case(v) if isinstance(v, str) else f"{v:g}" if isinstance(v, float) else str(v)


def axis(name: str, path: str | None = None) -> str:
    """A sweep axis as an axis label: a known name, or a scenario path read by its parts.

    'sensors.position.rate_hz' -> 'position sensor rate [Hz]'; 'prior.L1.offset_pct' ->
    'prior L_1 offset [%]'; an unknown name's unit suffix ('_m', '_hz', ...) becomes its unit.
    """
    if name in AXES:
        words, unit = AXES[name]
        return with_unit(words, unit)
    parts = (path or name).split(".")
    field = parts[-1]
    stem, _, suffix = field.rpartition("_")
    unit = _SUFFIX_UNITS.get(suffix.lower()) if stem else None
    words = (stem if unit else field).replace("_", " ")
    if parts[0] == "sensors" and words == "std":
        words = "noise std"  # sensors.position.std_m: the sensor's noise
    if len(parts) >= 3 and parts[0] in _SECTIONS:
        owner = param(parts[1]) if parts[0] == "prior" else parts[1].replace("_", " ")
        words = f"{owner} {_SECTIONS[parts[0]]} {words}" if parts[0] == "sensors" else f"{owner} {words}"
        if parts[0] == "prior":
            words = f"prior {words}"
    elif len(parts) == 2:
        words = f"{parts[0].replace('_', ' ')} {words}"
    return with_unit(words, unit)


def count(n: int, noun: str) -> str:
    """``n`` with ``noun`` in the singular for one: "1 seed", "4 seeds"."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"
