"""What a run costs on each backend, for ``--backend auto``: a pure prediction from numbers, and their record on disk.

:func:`predict` is pure: a run's size, the cost figures of its model and
whether JAX's persistent compilation cache holds its program, in; seconds
on numpy and on JAX, out. The figures start from :data:`DEFAULTS`, measured
on this project's 2-core VM for the paper's arm and the 3-link arm
(docs/performance.md); every run then records what it measured in a small
JSON file beside JAX's compilation cache (:func:`record`), per model (the
program's static structure), so that the next choice uses this machine's
own figures: its per-step speed on each backend, and for JAX the
compilation of that model (a cold cache) or its load (a warm one). Whether
the cache holds a program is known from the cache file its compilation
wrote (:func:`in_cache`): deleting JAX's cache folder forgets it too.
Nothing here imports JAX.
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import hashlib
import importlib.metadata
import json
import math
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = [
    "DEFAULTS",
    "Costs",
    "Measured",
    "block_size",
    "in_cache",
    "measured",
    "model_key",
    "padded_trials",
    "per_device",
    "predict",
    "program_key",
    "read",
    "record",
]

RECORD_NAME = "robustrack_backend_costs.json"
#: The record's name for a program JAX loaded from its cache whose file the record never saw written (a cache
#: filled by an earlier robustrack).
LOADED = "loaded"
#: Trials per device per block on an XLA CPU (robustrack.sim.backend_jax pads to these shapes). Blocks from 448
#: to 2064 per device ran at the same speed per trial-step (docs/performance.md); smaller blocks waste less on
#: the last one's padding, and 500 divides the round trial counts users ask for.
BLOCK_PER_DEVICE = 500
#: Trials per device whose rows of float64 are a multiple of 4 KB: they alias in the CPU's L1 cache.
ALIASING = 512
#: The compiled shapes per device: a decimal series (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8 x 10^k).
SHAPES = tuple(sorted({math.ceil(m * 10**k) for k in range(7) for m in (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8)}))
#: Measurements kept per model and backend (the newest); a few trial counts are enough to scale from.
KEEP = 8


@dataclasses.dataclass(frozen=True)
class Costs:
    """Cost figures of one model [s]: per step ``max(floor, trials x per trial-step)`` on each backend, and JAX's
    one-off start-up (import, runtime) plus the program's compilation (cold cache) or load (warm)."""

    numpy_step_floor_s: float
    numpy_trial_step_s: float
    jax_step_floor_s: float
    jax_trial_step_s: float  # per padded trial (padded_trials)
    jax_startup_s: float
    jax_compile_s: float  # the program compiled: the persistent cache does not hold it
    jax_load_s: float  # the program read from the persistent cache (tracing included)


#: Measured on the 2-core VM, quiet hours (docs/performance.md). "paper": the paper's closed-form 2-link arm;
#: "chain": an ``arm`` section (measured with 3 links; other link counts start from these until measured).
DEFAULTS = {
    "paper": Costs(650e-6, 10e-6, 50e-6, 3e-6, 2.0, 8.0, 0.5),
    "chain": Costs(3.4e-3, 150e-6, 100e-6, 25e-6, 2.0, 35.0, 3.5),
}


@dataclasses.dataclass(frozen=True)
class Measured:
    """This machine's record for one model: (trials, seconds per step) per backend, and JAX's one-offs [s]."""

    numpy: tuple[tuple[int, float], ...] = ()
    jax: tuple[tuple[int, float], ...] = ()
    jax_startup_s: float | None = None
    jax_compile_s: float | None = None
    jax_load_s: float | None = None


