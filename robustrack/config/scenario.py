"""Scenario models (pydantic v2), YAML loading and validation messages.

``Scenario()`` is the paper's case with both sensors
(docs/equations.md#scenario-values); a YAML file overrides only what differs.
Every field carries its unit in its name or description. A bad scenario
raises :class:`ScenarioError`, whose message names the file, the field path
and the reason.

The config layer sits above the model (docs/architecture.md): the validation
uses the model's maths (``robustrack.model.reference``, ``control_law``, the
uncertainty box's mass matrix) to run the physical checks (path inside the
reachable annulus, RK4 step small enough for the closed loop, a box of
physical arms) at validation time, so that the formulas live in one place.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import types
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    model_validator,
)

from robustrack.model import control_law as control
from robustrack.model import reference

__all__ = [
    "GAIN_FILE_FORMAT",
    "Controller",
    "FilterTuning",
    "ParamPrior",
    "Plant",
    "Prior",
    "Reference",
    "Scenario",
    "ScenarioError",
    "Sensors",
    "Simulation",
    "UncertainParam",
    "Uncertainty",
    "bare_type",
    "chunk_steps_for",
    "closest",
    "did_you_mean",
    "file_kind",
    "jax_chunk_steps",
    "known_fields",
    "load_gain_file",
    "load_scenario",
    "validate_scenario",
    "wrong_kind",
]

#: Version of the gain-file format written by ``robustrack synth-gain``.
GAIN_FILE_FORMAT = 1

#: RK4's stability limit on the negative real axis is |lambda dt| < 2.785; with
#: the torque held over a step (sampled-data control) the loop needs a margin.
RK4_POLE_DT_MAX = 1.0


def _not_bool(value: Any) -> Any:
    # pydantic's lax mode reads true/false as 1/0; in a number field that is a mistake, not a number.
    if isinstance(value, bool):
        raise ValueError(f"expected a number, got the boolean {str(value).lower()}")
    return value


#: The bounds come before the bool check in each Annotated: so they sit on the number's own schema, and the JSON
#: Schema says minimum / exclusiveMinimum / maximum (after a validator pydantic writes non-standard gt / le keys).
#: Every float field is finite (ConfigDict(allow_inf_nan=False)) and bounded: no square overflows, and values
#: far outside any physical arm are refused instead of simulated. BIG bounds the fields with no tighter limit.
BIG = 1e6
Num = Annotated[float, Field(ge=-BIG, le=BIG), BeforeValidator(_not_bool)]
Pos = Annotated[float, Field(gt=0.0, le=BIG), BeforeValidator(_not_bool)]
NonNeg = Annotated[float, Field(ge=0.0, le=BIG), BeforeValidator(_not_bool)]
Length = Annotated[float, Field(gt=0.0, le=1e3), BeforeValidator(_not_bool)]
Angle = Annotated[float, Field(ge=-1e3, le=1e3), BeforeValidator(_not_bool)]
AngleRate = Annotated[float, Field(ge=-1e3, le=1e3), BeforeValidator(_not_bool)]
Std = Annotated[float, Field(gt=0.0, le=1e3), BeforeValidator(_not_bool)]
Vec2 = tuple[Angle, Angle]
RateVec2 = tuple[AngleRate, AngleRate]
StdVec2 = tuple[Std, Std]
#: Largest number of steps of one run, and of trials of one batch (memory is checked separately).
MAX_STEPS = 10**9
MAX_TRIALS = 10**7
#: Steps per chunk of records (robustrack.sim.simulate) and the process's own memory, for the memory estimate.
CHUNK_STEPS = 250
#: Trial-steps of one numpy chunk at most: chunks of CHUNK_STEPS up to 1000 trials, shorter beyond (down to
#: MIN_CHUNK_STEPS), so that a chunk's records (about 35 numbers a trial-step, held about three times) stay near
#: 200 MB up to 25,000 trials and grow by 10 steps' worth a trial beyond.
CHUNK_TRIAL_STEPS = CHUNK_STEPS * 1000
#: Each chunk costs numpy work in proportion to the trials whatever its length (a generator call per trial and
#: sensor, the carries to the workers and back): chunks no shorter than this.
MIN_CHUNK_STEPS = 10
#: The JAX process's own memory (XLA's runtime beside the interpreter, and a compilation's peak), measured: 665 MB
#: for one trial compiled afresh, 430 MB with the program from the cache.
JAX_BASE_MEMORY = 750 << 20
#: Copies of a logged record JAX's run holds (the device's buffer, the host's, the chunk, the log's pending
#: rows and its HDF5 chunk cache): 67 KB a trial at 10,000 trials with a log every 10 steps (the scaling table).
JAX_LOG_COPIES = 8
BASE_MEMORY = 150 << 20
JAX_MEMORY_FACTOR = 1.4
WORKER_MEMORY = 80 << 20
PATH_CHECK_POINTS = 2_000_001
#: Seeds are stored as int64 HDF5 attributes; SeedSequence takes any non-negative int.
SEED_LIMIT = 2**63
PARAM_NAMES = ("a", "b", "d", "L1", "L2")
STATE_NAMES = ("q1", "q2", "w1", "w2", *PARAM_NAMES)
#: A sensor's noise-std field -> its unit; an ``uncertainty`` section names it ``<sensor>_<field>``
#: (``joint_std_rad``, ``position_std_m``): ArmSpec.uncertain_units.
NOISE_UNITS = {"std_rad": "rad", "std_m": "m", "std_rad_s": "rad/s"}


def available_memory_bytes() -> int | None:
    """Memory this process may still use [bytes]: the machine's MemAvailable, or less under a cgroup limit.

    None where the system does not say.
    """
    have = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    have = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    if have is None:
        try:
            have = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            return None
    limit = _cgroup_room()
    return have if limit is None else min(have, limit)


def _cgroup_room() -> int | None:
    """Limit minus usage of this process's memory cgroup (v2, then v1) [bytes], or None without a limit."""
    for limit_file, usage_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    ):
        try:
            with open(limit_file) as f:
                raw = f.read().strip()
            if raw == "max":
                return None
            with open(usage_file) as f:
                usage = int(f.read().strip())
            limit = int(raw)
        except (OSError, ValueError):
            continue
        if limit >= 1 << 60:  # cgroup v1's "no limit"
            return None
        return max(0, limit - usage)
    return None


class ScenarioError(Exception):
    """An invalid scenario: ``source`` (file or '<scenario>') and ``problems`` [(field, reason)]."""

    def __init__(self, source: str, problems: list[tuple[str, str]]):
        self.source = source
        self.problems = problems
        lines = [f"{source}: {field}: {reason}" if field else f"{source}: {reason}" for field, reason in problems]
        super().__init__("\n".join(lines))


def closest(name: str, known: Iterable[str]) -> str | None:
    """The known name closest to ``name`` (difflib, also ignoring case), or None where none is close."""
    known = [str(k) for k in known]
    close = difflib.get_close_matches(str(name), known, n=1, cutoff=0.6)
    if not close:  # a different case only ('l1_m' for 'L1_m') is close too
        folded = {k.lower(): k for k in known}
        close = [folded[m] for m in difflib.get_close_matches(str(name).lower(), list(folded), n=1, cutoff=0.6)]
    return close[0] if close else None


def did_you_mean(name: str, known: Iterable[str]) -> str:
    """The hint that follows an unknown name in every robustrack message: the closest known name, if one is
    close (difflib), then every known name, e.g. "; did you mean 'enabled'? (known: enabled, rate_hz, std_m)"."""
    known = [str(k) for k in known]
    close = closest(name, known)
    hint = f"; did you mean '{close}'?" if close else ""
    return f"{hint} (known: {', '.join(known)})" if known else hint


def bare_type(annotation: Any) -> Any:
    """``Annotated[X, ...]`` and ``X | None`` reduced to ``X``."""
    while True:
        if get_origin(annotation) is Annotated:
            annotation = get_args(annotation)[0]
            continue
        if get_origin(annotation) in (Union, types.UnionType):
            args = [a for a in get_args(annotation) if a is not type(None)]
            if len(args) == 1:
                annotation = args[0]
                continue
        return annotation


def known_fields(root: type[BaseModel], loc: Sequence[str | int]) -> list[str] | None:
    """The field names of the section at ``loc`` (e.g. ``("sensors", "position")``, list indices and mapping
    keys included) under the model ``root``; None where ``loc`` names no section."""
    node: Any = root
    for part in loc:
        if str(part).startswith("function-"):  # a validator's step in pydantic's location, not a field
            continue
        node = bare_type(node)
        if isinstance(node, type) and issubclass(node, BaseModel):
            if part not in node.model_fields:
                return None
            node = node.model_fields[part].annotation
        elif get_origin(node) in (dict, tuple, list) and get_args(node):
            node = get_args(node)[-1 if get_origin(node) is dict else 0]
        else:
            return None
    node = bare_type(node)
    return list(node.model_fields) if isinstance(node, type) and issubclass(node, BaseModel) else None


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)


class Plant(_Model):
    """The true arm (Table 2) and its initial state (Table 3)."""

    L1_m: Length = Field(0.5, description="length of link 1 [m]")
    L2_m: Length = Field(0.5, description="length of link 2 [m]")
    r1_m: Length = Field(0.2, description="joint 1 to centre of mass of link 1 [m]")
    r2_m: Length = Field(0.25, description="joint 2 to centre of mass of link 2 [m]")
    m1_kg: Pos = Field(1.5, description="mass of link 1 [kg]")
    m2_kg: Pos = Field(1.0, description="mass of link 2 [kg]")
    I1_kgm2: Pos = Field(0.15, description="inertia of link 1 about its centre of mass [kg m^2]")
    I2_kgm2: Pos = Field(0.1, description="inertia of link 2 about its centre of mass [kg m^2]")
    q0_rad: Vec2 = Field((0.0, math.pi / 2), description="initial joint angles [rad]")
    w0_rad_s: RateVec2 = Field((0.0, 0.0), description="initial joint rates [rad/s]")

    def abd(self) -> tuple[float, float, float]:
        """True (a, b, d) [kg m^2] from eq. (18)."""
        a = self.I1_kgm2 + self.I2_kgm2 + self.m1_kg * self.r1_m**2 + self.m2_kg * (self.L1_m**2 + self.r2_m**2)
        b = self.m2_kg * self.L1_m * self.r2_m
        d = self.I2_kgm2 + self.m2_kg * self.r2_m**2
        return a, b, d

    def params(self) -> tuple[float, float, float, float, float]:
        """True ``(a, b, d, L1, L2)``: kg m^2, kg m^2, kg m^2, m, m."""
        return (*self.abd(), self.L1_m, self.L2_m)


class ParamPrior(_Model):
    """Initial estimate of one parameter: an absolute value or an offset from the truth in percent."""

    estimate: Num | None = Field(None, description="initial estimate, in the parameter's unit (kg m^2 or m)")
    offset_pct: Annotated[float, Field(gt=-100.0, le=1e4), BeforeValidator(_not_bool)] | None = Field(
        None, description="initial estimate as an offset from the true value [%], e.g. +10 or -10"
    )
    std: Pos = Field(
        description="initial standard deviation, in the parameter's unit; also the half-width "
        "of the uniform range sampled by synth-gain"
    )

    @model_validator(mode="after")
    def _one_of(self) -> ParamPrior:
        if (self.estimate is None) == (self.offset_pct is None):
            raise ValueError("give exactly one of 'estimate' (absolute) or 'offset_pct' (percent from the truth)")
        return self

    def mean(self, truth: float) -> float:
        """The initial estimate, resolved against the true value."""
        if self.offset_pct is None:  # _one_of guarantees that then estimate is set
            return float(self.estimate)  # type: ignore[arg-type]
        return truth * (1.0 + self.offset_pct / 100.0)


class Prior(_Model):
    """The filter's initial estimate and standard deviations (Table 5 as read in docs/equations.md#scenario-values)."""

    q_rad: Vec2 = Field((0.001, math.pi / 2 + 0.003), description="initial estimate of q [rad]")
    q_std_rad: StdVec2 = Field((0.01, 0.01), description="initial std of q [rad]")
    w_rad_s: RateVec2 = Field((0.02, 0.03), description="initial estimate of w [rad/s]")
    w_std_rad_s: StdVec2 = Field((0.01, 0.01), description="initial std of w [rad/s]")
    a: ParamPrior = Field(ParamPrior(estimate=0.6845, std=0.06), description="prior of a [kg m^2]")
    b: ParamPrior = Field(ParamPrior(estimate=0.1375, std=0.01), description="prior of b [kg m^2]")
    d: ParamPrior = Field(ParamPrior(estimate=0.1463, std=0.01), description="prior of d [kg m^2]")
    L1: ParamPrior = Field(ParamPrior(estimate=0.45, std=0.05), description="prior of L1 [m]")
    L2: ParamPrior = Field(ParamPrior(estimate=0.55, std=0.05), description="prior of L2 [m]")

    def param_priors(self) -> tuple[ParamPrior, ...]:
        """Priors of ``(a, b, d, L1, L2)`` in state order."""
        return (self.a, self.b, self.d, self.L1, self.L2)


class JointSensor(_Model):
    """Joint encoders: ``[q1, q2] + v``."""

    enabled: bool = Field(True, description="whether the joint sensors are used")
    std_rad: Std = Field(0.01, description="noise std of each joint angle [rad] (Table 6)")
    rate_hz: Pos = Field(100.0, description="sampling rate [Hz]; must divide the step rate 1/dt")


class PositionSensor(_Model):
    """External end-effector position sensor: ``g(q; L1, L2) + nu``."""

    enabled: bool = Field(True, description="whether the position sensor is used")
    std_m: Std = Field(0.05, description="noise std per axis [m] (Table 6)")
    rate_hz: Pos = Field(100.0, description="sampling rate [Hz]; must divide the step rate 1/dt")


class TachometerSensor(_Model):
    """Joint-rate tachometers: ``[w1, w2] + v`` (not in the paper; off by default)."""

    enabled: bool = Field(False, description="whether the joint-rate sensors are used")
    std_rad_s: Std = Field(0.01, description="noise std of each joint rate [rad/s]")
    rate_hz: Pos = Field(100.0, description="sampling rate [Hz]; must divide the step rate 1/dt")


class OrientationSensor(_Model):
    """End-effector orientation ``theta = q1 + q2 + q3 + v`` of a 3-link arm (not in the paper; off by default)."""

    enabled: bool = Field(False, description="whether the orientation sensor is used (a 3-link arm only)")
    std_rad: Std = Field(0.01, description="noise std of theta [rad]")
    rate_hz: Pos = Field(100.0, description="sampling rate [Hz]; must divide the step rate 1/dt")


class Sensors(_Model):
    """The sensor set. Joint and position enabled is the paper's first study."""

    joint: JointSensor = JointSensor()
    position: PositionSensor = PositionSensor()
    tachometer: TachometerSensor = TachometerSensor()
    orientation: OrientationSensor = OrientationSensor()


class Reference(_Model):
    """Reference path ``r = r0 + r_amp sin(phi)``, ``phi = phi0 + (omega0 + omega_dot cos(nu t)) t``."""

    r0_m: Length = Field(0.5, description="mean radius [m]")
    r_amp_m: Annotated[float, Field(ge=0.0, le=1e3), BeforeValidator(_not_bool)] = Field(
        0.3, description="radius amplitude [m]"
    )
    omega0_rad_s: AngleRate = Field(0.1, description="base angular rate [rad/s]")
    omega_dot_rad_s: AngleRate = Field(0.01, description="angular-rate amplitude [rad/s]")
    phi0_rad: Angle = Field(0.7854, description="initial polar angle [rad]")
    nu_rad_s: AngleRate = Field(0.01, description="frequency of the angular-rate modulation [rad/s]")
    theta0_rad: Angle = Field(
        0.0, description="pose task (a 3-link arm) only: mean end-effector orientation theta [rad]"
    )
    theta_amp_rad: Annotated[float, Field(ge=0.0, le=10.0), BeforeValidator(_not_bool)] = Field(
        0.0, description="pose task only: orientation amplitude, theta = theta0 + theta_amp sin(theta_nu t) [rad]"
    )
    theta_nu_rad_s: AngleRate = Field(0.0, description="pose task only: orientation frequency theta_nu [rad/s]")
    kind: Literal["paper", "fourier"] = Field(
        "paper",
        description="'paper': the path above; 'fourier': plus harmonics sum_k c_k (1 - cos(k w t)) of the radius, "
        "the polar angle and (pose task) the orientation until excite_s, then the paper's (robustrack excite, "
        "docs/identify.md)",
    )
    harmonics_rate_rad_s: Annotated[float, Field(ge=0.0, le=1e3), BeforeValidator(_not_bool)] = Field(
        0.0, description="kind 'fourier': base rate w of the harmonics [rad/s]"
    )
    r_harmonics_m: tuple[Angle, ...] = Field((), max_length=8, description="kind 'fourier': radius coefficients [m]")
    phi_harmonics_rad: tuple[Angle, ...] = Field(
        (), max_length=8, description="kind 'fourier': polar-angle coefficients [rad]"
    )
    theta_harmonics_rad: tuple[Angle, ...] = Field(
        (), max_length=8, description="kind 'fourier', pose task only: orientation coefficients [rad]"
    )
    excite_s: NonNeg = Field(
        0.0, description="kind 'fourier': end of the excitation [s]; the harmonics taper to 0 over one base period"
    )

    @model_validator(mode="after")
    def _harmonics(self) -> Reference:
        given = any((self.r_harmonics_m, self.phi_harmonics_rad, self.theta_harmonics_rad))
        if self.kind == "paper" and (given or self.harmonics_rate_rad_s or self.excite_s):
            raise ValueError("harmonics_rate_rad_s, *_harmonics and excite_s: give them with kind 'fourier'")
        if self.kind == "fourier" and not (given and self.harmonics_rate_rad_s > 0 and self.excite_s > 0):
            raise ValueError(
                "kind 'fourier': give harmonics_rate_rad_s > 0, excite_s > 0 and at least one coefficient "
                "(r_harmonics_m, phi_harmonics_rad or theta_harmonics_rad)"
            )
        return self

    def path(self) -> reference.PathParams:
        """As the plain dataclass the maths takes."""
        return reference.PathParams(
            r0=self.r0_m,
            r_amp=self.r_amp_m,
            omega0=self.omega0_rad_s,
            omega_dot=self.omega_dot_rad_s,
            phi0=self.phi0_rad,
            nu=self.nu_rad_s,
            theta0=self.theta0_rad,
            theta_amp=self.theta_amp_rad,
            theta_nu=self.theta_nu_rad_s,
            harmonics_rate=self.harmonics_rate_rad_s,
            r_harmonics=tuple(self.r_harmonics_m),
            phi_harmonics=tuple(self.phi_harmonics_rad),
            theta_harmonics=tuple(self.theta_harmonics_rad),
            excite_s=self.excite_s,
        )


#: ``controller.kind``'s default, not written by :meth:`Scenario.to_yaml` (so files and fingerprints stay as before).
DEFAULT_CONTROLLER = "feedback_linearising"

#: Fields added since files and fingerprints were first written -> their defaults (dropped by
#: :meth:`Scenario.stable_dump` where they hold them).
ADDED_FIELDS: dict[tuple[str, str], Any] = {
    ("controller", "kind"): DEFAULT_CONTROLLER,
    ("reference", "kind"): "paper",
    ("reference", "harmonics_rate_rad_s"): 0.0,
    ("reference", "r_harmonics_m"): [],
    ("reference", "phi_harmonics_rad"): [],
    ("reference", "theta_harmonics_rad"): [],
    ("reference", "excite_s"): 0.0,
}