def per_device(n: int) -> int:
    """``n`` trials per device rounded up to a compiled shape of :data:`SHAPES`.

    Few shapes (ten per decade), so a new trial count seldom means a new compilation; at most 25 %
    padding; and the round counts users run (10, 100, 1000 trials on two devices) fit exactly. No shape
    is a multiple of 512 (one would be moved up by 16): with the trials last, each component of the state
    is a row of ``n`` float64, and rows 4 KB apart map to the same sets of the L1 cache; 512 and 1024 trials
    per device ran 30 % slower per trial-step than 500 or 528 (docs/performance.md).
    """
    i = bisect.bisect_left(SHAPES, n)
    size = SHAPES[i] if i < len(SHAPES) else -(-n // 10**6) * 10**6
    return size + 16 if size % ALIASING == 0 else size


def block_size(trials: int, devices: int, cap: int = BLOCK_PER_DEVICE) -> int:
    """Trials per block on JAX: per device :func:`per_device` of its share of the fewest blocks of at most ``cap``
    per device, at most ``cap``, times the devices (1500 trials on 2 devices: 2 blocks of 800, not of 1000)."""
    blocks = -(-trials // (cap * devices))
    return min(per_device(-(-trials // (blocks * devices))), cap) * devices


def padded_trials(trials: int, devices: int, cap: int = BLOCK_PER_DEVICE) -> int:
    """Trials JAX computes for ``trials``: whole blocks of :func:`block_size` (padding trials are dropped)."""
    B = block_size(trials, devices, cap)
    return -(-trials // B) * B


def _factor(model: Callable[[int], float], measured: tuple[tuple[int, float], ...], trials: int) -> float | None:
    """Measured over ``model`` at the measured trial count nearest ``trials`` (in log), None with no measurement."""
    if not measured:
        return None
    t0, s0 = min(measured, key=lambda m: abs(math.log(m[0]) - math.log(trials)))
    return min(max(s0 / model(t0), 0.05), 20.0)


def predict(
    steps: int, trials: int, devices: int, costs: Costs, cached: bool, measured: Measured | None = None
) -> tuple[float, float]:
    """Seconds on numpy and on JAX (its one-offs included) for ``steps`` x ``trials``; pure.

    ``cached``: JAX's persistent cache holds this run's program (its load, not its compilation, is paid).
    ``measured`` (this machine's figures for the model) overrides ``costs`` where it has them: a backend's
    time per step is its model's scaled by measured/model at the nearest trial count; a backend not yet
    measured takes the other's factor (the machine's speed against the project's VM's, a loaded hour
    included), so the two are never compared at two different speeds.
    """
    c, m = costs, measured or Measured()

    def numpy_step(t: int) -> float:
        return max(c.numpy_step_floor_s, t * c.numpy_trial_step_s)

    def jax_step(t: int) -> float:
        return max(c.jax_step_floor_s, padded_trials(t, devices) * c.jax_trial_step_s)

    f_numpy, f_jax = _factor(numpy_step, m.numpy, trials), _factor(jax_step, m.jax, trials)
    f_numpy, f_jax = (f_numpy or f_jax or 1.0), (f_jax or f_numpy or 1.0)
    startup = m.jax_startup_s if m.jax_startup_s is not None else c.jax_startup_s
    if cached:
        once = m.jax_load_s if m.jax_load_s is not None else c.jax_load_s
    else:
        once = m.jax_compile_s if m.jax_compile_s is not None else c.jax_compile_s
    return steps * numpy_step(trials) * f_numpy, startup + once + steps * jax_step(trials) * f_jax


def model_key(static: Any) -> str:
    """A short stable name of a program's static structure (``repr`` of robustrack.sim.backend_jax's static fields)."""
    text = re.sub(r" at 0x[0-9a-fA-F]+", "", repr(static))  # functions print their address
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def _versions() -> str:
    out = []
    for name in ("jax", "jaxlib"):
        try:
            out.append(f"{name}={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            out.append(f"{name}=none")
    return ",".join(out)


def program_key(model: str, trials: int, devices: int) -> str:
    """What JAX's compiled chunk program depends on beyond the model: its padded trials, the devices, versions,
    and the primitive forms asked for (ROBUSTRACK_PRIMITIVES).

    Not XLA_FLAGS: robustrack adds to it when JAX starts, so it differs between the choice and the record; a
    flag of the user's that changes the program makes the guess 'cached' wrong for one run (JAX compiles).
    """
    forms = os.environ.get("ROBUSTRACK_PRIMITIVES", "")
    return f"{model}|T{padded_trials(trials, devices)}|D{devices}|{_versions()}|{forms}"


def read(folder: Path) -> dict[str, Any]:
    """The record in ``folder`` (empty when missing, unreadable or of another layout)."""
    try:
        data = json.loads((Path(folder) / RECORD_NAME).read_text())
    except (OSError, ValueError):
        return {"models": {}, "programs": {}}
    if not isinstance(data, dict) or data.get("version") != 1:
        return {"models": {}, "programs": {}}
    data.setdefault("models", {})
    data.setdefault("programs", {})
    return data


def measured(data: dict[str, Any], model: str) -> Measured:
    """The record's figures for ``model`` as a :class:`Measured`."""
    m = data["models"].get(model, {})
    try:
        return Measured(
            numpy=tuple((int(t), float(s)) for t, s in m.get("numpy", []) if t > 0 and s > 0),
            jax=tuple((int(t), float(s)) for t, s in m.get("jax", []) if t > 0 and s > 0),
            jax_startup_s=m.get("jax_startup_s"),
            jax_compile_s=m.get("jax_compile_s"),
            jax_load_s=m.get("jax_load_s"),
        )
    except (TypeError, ValueError):
        return Measured()


def in_cache(data: dict[str, Any], folder: Path, program: str) -> bool:
    """Whether JAX's persistent cache in ``folder`` holds ``program``: the file its compilation wrote still exists."""
    name = data["programs"].get(program)
    if name == LOADED:  # loaded before, from a file the record never saw written: any chunk program will do
        with contextlib.suppress(OSError):
            return any(n.startswith("jit_run_chunk") for n in os.listdir(folder))
        return False
    return isinstance(name, str) and "/" not in name and (Path(folder) / name).is_file()


def record(
    folder: Path,
    model: str,
    backend: str,
    trials: int,
    step_s: float | None,
    jax_once: dict[str, Any] | None = None,
) -> None:
    """Add one run's measurements to the record in ``folder`` (best effort: a failure to write is ignored).

    ``step_s``: seconds per step of the run, one-offs excluded (None: not measured). ``jax_once``:
    ``startup_s`` (None: not a new process's), ``compile_s``, ``cold`` (a new cache file was written),
    ``cache_file`` and ``program`` for a JAX run that compiled or loaded its program (none when it reused one
    compiled earlier in the process).
    """
    folder = Path(folder)
    with contextlib.suppress(OSError):
        folder.mkdir(parents=True, exist_ok=True)
        data = read(folder)
        data["version"] = 1
        m = data["models"].setdefault(model, {})
        if step_s is not None:
            points = [p for p in m.get(backend, []) if p[0] != trials] + [[trials, step_s]]
            m[backend] = points[-KEEP:]
        if jax_once is not None:
            if jax_once.get("startup_s") is not None:
                m["jax_startup_s"] = jax_once["startup_s"]
            m["jax_compile_s" if jax_once["cold"] else "jax_load_s"] = jax_once["compile_s"]
            if jax_once.get("cache_file"):
                data["programs"][jax_once["program"]] = jax_once["cache_file"]
            elif not jax_once["cold"] and jax_once["program"] not in data["programs"]:
                data["programs"][jax_once["program"]] = LOADED
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".costs-", suffix=".json")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(data, f, indent=1)
            os.replace(tmp, folder / RECORD_NAME)  # a concurrent run's record is replaced whole, never mixed
        finally:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