class Controller(_Model):
    """Feedback-linearising controller ``u = M^ J^^-1 (z_ref'' - J^' w^ - K x_e) + f^``."""

    K: tuple[tuple[Num, ...], ...] = Field(
        control.PAPER_K,
        description="gain (K2 K1 K0), n_task x 3 n_task: 2x6 for the paper's (x, y), 3x9 for a 3-link arm's "
        "pose; K2 in 1/s, K1 in 1/s^2, K0 in 1/s^3 [1/s .. 1/s^3]; default the paper's (for 3 links its K2, K1, K0 "
        "per output)",
    )
    gain_file: Path | None = Field(
        None,
        description="YAML gain file written by 'robustrack synth-gain' (relative to the scenario file); "
        "when set, K is read from it",
    )
    sin_elbow_min: Annotated[float, Field(gt=0.0, lt=1.0), BeforeValidator(_not_bool)] = Field(
        0.05, description="|sin q2| below which the Jacobian counts as singular and the trial fails [-]"
    )
    kind: Literal["feedback_linearising"] = Field(
        DEFAULT_CONTROLLER,
        description="the control law (robustrack.control.controller.KINDS): feedback_linearising, the paper's",
    )

    @model_validator(mode="before")
    @classmethod
    def _read_gain_file(cls, data: Any, info: ValidationInfo) -> Any:
        if not isinstance(data, dict) or data.get("gain_file") is None:
            return data
        base = Path((info.context or {}).get("base_dir", "."))
        if not isinstance(data["gain_file"], (str, Path)) or not str(data["gain_file"]).strip():
            raise ValueError(f"gain_file must be the path of a gain file, got {_short(data['gain_file'])}")
        path = Path(data["gain_file"])
        if not path.is_absolute():
            path = (base / path).resolve()
        K_file = load_gain_file(path)["K"]
        if "K" in data and not np.allclose(_matrix(data["K"], "K"), np.asarray(K_file), rtol=0, atol=1e-12):
            raise ValueError(f"K is given and differs from the K in gain_file {path}: give only one")
        return {**data, "gain_file": path, "K": K_file}


def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters: a message never echoes a whole hostile input."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 5] + " ...)"


def _matrix(value: Any, name: str) -> np.ndarray:
    """``value`` as an (m, 3m) float matrix, m = 2 or 3 (a gain [K2 K1 K0]), or ValueError naming ``name``."""
    try:
        K = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        K = None
    if K is None or K.shape not in ((2, 6), (3, 9)) or not np.all(np.isfinite(K)):
        raise ValueError(
            f"{name} must be a 2x6 matrix (3x9 for a 3-link arm's pose) of finite numbers, got {_short(value)}"
        )
    return K


def load_gain_file(path: Path) -> dict[str, Any]:
    """Read and check a gain file; raise ``ValueError`` naming what is wrong."""
    if path.is_dir():
        raise ValueError(f"gain file {path} is a directory")
    if path.exists() and not path.is_file():
        raise ValueError(f"gain file {path} is not a regular file")
    if not path.is_file():
        raise ValueError(f"gain file {path} does not exist")
    try:
        data = parse_yaml(read_text(path), str(path))
    except ScenarioError as exc:
        raise ValueError(f"gain file {exc}") from None
    if not isinstance(data, dict) or data.get("robustrack_gain") != GAIN_FILE_FORMAT:
        raise ValueError(
            f"gain file {path} is not a robustrack gain file (format {GAIN_FILE_FORMAT}: "
            "expected a mapping with 'robustrack_gain: 1' and 'K', as written by 'robustrack synth-gain')"
        )
    try:
        K = _matrix(data.get("K"), "'K'")
    except ValueError as exc:
        raise ValueError(f"gain file {path}: {exc}") from None
    return {**data, "K": [list(map(float, row)) for row in K]}


class ParamNoise(_Model):
    """Random-walk variance per step of each parameter (``G Q G^T``)."""

    a: NonNeg = Field(1e-12, description="variance per step of a [(kg m^2)^2]")
    b: NonNeg = Field(1e-12, description="variance per step of b [(kg m^2)^2]")
    d: NonNeg = Field(1e-12, description="variance per step of d [(kg m^2)^2]")
    L1: NonNeg = Field(1e-12, description="variance per step of L1 [m^2]")
    L2: NonNeg = Field(1e-12, description="variance per step of L2 [m^2]")

    def values(self) -> tuple[float, ...]:
        return (self.a, self.b, self.d, self.L1, self.L2)


class FilterTuning(_Model):
    """Augmented UKF tuning; defaults are justified in docs/filter.md."""

    kind: Literal["ukf", "srukf", "ekf"] = Field(
        "ukf",
        description="estimator: 'ukf', the covariance form (the paper's), or 'srukf', the square-root form "
        "(van der Merwe & Wan 2001), which propagates a Cholesky factor of the covariance by QR and rank-one "
        "updates and stays positive definite where rounding makes the covariance form's P indefinite "
        "(very precise sensors, wide priors); the same numbers otherwise, at a higher cost per step; or 'ekf', "
        "the extended Kalman filter (Jacobians by central differences; alpha, beta, kappa unused) "
        "(docs/filter.md)",
    )
    alpha: Annotated[float, Field(ge=1e-4, le=1.0), BeforeValidator(_not_bool)] = Field(
        1.0, description="sigma-point spread alpha [-] (1 with kappa = 0: every weight non-negative, any n)"
    )
    beta: Annotated[float, Field(ge=0.0, le=100.0), BeforeValidator(_not_bool)] = Field(
        2.0, description="prior-distribution weight beta [-] (2 is optimal for Gaussians)"
    )
    kappa: Annotated[float, Field(gt=-1e3, le=1e3), BeforeValidator(_not_bool)] = Field(
        0.0,
        description="secondary scaling kappa [-] (the paper: 0); n + kappa > 0 for the n estimated states "
        "(the paper: 9; a 3-link arm: 14)",
    )
    rate_noise_std_rad_s: Annotated[float, Field(ge=0.0, le=1e3), BeforeValidator(_not_bool)] = Field(
        0.0, description="process-noise std per step on each joint rate [rad/s]"
    )
    param_noise_var: ParamNoise = Field(ParamNoise(), description="parameter random-walk variances per step")
    estimated_params: tuple[Literal["a", "b", "d", "L1", "L2"], ...] = Field(
        PARAM_NAMES,
        description="model parameters the filter estimates, in state order after q and w (the paper: all five); "
        "the others are held at their prior estimate",
    )
    update_sigma_points: Literal["redraw", "propagated"] = Field(
        "redraw",
        description="sigma points of the position update: 'redraw' from the predicted mean and covariance "
        "(exact on linear models whatever Q; one more Cholesky per step; as filterpy) or 'propagated' from the "
        "time update (the paper's Table 1; ignores Q in the measurement prediction)",
    )
    divergence_sigma: Annotated[float, Field(gt=0.0, le=1e9), BeforeValidator(_not_bool)] = Field(
        100.0,
        description="a trial fails when any state error exceeds this many prior stds, or is not finite [-]",
    )


Pct = Annotated[float, Field(gt=0.0, lt=100.0), BeforeValidator(_not_bool)]


class UncertainParam(_Model):
    """The range of one uncertain true parameter and the distribution that samples it."""

    pct: Pct | None = Field(None, description="range: the nominal value +- this many percent [%], 0 < pct < 100")
    range: tuple[Pos, Pos] | None = Field(None, description="range: (low, high) in the parameter's unit, 0 < low")
    distribution: Literal["uniform", "truncnormal"] = Field(
        "uniform",
        description="'uniform' on the range, or 'truncnormal': normal about the range's midpoint with std 'std', "
        "truncated to the range",
    )
    std: Pos | None = Field(None, description="truncnormal's std, in the parameter's unit [default: range width / 4]")

    @model_validator(mode="after")
    def _one_range(self) -> UncertainParam:
        if (self.pct is None) == (self.range is None):
            raise ValueError("give exactly one of 'pct' (nominal +- percent) or 'range' ([low, high])")
        if self.range is not None and not self.range[0] < self.range[1]:
            raise ValueError(f"range: low must be below high, got {list(self.range)}")
        if self.std is not None and self.distribution != "truncnormal":
            raise ValueError("'std' is truncnormal's; a uniform distribution has none")
        return self

    def bounds(self, nominal: float) -> tuple[float, float]:
        """[low, high] of the range, resolved against the nominal value."""
        if self.range is not None:
            return float(self.range[0]), float(self.range[1])
        f = self.pct / 100.0  # type: ignore[operator]
        return nominal * (1.0 - f), nominal * (1.0 + f)


class Uncertainty(_Model):
    """Which true parameters vary, over which ranges (the box searched by worst-case and sensitivity).

    The nominal values are the plant's (and the sensors' noise stds); the filter's prior is unchanged by it:
    an ``offset_pct`` prior is resolved against the nominal plant, not against a trial's drawn truth
    (docs/robustness.md).
    """

    parameters: dict[str, UncertainParam] = Field(
        description="uncertain parameter -> its range: the grouped parameters (the paper's a, b, d; an arm's base "
        "parameters a1, b2, a2, ...) or the links' physical m1_kg, r1_m, I1_kgm2, m2_kg, ..., the lengths L1_m, ..., "
        "and the sensors' noise stds joint_std_rad, position_std_m, tachometer_std_rad_s, orientation_std_rad "
        "(3 links) (docs/robustness.md)"
    )
    at: dict[str, Num] | None = Field(
        None,
        description="with simulation.truth 'fixed': the true value of every uncertain parameter (a point of the "
        "box, e.g. the worst case written by 'robustrack worst-case')",
    )


class Link(_Model):
    """One link of an ``arm``: joint k to joint k + 1 (robustrack.model.chain, docs/arm_model.md)."""

    mass_kg: Pos = Field(description="mass [kg]")
    length_m: Length = Field(description="length [m]")
    com_m: Length = Field(description="joint k to the link's centre of mass, on the link's line [m]")
    inertia_kgm2: Pos = Field(description="inertia about the centre of mass [kg m^2]")


class ArmPrior(_Model):
    """The filter's initial estimate and stds of an ``arm``'s joint states and of every model parameter."""

    q_rad: tuple[Angle, ...] = Field(description="initial estimate of q, one per joint [rad]")
    q_std_rad: tuple[Std, ...] = Field(description="initial std of q [rad]")
    w_rad_s: tuple[AngleRate, ...] | None = Field(None, description="initial estimate of w [rad/s] [default: 0]")
    w_std_rad_s: tuple[Std, ...] = Field(description="initial std of w [rad/s]")
    params: dict[str, ParamPrior] = Field(
        description="prior of every model parameter by name: the base parameters a1, b2, a2, ... [kg m^2] and "
        "the lengths L1 .. Ln [m] (docs/arm_model.md)"
    )


def _planar_chain(links: Sequence[Link]) -> Any:
    """``links`` as a :class:`robustrack.model.chain.PlanarChain` (imported here: config imports no chain maths)."""
    from robustrack.model.chain import PlanarChain

    L = links
    return PlanarChain(
        [k.mass_kg for k in L], [k.length_m for k in L], [k.com_m for k in L], [k.inertia_kgm2 for k in L]
    )


class Arm(_Model):
    """A planar arm of n links (robustrack.model.chain) in place of the paper's 2-link ``plant`` and ``prior``.

    3 links track the pose (x, y, theta) of the end effector (a square Jacobian); 2 links the position,
    through the generic chain (equal to the paper's closed forms to 1e-13). docs/three_link.md.
    """

    links: tuple[Link, ...] = Field(min_length=2, max_length=3, description="the links from the base outwards")
    q0_rad: tuple[Angle, ...] = Field(description="true initial joint angles [rad]")
    w0_rad_s: tuple[AngleRate, ...] | None = Field(None, description="true initial joint rates [rad/s] [default: 0]")
    prior: ArmPrior
    param_noise_var: dict[str, NonNeg] = Field(
        {}, description="random-walk variance per step of a model parameter, by name [default: 1e-12 each]"
    )
    estimated_params: tuple[str, ...] | None = Field(
        None, description="model parameters the filter estimates, in state order [default: all]"
    )

    @property
    def n(self) -> int:
        return len(self.links)

    def names(self) -> tuple[str, ...]:
        """The model's parameter names: base parameters, then lengths."""
        from robustrack.model.chain import parameter_names

        return parameter_names(self.n)

    def chain(self) -> Any:
        """The true arm as a :class:`robustrack.model.chain.PlanarChain`."""
        return _planar_chain(self.links)

    def spec(self, sc: Scenario) -> ArmSpec:
        """This section's arm as robustrack reads it (:class:`ArmSpec`)."""
        return ArmSpec.from_arm(self)

    def problems(self, sc: Scenario) -> list[str]:
        """The scenario's sections this one replaces, where they do not hold their defaults."""
        # Compared with the defaults, not by the fields set: a resolved scenario (to_yaml, overrides) sets them all.
        out = [
            f"{section}: the arm section replaces plant and prior; give these numbers in arm"
            for section, default in (("plant", Plant()), ("prior", Prior()))
            if getattr(sc, section) != default
        ]
        f = sc.filter
        if f.param_noise_var != ParamNoise() or tuple(f.estimated_params) != PARAM_NAMES:
            out.append(
                "filter: with an arm section give param_noise_var and estimated_params in arm (its parameter names)"
            )
        return out

    def shown(self, data: dict[str, Any]) -> dict[str, Any]:
        """A scenario's mapping ``data`` without the sections this one replaces (they hold their defaults)."""
        out = {k: v for k, v in data.items() if k not in ("plant", "prior")}
        replaced = ("param_noise_var", "estimated_params")
        return out | {"filter": {k: v for k, v in data["filter"].items() if k not in replaced}}

    def walk(self, variances: dict[str, float]) -> dict[str, Any]:
        """The overrides that set the parameters' random-walk ``variances`` per step, by name."""
        return {"arm": {"param_noise_var": variances}}

    @model_validator(mode="after")
    def _sizes(self) -> Arm:
        n, names, out = self.n, self.names(), []
        vectors = {"q0_rad": self.q0_rad, "w0_rad_s": self.w0_rad_s}
        vectors |= {f"prior.{k}": getattr(self.prior, k) for k in ("q_rad", "q_std_rad", "w_rad_s", "w_std_rad_s")}
        out += [
            f"{k}: give {n} values, one per joint (got {len(v)})"
            for k, v in vectors.items()
            if v is not None and len(v) != n
        ]
        missing = [x for x in names if x not in self.prior.params]
        if missing:
            out.append(f"prior.params: give the prior of {', '.join(missing)} (the parameters: {', '.join(names)})")
        for where, given in (("prior.params", self.prior.params), ("param_noise_var", self.param_noise_var)):
            out += [
                f"{where}.{x}: not a parameter of a {n}-link arm" + did_you_mean(x, names)
                for x in given
                if x not in names
            ]
        est = self.estimated_params or ()
        bad = [x for x in est if x not in names]
        if bad or len(set(est)) != len(est):
            hints = "".join(f"; did you mean '{c}' for '{x}'?" for x in bad if (c := closest(x, names)))
            out.append(f"estimated_params: must be distinct names of {', '.join(names)}; got {list(est)}{hints}")
        if out:
            raise ValueError("; ".join(out))
        return self


@dataclass(frozen=True)
class ArmSpec:
    """The one description of an arm that the rest of robustrack reads, whichever way the file gives it.

    The paper's ``plant`` and ``prior`` sections and an ``arm`` section are both translated into it
    (:meth:`Scenario.spec`): the true links, the model's parameter names and nominal values (the paper:
    ``a, b, d, L1, L2`` from eq. 18; an n-link chain: its base parameters and lengths, docs/arm_model.md),
    the initial state, the filter's prior and which parameters it estimates. Units: SI, angles [rad].
    """

    links: tuple[Link, ...]
    names: tuple[str, ...]
    nominal: tuple[float, ...]
    q0: tuple[float, ...]
    w0: tuple[float, ...]
    prior_q: tuple[float, ...]
    prior_q_std: tuple[float, ...]
    prior_w: tuple[float, ...]
    prior_w_std: tuple[float, ...]
    param_priors: tuple[ParamPrior, ...]
    estimated: tuple[str, ...]
    noise_var: tuple[float, ...]
    #: Where the file gives a parameter's prior, for messages: ``prior.`` or ``arm.prior.params.``.
    prior_path: str
    #: ``"paper"``: the paper's parameterisation (a, b, d), run in its closed forms; ``"chain"``: an n-link chain.
    form: Literal["paper", "chain"]

    @property
    def label(self) -> str:
        """The arm in words: ``the paper's arm`` or ``the 3-link arm``."""
        return "the paper's arm" if self.form == "paper" else f"the {self.n}-link arm"

    @property
    def n(self) -> int:
        return len(self.links)

    @property
    def grouped_names(self) -> tuple[str, ...]:
        """The dynamics' base parameters (the paper: a, b, d), the first ``2n - 1`` model parameters."""
        return self.names[: 2 * self.n - 1]

    @classmethod
    def from_plant(cls, plant: Plant, prior: Prior, tuning: FilterTuning) -> ArmSpec:
        """The paper's 2-link arm of Table 2 with the prior of Table 5."""
        p = plant
        links = tuple(
            Link(mass_kg=m, length_m=L, com_m=r, inertia_kgm2=i)
            for m, L, r, i in ((p.m1_kg, p.L1_m, p.r1_m, p.I1_kgm2), (p.m2_kg, p.L2_m, p.r2_m, p.I2_kgm2))
        )
        return cls(
            links, PARAM_NAMES, p.params(), p.q0_rad, p.w0_rad_s, prior.q_rad, prior.q_std_rad, prior.w_rad_s,
            prior.w_std_rad_s, prior.param_priors(), tuple(tuning.estimated_params),
            tuple(tuning.param_noise_var.values()), "prior.", "paper",
        )  # fmt: skip

    @classmethod
    def from_arm(cls, arm: Arm) -> ArmSpec:
        """An ``arm`` section's n-link chain and its prior."""
        names, ch, pr, zeros = arm.names(), arm.chain(), arm.prior, (0.0,) * arm.n
        nominal = tuple(float(v) for v in (*ch.base_parameters(), *ch.lengths))
        return cls(
            arm.links, names, nominal, arm.q0_rad, arm.w0_rad_s or zeros, pr.q_rad, pr.q_std_rad,
            pr.w_rad_s or zeros, pr.w_std_rad_s, tuple(pr.params[n] for n in names),
            names if arm.estimated_params is None else arm.estimated_params,
            tuple(arm.param_noise_var.get(n, 1e-12) for n in names), "arm.prior.params.", "chain",
        )  # fmt: skip

    def uncertain_units(self, sensors: Sensors) -> dict[str, str]:
        """The names an ``uncertainty`` section may vary for this arm -> their units, in order: the base
        parameters (the paper: a, b, d), the links' physical parameters (``m1_kg``, ``r1_m``, ``I1_kgm2``, ...),
        the lengths (``L1_m``, ...) and the noise std of each sensor the arm can carry (``joint_std_rad``, ...)."""
        out = {n: "kg m^2" for n in self.grouped_names}
        out |= {n: {"m": "kg", "r": "m", "I": "kg m^2"}[n[0]] for n in self.physical_names()}
        out |= {f"L{i}_m": "m" for i in range(1, self.n + 1)}
        for name, field in type(sensors).model_fields.items():
            if name == "orientation" and self.n != 3:  # the pose task's orientation: a 3-link arm only
                continue
            for f in type(field.default).model_fields:
                if f.startswith("std_"):
                    out[f"{name}_{f}"] = NOISE_UNITS[f]
        return out

    def chain(self) -> Any:
        """The nominal arm as a :class:`robustrack.model.chain.PlanarChain`."""
        return _planar_chain(self.links)

    def physical_names(self) -> tuple[str, ...]:
        """The links' masses, centre-of-mass distances and inertias, as an ``uncertainty`` section names them."""
        k = range(1, self.n + 1)
        return (*(f"m{i}_kg" for i in k), *(f"r{i}_m" for i in k), *(f"I{i}_kgm2" for i in k))

    def physical_nominal(self) -> dict[str, float]:
        """Nominal physical parameters and lengths of the links, by their uncertainty names."""
        out: dict[str, float] = {}
        for i, link in enumerate(self.links, start=1):
            out |= {f"m{i}_kg": link.mass_kg, f"r{i}_m": link.com_m, f"I{i}_kgm2": link.inertia_kgm2}
            out[f"L{i}_m"] = link.length_m
        return out


@dataclass(frozen=True)
class PaperForm:
    """The paper's form of the file: the arm is the ``plant`` and ``prior`` sections (Tables 2 and 5), with the
    filter's ``param_noise_var`` and ``estimated_params``. The same methods as :class:`Arm`, so that no
    caller tells the two forms apart (:attr:`Scenario.arm_form`)."""

    def spec(self, sc: Scenario) -> ArmSpec:
        return ArmSpec.from_plant(sc.plant, sc.prior, sc.filter)

    def problems(self, sc: Scenario) -> list[str]:
        return []

    def shown(self, data: dict[str, Any]) -> dict[str, Any]:
        return data

    def walk(self, variances: dict[str, float]) -> dict[str, Any]:
        return {"filter": {"param_noise_var": variances}}


PAPER_FORM = PaperForm()


def chunk_steps_for(trials: int, chunk_steps: int = CHUNK_STEPS) -> int:
    """Steps per numpy chunk for ``trials``: ``chunk_steps``, shortened so that a chunk holds at most
    CHUNK_TRIAL_STEPS trial-steps, but not below MIN_CHUNK_STEPS (nor above ``chunk_steps``)."""
    return min(chunk_steps, max(MIN_CHUNK_STEPS, CHUNK_TRIAL_STEPS // max(trials, 1)))


def jax_chunk_steps(trials: int, chunk_steps: int = CHUNK_STEPS) -> int:
    """Steps per JAX chunk for ``trials`` (padded to whole blocks by the driver): ``chunk_steps``, up to ten
    times longer for few trials, since each chunk costs the host a fixed few ms (records, sinks)."""
    return max(chunk_steps, min(10 * chunk_steps, (chunk_steps * 1024) // max(trials, 1)))


class Simulation(_Model):
    """Time grid, trials and logging."""

    dt_s: Annotated[float, Field(ge=1e-6, le=10.0), BeforeValidator(_not_bool)] = Field(
        0.01, description="control and filter step [s]"
    )
    duration_s: Annotated[float, Field(gt=0.0, le=1e8), BeforeValidator(_not_bool)] = Field(
        100.0, description="simulated time [s]"
    )
    substeps: Annotated[int, Field(ge=1, le=1000), BeforeValidator(_not_bool)] = Field(
        2, description="RK4 substeps per step for the true plant [-]"
    )
    trials: Annotated[int, Field(ge=1, le=MAX_TRIALS), BeforeValidator(_not_bool)] = Field(
        1, description="Monte Carlo trials run as one batch [-]"
    )
    seed: Annotated[int, Field(ge=0), BeforeValidator(_not_bool)] = Field(
        0,
        description="base seed, 0 <= seed and seed + trials <= 2^63; trial k draws its noise from seed + k, so it "
        "equals a 1-trial run with that seed",
    )
    truth: Literal["fixed", "sampled"] = Field(
        "fixed",
        description="'fixed': the true parameters are the plant's (the paper), or uncertainty.at; 'sampled': each "
        "trial draws its true parameters from the uncertainty section, or without one its true a, b, d, L1, L2 "
        "from N(prior estimate, prior std^2) clipped to 3 std",
    )
    log_every: Annotated[int, Field(ge=1, le=MAX_STEPS), BeforeValidator(_not_bool)] = Field(
        1, description="log every n-th step [-]"
    )
    log_float32: bool = Field(False, description="store logged time series as float32 (metrics use float64)")
    log_full_covariance: bool = Field(False, description="log the full 9x9 covariance, not only its diagonal")

    @property
    def n_steps(self) -> int:
        return round(self.duration_s / self.dt_s)


class Scenario(_Model):
    """A robustrack scenario. ``Scenario()`` is the paper's both-sensor case."""

    mode: Literal["filter", "perfect"] = Field(
        "filter",
        description="'filter': the controller uses the UKF's estimates; 'perfect': it is fed the true "
        "state and parameters (the paper's Fig. 3)",
    )
    plant: Plant = Plant()
    prior: Prior = Prior()
    sensors: Sensors = Sensors()
    reference: Reference = Reference()
    controller: Controller = Controller()
    filter: FilterTuning = FilterTuning()
    simulation: Simulation = Simulation()
    uncertainty: Uncertainty | None = Field(
        None, description="uncertain true parameters and their ranges (robustrack worst-case, sensitivity)"
    )
    arm: Arm | None = Field(
        None,
        description="an n-link arm (2 or 3 links) in place of plant and prior (docs/three_link.md); absent: the "
        "paper's 2-link plant",
    )

    @model_validator(mode="before")
    @classmethod
    def _arm_gain(cls, data: Any) -> Any:
        """A 3-link arm without a gain takes the paper's K2, K1, K0 on each of its 3 outputs (3x9)."""
        if not isinstance(data, dict) or not isinstance(data.get("arm"), dict):
            return data
        links = data["arm"].get("links")
        ctrl = data.get("controller") or {}
        three = isinstance(links, (list, tuple)) and len(links) == 3
        if three and isinstance(ctrl, dict) and "K" not in ctrl and ctrl.get("gain_file") is None:
            return {**data, "controller": {**ctrl, "K": control.paper_gain(3).tolist()}}
        return data

    @model_validator(mode="after")
    def _physical_checks(self) -> Scenario:
        sizes = self._check_sizes()
        if sizes:  # the other checks would allocate a grid of that size
            raise ValueError("\n".join(sizes))
        problems = [
            *self._check_arm(),
            *self._check_grid(),
            *self._check_controller(),
            *self._check_path(),
            *self._check_prior(),
            *self._check_uncertainty(),
        ]
        problems += self._check_kappa()
        if self.filter.kind == "ekf" and self.filter.update_sigma_points == "propagated":
            problems.append(
                "filter.update_sigma_points: 'propagated' reuses the UKF's time-update sigma points; the EKF "
                "linearises each update at the current mean (give 'redraw', or filter.kind 'ukf')"
            )
        if self.mode == "filter" and not any(getattr(self.sensors, n).enabled for n in type(self.sensors).model_fields):
            problems.append("sensors: mode 'filter' needs at least one enabled sensor")
        if problems:
            raise ValueError("\n".join(problems))
        return self

    def _check_sizes(self) -> list[str]:
        sim = self.simulation
        out = []
        steps = sim.duration_s / sim.dt_s
        if steps > MAX_STEPS:
            out.append(
                f"simulation.duration_s: {sim.duration_s:g} s at dt_s = {sim.dt_s:g} s is {steps:.3g} steps, more "
                f"than the {MAX_STEPS:.0e} robustrack runs in one go (split it, or use a larger dt_s)"
            )
        if sim.seed + sim.trials > SEED_LIMIT:  # also a seed of 2^63 or more
            out.append(
                f"simulation.seed: trial k uses seed + k, so seed + trials must be at most 2^63; got "
                f"{sim.seed} + {sim.trials}"
            )
        if not out:
            need, have = self.memory_estimate_bytes(), available_memory_bytes()
            if have is not None and need > have:
                out.append(
                    f"simulation.trials: {sim.trials} trials need about {need / 2**30:.3g} GiB of memory "
                    f"({need / sim.trials / 2**10:.0f} KiB per trial for the chunk records and filter state), "
                    f"more than the {have / 2**30:.3g} GiB available; run fewer trials per call "
                    "(robustrack sweep splits a study into bounded tasks)"
                )
        return out

    def memory_estimate_bytes(self, backend: str = "numpy", workers: int = 1, log: bool = True) -> int:
        """Peak memory [bytes] of one run, estimated before any allocation.

        Per trial: the filter's carry (state, covariance, sigma points) and
        the metrics' running reductions. Per chunk: its records, held about
        three times (the step's arrays, the stacked chunk, the sinks' copies).
        numpy's chunks are shorter for many trials (:func:`chunk_steps_for`),
        so its records stop growing with the trials up to 25,000. JAX keeps two
        chunks in flight (CHUNK_STEPS steps, longer for few trials: the
        backend's rule), each with every sensor's noise, and sends records to
        the host only for a ``log`` (every ``log_every``-th), so without one
        its memory is the carries and the noise. JAX holds about 1.4 times as
        much (device buffers beside the host's copies) over its own base; each
        numpy worker process adds its interpreter. Checked against measured
        peak RSS (docs/performance.md, the scaling table: JAX's estimate is
        above each of its measurements there).
        """
        from robustrack.config import build  # build sees Scenario only as a type

        sim, n = self.simulation, build.layout(self).n_state
        per_record = 10 + (2 * n + 7 + (n * n if sim.log_full_covariance else 0)) * (self.mode == "filter")
        carry = 4 + n + n * n + (2 * n + 1) * n + 8
        fixed = 8 * (3 * carry + 64) * sim.trials  # carries, metrics, per-trial results
        if backend != "jax":
            records = 8 * 3 * per_record * chunk_steps_for(sim.trials) * sim.trials
            return int(fixed + records + BASE_MEMORY + max(0, workers - 1) * WORKER_MEMORY)
        # The JAX driver's chunk, for the trials rather than their padded count: no shorter.
        steps = jax_chunk_steps(sim.trials)
        noise_dims = sum(s.dim for s in build.sensors(self))
        noise = 8 * 2 * steps * noise_dims * sim.trials  # two chunks of every sensor's noise
        records = 8 * JAX_LOG_COPIES * per_record * -(-steps // sim.log_every) * sim.trials if log else 0
        return int(JAX_MEMORY_FACTOR * (fixed + noise + records) + JAX_BASE_MEMORY)

    def _check_grid(self) -> list[str]:
        sim = self.simulation
        out = []
        steps = sim.duration_s / sim.dt_s
        if round(steps) < 1:
            return [f"simulation.duration_s: {sim.duration_s:g} s is shorter than one step of dt_s = {sim.dt_s:g} s"]
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            out.append(
                f"simulation.duration_s: {sim.duration_s} s is not a whole number of steps of dt_s = {sim.dt_s} s"
            )
        step_rate = 1.0 / sim.dt_s
        for name in type(self.sensors).model_fields:
            sensor = getattr(self.sensors, name)
            if self.mode == "perfect" or not sensor.enabled:
                continue  # unused sensors need no valid rate
            ratio = step_rate / sensor.rate_hz
            if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6 * ratio:
                out.append(
                    f"sensors.{name}.rate_hz: {sensor.rate_hz} Hz does not divide the step rate "
                    f"1/dt = {step_rate:g} Hz (use {step_rate:g} Hz divided by a whole number)"
                )
        return out

    def _check_kappa(self) -> list[str]:
        from robustrack.config import build

        n = build.layout(self).n_state
        if self.mode == "filter" and self.filter.kind != "ekf" and n + self.filter.kappa <= 0.0:
            return [
                f"filter.kappa: n + kappa must be positive for the n = {n} estimated states; got {self.filter.kappa}"
            ]
        return []

    def _check_arm(self) -> list[str]:
        if self.sensors.orientation.enabled and self.n_joints != 3 and self.mode == "filter":
            return ["sensors.orientation: measures the pose task's orientation, which only a 3-link arm has"]
        return self.arm_form.problems(self)

    def _check_controller(self) -> list[str]:
        K = np.asarray(self.controller.K, dtype=float)
        n = self.n_joints
        n_task = 3 if n == 3 else 2
        if K.shape != (n_task, 3 * n_task):
            return [
                f"controller.K: a {n}-link arm has {n_task} task outputs, so K is {n_task}x{3 * n_task}; got {K.shape}"
            ]
        A, B0 = control.error_dynamics_matrices(n_task)
        poles = np.linalg.eigvals(A + B0 @ K)
        if np.max(poles.real) >= 0.0:
            return [
                f"controller.K: not stabilising, the nominal error dynamics A + B0 K has a pole at "
                f"{poles[np.argmax(poles.real)]:.4g} (entries of K must make every pole's real part negative)"
            ]
        fastest = float(np.max(np.abs(poles)))
        dt = self.simulation.dt_s
        if fastest * dt > RK4_POLE_DT_MAX:
            return [
                f"simulation.dt_s: {dt} s is too large for this loop: the fastest closed-loop pole is "
                f"{fastest:.3g} 1/s and |pole| dt = {fastest * dt:.3g}; RK4 is stable only for |pole| dt < 2.785 "
                f"and the torque is held over a step, so robustrack requires |pole| dt <= {RK4_POLE_DT_MAX} "
                f"(dt <= {RK4_POLE_DT_MAX / fastest:.3g} s)"
            ]
        return []

    def _check_path(self) -> list[str]:
        if self.reference.theta_harmonics_rad and self.n_joints != 3:
            return ["reference.theta_harmonics_rad: the orientation is the pose task's, which only a 3-link arm has"]
        sim = self.simulation
        # Every step, up to a grid of PATH_CHECK_POINTS (the path is smooth: a finer one finds nothing more).
        t = np.linspace(0.0, sim.duration_s, min(sim.n_steps + 1, PATH_CHECK_POINTS))
        # The nominal lengths (uncertainty.at may be incomplete here: _check_uncertainty reports it).
        L = np.asarray(self.spec().nominal[-self.n_joints :])
        r, what = self._reach_radius(t, L), "its radius"
        if self.n_joints == 3:
            what = "the wrist's distance from the base (the pose with the last link along theta)"
        lo, hi = abs(L[0] - L[1]), L[0] + L[1]
        bad = np.flatnonzero((r <= lo) | (r >= hi))
        if bad.size:
            i = int(bad[0])
            return [
                f"reference: the path leaves the arm's reachable annulus ({lo:g} m, {hi:g} m) at "
                f"t = {t[i]:.3f} s, where {what} is {r[i]:.4f} m"
            ]
        return []

    def _reach_radius(self, t: np.ndarray, L: np.ndarray) -> np.ndarray:
        """What must stay in the annulus (|L1 - L2|, L1 + L2) along the path at times ``t`` (N,) [s]: the end
        effector's distance from the base, or for 3 links the wrist's (the last link along theta), (N,) [m]."""
        path = self.reference.path()
        if self.n_joints == 3:
            return np.linalg.norm(reference.wrist(t, path, L[2]), axis=-1)
        return reference.radius(t, path)

    def _check_prior(self) -> list[str]:
        out = []
        where = self.spec().prior_path
        mean = self.prior_mean()[2 * self.n_joints :]
        for name, m in zip(self.model_param_names(), mean, strict=True):
            if m <= 0.0:
                out.append(f"{where}{name}: the initial estimate {m:g} must be positive")
        return out

    def _check_uncertainty(self) -> list[str]:
        unc = self.uncertainty
        if unc is None:
            return []
        names, known, spec = list(unc.parameters), list(self.uncertain_units()), self.spec()
        if not names:
            return ["uncertainty.parameters: lists no parameter; name at least one of " + ", ".join(known)]
        unknown = [n for n in names if n not in known]
        if unknown:
            return [f"uncertainty.parameters.{n}: not an uncertain parameter" + did_you_mean(n, known) for n in unknown]
        # Off in a filter scenario: surely a slip. In mode 'perfect' every sensor is unused, and a noise std there
        # is a known-zero input (its Sobol indices are exactly 0: tests/test_robust_cli.py).
        off = [n for n in names if "_std_" in n and not getattr(self.sensors, n.partition("_")[0]).enabled]
        if off and self.mode == "filter":
            return [
                f"uncertainty.parameters.{n}: the {n.partition('_')[0]} sensor is off (sensors."
                f"{n.partition('_')[0]}.enabled: false), so its noise would change nothing; enable it, or drop {n}"
                for n in off
            ]
        grouped = [n for n in names if n in spec.grouped_names]
        physical = [n for n in names if n in spec.physical_names()]
        if grouped and physical:
            return [
                f"uncertainty.parameters: {', '.join(grouped)} are made of {', '.join(physical)} (eq. 18, "
                f"docs/arm_model.md): vary either the grouped {', '.join(spec.grouped_names)} or the physical "
                "masses, inertias and centre-of-mass distances"
            ]
        out = []
        if unc.at is not None:
            out += [
                f"uncertainty.at.{n}: not an uncertain parameter of this scenario" + did_you_mean(n, names)
                for n in unc.at
                if n not in names
            ]
            if set(unc.at) != set(names):
                out.append(f"uncertainty.at: give a value for each uncertain parameter ({', '.join(names)})")
            for n, v in unc.at.items():
                if n in unc.parameters:
                    lo, hi = self.uncertain_bounds()[names.index(n)]
                    if not lo - 1e-12 * abs(lo) <= v <= hi + 1e-12 * abs(hi):
                        out.append(f"uncertainty.at.{n}: {v:g} is outside its range [{lo:g}, {hi:g}]")
        return out + self._check_box()

    def _check_box(self) -> list[str]:
        """Every point of the box a physical arm (mass matrix checked at the box's corners, where it is extreme:
        M is linear in the base parameters) that reaches the path (every length of the box, :meth:`_reach_range`)."""
        from robustrack.config import uncertainty as unc_mod

        names, spec = list(self.uncertainty.parameters), self.spec()  # type: ignore[union-attr]
        corners = np.stack(np.meshgrid(*self.uncertain_bounds(), indexing="ij"), axis=-1).reshape(-1, len(names))
        p = np.unique(unc_mod.true_params_at(self, corners), axis=0)  # the noise stds' corners repeat the arm's
        nb, out = 2 * spec.n - 1, []
        varied = [n for n in names if n in spec.grouped_names]
        if varied and not unc_mod.positive_definite(p[:, :nb], p[:, nb:]):
            a, b, d = spec.grouped_names[:3]
            out.append(
                "uncertainty.parameters: at a corner of the box the mass matrix is not positive definite for every "
                f"joint angle (2 links: {a} {d} - {d}^2 - {b}^2 <= 0); narrow the ranges of {', '.join(varied)}"
            )
        t = np.linspace(0.0, self.simulation.duration_s, min(self.simulation.n_steps + 1, 10_001))
        lo, hi = p[:, nb:].min(axis=0), p[:, nb:].max(axis=0)  # each length's range (the box is a product)
        r_min, r_max = self._reach_range(t, lo, hi)
        inner, outer = max(abs(lo[0] - hi[1]), abs(hi[0] - lo[1])), lo[0] + lo[1]
        if np.any(r_min <= inner) or np.any(r_max >= outer):
            lengths = ", ".join(f"L{i}_m" for i in range(1, spec.n + 1))
            out.append(
                f"uncertainty.parameters: within the box the path ({r_min.min():.4g} to {r_max.max():.4g} m from "
                f"the base) leaves the arm's reachable annulus (|L1 - L2| up to {inner:.4g} m, L1 + L2 down to "
                f"{outer:.4g} m); narrow the ranges of {lengths}"
            )
        return out

    def unreachable(self, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Which trials' true arms cannot follow the path: for the true parameters ``truth`` (T, n_model), the
        trials (T,) whose path (for 3 links, its wrist) leaves their reachable annulus (|L1 - L2|, L1 + L2) at
        some time of the run, and each trial's least and largest distance of it from the base (T,) [m]. Such a
        trial fails where the path gets there (a singular Jacobian); a sampled truth is not checked otherwise."""
        names, n = self.spec().names, self.n_joints
        L = truth[:, [names.index(f"L{i}") for i in range(1, n + 1)]]
        t = np.linspace(0.0, self.simulation.duration_s, min(self.simulation.n_steps + 1, 1001 if n == 3 else 10_001))
        r_min, r_max = np.empty(len(L)), np.empty(len(L))
        for k in range(0, len(L), 256):  # 3 links: each trial's wrist, (256, N, 2) at a time
            r = self._reach_radius(t, L[k : k + 256].T[..., None, None])
            r_min[k : k + 256], r_max[k : k + 256] = r.min(axis=-1), r.max(axis=-1)
        return (r_min <= np.abs(L[:, 0] - L[:, 1])) | (r_max >= L[:, 0] + L[:, 1]), r_min, r_max

    def _reach_range(self, t: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The least and the largest of :meth:`_reach_radius` (N,) [m] at times ``t`` over lengths in [lo, hi] (n,).

        2 links: the radius, whatever the lengths. 3 links: the wrist ``p - L3 u`` (p the end effector, u the
        orientation's unit vector) is nearest the base at ``L3 = p . u`` clipped to the range (its distance is
        convex in L3) and farthest at an end of it.
        """
        if self.n_joints != 3:
            r = self._reach_radius(t, lo)
            return r, r
        path = self.reference.path()
        ee, u = reference.wrist(t, path, 0.0), -reference.wrist(t, path, 1.0) + reference.wrist(t, path, 0.0)
        nearest = np.clip(np.sum(ee * u, axis=-1), lo[2], hi[2])
        far = [np.linalg.norm(ee - L3 * u, axis=-1) for L3 in (lo[2], hi[2])]
        return np.linalg.norm(ee - nearest[:, None] * u, axis=-1), np.maximum(*far)

    # --- resolved numbers -------------------------------------------------

    @property
    def arm_form(self) -> Arm | PaperForm:
        """How the file gives its arm: its ``arm`` section, or the paper's ``plant`` and ``prior``
        (:data:`PAPER_FORM`). The one place that tells the two forms apart; both translate into an
        :class:`ArmSpec` (:meth:`spec`) and are checked and written by the same methods."""
        return self.arm or PAPER_FORM

    def spec(self) -> ArmSpec:
        """The arm as robustrack reads it (:class:`ArmSpec`), whichever form the file gives."""
        return self.arm_form.spec(self)

    def uncertain_units(self) -> dict[str, str]:
        """The names this scenario's ``uncertainty`` section may vary -> their units (ArmSpec.uncertain_units)."""
        return self.spec().uncertain_units(self.sensors)

    def uncertain_nominal(self) -> np.ndarray:
        """Nominal value of each uncertain parameter (k,), in the uncertainty section's order."""
        spec = self.spec()
        values = dict(zip(spec.grouped_names, spec.nominal, strict=False)) | spec.physical_nominal()
        for name in self.uncertain_units():
            sensor, _, field = name.partition("_")
            if field.startswith("std_"):
                values[name] = getattr(getattr(self.sensors, sensor), field)
        names = list(self.uncertainty.parameters) if self.uncertainty is not None else []
        return np.asarray([values[n] for n in names], dtype=float)

    def uncertain_bounds(self) -> np.ndarray:
        """[low, high] of each uncertain parameter (k, 2)."""
        if self.uncertainty is None:
            return np.zeros((0, 2))
        params = self.uncertainty.parameters.values()
        return np.asarray(
            [p.bounds(float(v)) for p, v in zip(params, self.uncertain_nominal(), strict=True)], dtype=float
        ).reshape(-1, 2)

    # --- the arm's sizes and names (robustrack.model.arm, robustrack.model.layout) -----

    @property
    def n_joints(self) -> int:
        return self.spec().n

    def model_param_names(self) -> tuple[str, ...]:
        """The model's parameter vector: ``(a, b, d, L1, L2)`` for the paper's plant, an arm's base parameters
        and lengths otherwise."""
        return self.spec().names

    def estimated_params(self) -> tuple[str, ...]:
        """The parameters the filter estimates, in state order."""
        return self.spec().estimated

    def param_noise_var(self) -> np.ndarray:
        """Random-walk variance per step of every model parameter (n_model,)."""
        return np.asarray(self.spec().noise_var, dtype=float)

    def with_param_noise(self, variances: np.ndarray) -> Scenario:
        """A copy whose model parameters' random-walk variances per step are ``variances`` (n_model,)."""
        names = self.spec().names
        return self.with_overrides(**self.arm_form.walk(dict(zip(names, map(float, variances), strict=True))))

    def initial_state(self) -> np.ndarray:
        """True initial plant state ``[q, w]`` (2n,) [rad, rad/s]."""
        spec = self.spec()
        return np.asarray([*spec.q0, *spec.w0], dtype=float)

    def true_params(self) -> np.ndarray:
        """True model parameters (n_model,) (the paper: ``[a, b, d, L1, L2]``): the nominal arm's (an arm's base
        parameters and lengths), or at ``uncertainty.at`` when given."""
        if self.uncertainty is not None and self.uncertainty.at is not None:
            from robustrack.config import uncertainty as unc_mod

            x = [self.uncertainty.at[n] for n in self.uncertainty.parameters]
            return unc_mod.true_params_at(self, np.asarray([x], dtype=float))[0]
        return np.asarray(self.spec().nominal, dtype=float)

    def prior_mean(self) -> np.ndarray:
        """Initial estimate of [q, w] and of every model parameter (2n + n_model,), offsets resolved against the
        nominal arm (not a box point: docs/robustness.md).

        The paper's 9 states; the filter takes the entries of its layout (:meth:`StateLayout.from_full`).
        """
        spec = self.spec()
        params = [p.mean(t) for p, t in zip(spec.param_priors, spec.nominal, strict=True)]
        return np.asarray([*spec.prior_q, *spec.prior_w, *params], dtype=float)

    def prior_std(self) -> np.ndarray:
        """Initial standard deviations of [q, w] and of every model parameter (2n + n_model,), as :meth:`prior_mean`."""
        spec = self.spec()
        return np.asarray([*spec.prior_q_std, *spec.prior_w_std, *(p.std for p in spec.param_priors)], dtype=float)

    def with_overrides(self, **sections: Any) -> Scenario:
        """A re-validated copy with some fields replaced, e.g. ``simulation={"trials": 10}``.

        The sections merge as a sweep's overrides do (:func:`merge_overrides`): ``sensors={"joint": {"enabled":
        False}}`` turns the encoders off and keeps their noise and rate.
        """
        return validate_scenario(merge_overrides(self.model_dump(), sections), source="<overrides>")

    def stable_dump(self) -> dict[str, Any]:
        """``model_dump(mode="json")`` without the fields added since files and fingerprints were first written,
        where they hold their defaults (:data:`ADDED_FIELDS`): what :meth:`to_yaml` writes and a sweep's
        fingerprint hashes, so that both stay what they were."""
        data = self.model_dump(mode="json")
        for (section, name), default in ADDED_FIELDS.items():
            if data[section][name] == default:
                data[section].pop(name)
        return data

    def to_yaml(self) -> str:
        """The fully resolved scenario as YAML (loads back to an equal scenario)."""
        data = self.stable_dump()
        for section in ("uncertainty", "arm"):
            if data[section] is None:  # absent, as in the files written before the section existed
                data.pop(section)
        return yaml.safe_dump(self.arm_form.shown(data), sort_keys=False)


def name_problem(root: type[BaseModel], err: Any, see: str) -> str | None:
    """The message of an unknown field or a misspelt choice in pydantic's error ``err`` under the model ``root``,
    with :func:`did_you_mean`'s hint (``see`` names the reference where no section is found); None for others."""
    loc = [p for p in err["loc"] if not str(p).startswith("function-")]
    if err["type"] == "extra_forbidden":
        known = known_fields(root, loc[:-1])
        if known is None:
            return f"unknown field (misspelt?); see {see} for the valid names"
        return "unknown field" + did_you_mean(str(loc[-1]), known)
    if err["type"] == "literal_error" and isinstance(err.get("input"), str):
        choices = re.findall(r"'([^']*)'", str((err.get("ctx") or {}).get("expected", "")))
        return f"{_short(err['input'])} is not a valid choice" + did_you_mean(err["input"], choices)
    return None


def _problems(exc: ValidationError) -> list[tuple[str, str]]:
    out = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        msg = err["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        named = name_problem(Scenario, err, "'robustrack config schema'")
        if named is not None:
            msg = named
        elif err["type"] not in ("value_error",) and "input" in err and not isinstance(err["input"], dict):
            msg = f"{msg} (got {_short(err['input'])})"
        if not loc and "\n" in msg:
            for line in msg.splitlines():
                field, _, reason = line.partition(": ")
                out.append((field, reason))
        else:
            out.append((loc, msg))
    return out


def merge_overrides(data: dict[str, Any], overrides: dict[str, Any], source: str = "<overrides>") -> dict[str, Any]:
    """A copy of the scenario mapping ``data`` with ``overrides`` merged in: what an override means everywhere.

    A key may be a dotted path (``sensors.joint.std_rad``, a tuple element by its index: ``plant.q0_rad.1``, an
    entry of a table by its name: ``uncertainty.at.a``). A mapping given for a section (``sensors``,
    ``sensors.joint``, ``prior.a``) merges into it field by field, at any depth; any other value replaces,
    a table (``uncertainty.parameters``, ``uncertainty.at``, ``arm.prior.params``) given as a mapping among
    them. ``Scenario.with_overrides``, a sweep's ``overrides`` and its axes mean the same. A prior's
    ``offset_pct`` and ``estimate`` replace each other (unless both are given: validation refuses that), and a
    new ``controller.gain_file`` without a ``controller.K`` drops the resolved K (the file brings its own).
    ScenarioError (from ``source``) for a path through something that is not a section or a list.
    """
    out = _mutable(data)
    leaves = dict(_leaves(overrides))
    for path, value in leaves.items():
        try:
            set_path(out, path, _mutable(value))
        except (ValueError, IndexError, TypeError):
            raise ScenarioError(source, [(path, "no such field or list element to set")]) from None
    for path, value in leaves.items():
        parent, _, last = path.rpartition(".")
        other = {"offset_pct": "estimate", "estimate": "offset_pct"}.get(last)
        if other and value is not None and f"{parent}.{other}" not in leaves and field_type(parent) is ParamPrior:
            set_path(out, f"{parent}.{other}", None)
    if leaves.get("controller.gain_file") is not None and "controller.K" not in leaves:
        out["controller"].pop("K", None)  # made by set_path above
    return out


def resolve_path(path: str) -> tuple[Any, str | None]:
    """The type of the scenario field at a dotted ``path`` (Optional and Annotated removed) and None, or None and
    why the path names no field.

    A table's entries (``uncertainty.at.a``: any name, the scenario's validation checks it) have its value type;
    a tuple's element by its index (``plant.q0_rad.1``) is a field whose type is not followed (None).
    """
    model: Any = Scenario
    parts = path.split(".") if path else []
    for i, part in enumerate(parts):
        if getattr(model, "__origin__", None) is tuple or str(model).startswith("tuple"):
            if not part.isdigit():
                return None, f"'{'.'.join(parts[:i])}' is a list: index it by a number"
            if i != len(parts) - 1:
                return None, f"'{'.'.join(parts[: i + 1])}' is a number, not a section"
            return None, None
        if get_origin(model) is dict:
            model = unwrap_annotation(get_args(model)[1])
            continue
        fields = getattr(model, "model_fields", None)
        if fields is None or part not in fields:
            where = ".".join(parts[:i]) or "the scenario"
            return None, f"no field '{part}' in {where}{did_you_mean(part, sorted(fields or ()))}"
        model = unwrap_annotation(fields[part].annotation)
    return model, None


def field_type(path: str) -> Any:
    """The type of the scenario field at a dotted ``path``, or None (see :func:`resolve_path`)."""
    return resolve_path(path)[0]


def unwrap_annotation(annotation: Any) -> Any:
    """Optional[X] -> X; Annotated[X, ...] -> X."""
    args = getattr(annotation, "__args__", None)
    if args and type(None) in args:
        annotation = next(a for a in args if a is not type(None))
    return getattr(annotation, "__origin__", None) if hasattr(annotation, "__metadata__") else annotation


def _mutable(value: Any) -> Any:
    """A copy with every mapping a dict and every sequence a list (validation turns them back into tuples)."""
    if isinstance(value, dict):
        return {k: _mutable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_mutable(v) for v in value]
    return value


def _leaves(overrides: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """The (dotted path, value) pairs of a nested mapping of overrides: a mapping for a section is walked into
    (an empty one sets nothing), any other value, a table's mapping among them, is a leaf."""
    for key, value in overrides.items():
        path = f"{prefix}{key}"
        target = field_type(path)
        if isinstance(value, dict) and isinstance(target, type) and issubclass(target, BaseModel):
            yield from _leaves(value, f"{path}.")
        else:
            yield path, value


def set_path(data: dict[str, Any], path: str, value: Any) -> None:
    """Set a dotted ``path`` in a scenario mapping, making the sections on the way as needed.

    ValueError, IndexError or TypeError when the path runs through a value that is neither a section nor a list.
    """
    parts = path.split(".")
    node: Any = data
    for part in parts[:-1]:
        if isinstance(node, list):
            node = node[int(part)]
        elif isinstance(node, dict):
            if node.get(part) is None:
                node[part] = {}
            node = node[part]
        else:
            raise ValueError(path)
    last = parts[-1]
    if isinstance(node, list):
        node[int(last)] = value
        return
    if not isinstance(node, dict):
        raise ValueError(path)
    node[last] = value


def validate_scenario(data: Any, source: str = "<scenario>", base_dir: Path | None = None) -> Scenario:
    """Validate a mapping into a :class:`Scenario` or raise :class:`ScenarioError`."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ScenarioError(source, [("", f"the top level must be a mapping of sections, got {type(data).__name__}")])
    try:
        return Scenario.model_validate(data, context={"base_dir": base_dir or Path(".")})
    except ValidationError as exc:
        raise ScenarioError(source, _problems(exc)) from None


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with three fixes for hand-written scenario files.

    * A duplicated key is an error naming the key and both lines (PyYAML keeps the last one silently).
    * Numbers as in YAML 1.2: ``1e-3`` and ``1e6`` are numbers (YAML 1.1 wants ``1.0e-3`` and ``1.0e+6``), and
      ``1:30`` is not 90.
    * Aliases (``*name``) are refused: a few lines of them expand exponentially when validated.
    """

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark
            raise yaml.constructor.ConstructorError(
                None, None, "YAML aliases (*name) are not accepted in robustrack files; write the values out", mark
            )
        return super().compose_node(parent, index)


def _mapping(loader: _Loader, node: yaml.MappingNode) -> dict[Any, Any]:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue
        key = loader.construct_object(key_node, deep=True)
        if not isinstance(key, (str, int, float, bool)) and key is not None:
            raise yaml.constructor.ConstructorError(None, None, "a key must be a plain value", key_node.start_mark)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None,
                None,
                f"duplicate key {key!r} (first given at line {seen[key] + 1}); give each key once",
                key_node.start_mark,
            )
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=True)


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping)
# Numbers as YAML 1.2 reads them: no base-60 (YAML 1.1 reads '1:30' as 90), an exponent without a dot is a
# float ('1e-3'). PyYAML's own int and float resolvers are replaced; the int one is added first, so '100' is int.
_INT, _FLOAT = "tag:yaml.org,2002:int", "tag:yaml.org,2002:float"
_Loader.yaml_implicit_resolvers = {
    ch: [(tag, rx) for tag, rx in rules if tag not in (_INT, _FLOAT)]
    for ch, rules in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(
    _INT, re.compile(r"^(?:[-+]?(?:0|[1-9][0-9_]*)|0x[0-9a-fA-F_]+|0o[0-7_]+)$"), list("-+0123456789")
)
_Loader.add_implicit_resolver(
    _FLOAT,
    re.compile(
        r"^(?:[-+]?(?:\.[0-9]+|[0-9][0-9_]*(?:\.[0-9_]*)?)(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"
    ),
    list("-+0123456789."),
)

#: A Zarr store's root (v2, v3) and an HDF5 file's first bytes: results of robustrack, given where YAML is expected.
ZARR_MARKERS = (".zgroup", ".zattrs", "zarr.json")
ZARR_MESSAGE = (
    "a Zarr store of results (a sweep's or a study's), not a YAML file: robustrack plot {source} draws a sweep's"
)
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
HDF5_MESSAGE = (
    "an HDF5 file (a log of robustrack run or a pole cloud of synth-gain), not a YAML file: "
    "robustrack plot {source} draws it"
)
#: Scenario and sweep files larger than this are refused before parsing [bytes].
MAX_FILE_BYTES = 1 << 20


def read_text(path: Path) -> str:
    """A robustrack input file as text, or :class:`ScenarioError` (missing, too large, not UTF-8 text)."""
    source = str(path)
    if path.is_dir():
        if any((path / marker).is_file() for marker in ZARR_MARKERS):
            raise ScenarioError(source, [("", ZARR_MESSAGE.format(source=source))])
        raise ScenarioError(source, [("", "is a directory, not a YAML file")])
    if not path.is_file():
        raise ScenarioError(source, [("", "no such file")])
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ScenarioError(source, [("", f"{size} bytes is too large for a robustrack YAML file (at most 1 MiB)")])
        raw = path.read_bytes()
    except OSError as exc:
        raise ScenarioError(source, [("", f"cannot read it: {exc.strerror or exc}")]) from None
    if raw.startswith(HDF5_SIGNATURE):
        raise ScenarioError(source, [("", HDF5_MESSAGE.format(source=source))])
    if raw[:2] in (b"\xff\xfe", b"\xfe\xff") or raw[:4] in (b"\x00\x00\xfe\xff", b"\xff\xfe\x00\x00"):
        raise ScenarioError(source, [("", "the file is UTF-16 or UTF-32 text; save it as UTF-8")])
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ScenarioError(
            source,
            [("", f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); is it a binary file?")],
        ) from None
    if "\x00" in text:
        raise ScenarioError(source, [("", "not a text file (it contains NUL bytes)")])
    return text


def parse_yaml(text: str, source: str) -> Any:
    """YAML text parsed with :class:`_Loader`, or :class:`ScenarioError` with the line and column."""
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        if isinstance(exc, yaml.constructor.ConstructorError):
            raise ScenarioError(
                source, [("", f"{problem}{where.replace(' at', ' (at') + ')' if where else ''}")]
            ) from None
        raise ScenarioError(source, [("", f"YAML syntax error{where}: {problem}")]) from None
    except RecursionError:
        raise ScenarioError(source, [("", "YAML nesting too deep")]) from None
    except ValueError as exc:  # a number of thousands of digits (Python's int conversion limit)
        raise ScenarioError(source, [("", f"a value YAML cannot read: {str(exc)[:100]}")]) from None


#: Fields of a sweep file (robustrack.studies.sweep.SweepSpec) that no scenario has: a mapping with one is a sweep file.
SWEEP_ONLY_KEYS = ("axes", "base", "design", "overrides")


def file_kind(data: Any) -> Literal["scenario", "sweep", "gain"] | None:
    """What a parsed robustrack YAML file is: a sweep (it has axes, or a base and no scenario section), a gain
    file of synth-gain, a scenario (only scenario sections), or None (none of these)."""
    if not isinstance(data, dict):
        return None
    keys = set(map(str, data))
    if "robustrack_gain" in keys:
        return "gain"
    if "axes" in keys or (keys & set(SWEEP_ONLY_KEYS) and not keys & set(Scenario.model_fields)):
        return "sweep"
    return "scenario" if keys and keys <= set(Scenario.model_fields) else None


def wrong_kind(data: Any, source: str, want: Literal["scenario", "sweep"]) -> str | None:
    """One line saying that a file given for a ``want`` is another robustrack file, and which command takes it;
    None when it is not a different kind."""
    kind = file_kind(data)
    if kind is None or kind == want:
        return None
    if kind == "sweep":
        return (
            f"this is a sweep file, not a scenario: robustrack sweep {source} runs it "
            "(--point I prints one point's scenario)"
        )
    if kind == "gain":
        return (
            f"this is a gain file of robustrack synth-gain, not a {want}: a scenario takes it as controller.gain_file, "
            f"robustrack plot {source} draws its pole cloud"
        )
    study = isinstance(data.get("uncertainty"), dict)
    takes = "robustrack run, worst-case or sensitivity take it" if study else f"robustrack run {source} runs it"
    return f"this is a scenario file, not a sweep (a sweep file has axes, docs/sweeps.md): {takes}"


def load_scenario(path: str | Path | None) -> Scenario:
    """Load a YAML scenario file (None: the paper's default) or raise :class:`ScenarioError`."""
    if path is None:
        return Scenario()
    path = Path(path)
    data = parse_yaml(read_text(path), str(path))
    other = wrong_kind(data, str(path), "scenario")
    if other is not None:
        raise ScenarioError(str(path), [("", other)])
    return validate_scenario(data, source=str(path), base_dir=path.parent)
