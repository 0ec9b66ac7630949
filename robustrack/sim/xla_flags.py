"""Which XLA flags the installed jaxlib knows, found without starting XLA.

XLA reads ``XLA_FLAGS`` once, when JAX starts its first backend, and aborts
the process on a flag it does not know ("Unknown flag in XLA_FLAGS"). Flags
come and go between jaxlib releases (``--xla_cpu_experimental_ynn_fusion_type``
is recent), so ``robustrack.sim.backend_jax.setup`` sets a flag only when this
module says the installed jaxlib knows it.

How: XLA registers each flag under its name, a NUL-terminated string
literal in the shared library that holds XLA (``jaxlib/libjax_common.so`` in
jaxlib 0.10, ``xla_extension.so`` in older releases; GPU plugins carry their
own copy). The libraries searched are every ``.so`` under jaxlib and the
installed JAX GPU plugins that contain the ``XLA_FLAGS`` literal (the ones
that parse it); a flag counts as known when each of them contains
``\\0name\\0``. A memory-mapped search of the 350 MB library takes about
0.15 s a name with a warm page cache; the answers are cached in a JSON file
per jaxlib version and library size and time. Both delimiters are required,
so a name that only appears inside a longer string (help text, a longer flag)
does not count: a miss only costs the flag's speed-up, a false hit would abort.

When no such library is found (a jaxlib laid out differently), each flag is
tried once in a subprocess (``import jax; jax.devices()`` with only that
flag set, about 1.2 s) and the exit code cached the same way.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import logging
import mmap
import os
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

__all__ = ["known", "libraries"]

log = logging.getLogger(__name__)

#: Packages beside jaxlib that load their own copy of XLA (and parse XLA_FLAGS themselves).
PLUGIN_GLOBS = ("jax_plugins", "jax_cuda*_plugin", "jax_cuda*_pjrt", "jax_rocm*_plugin", "jax_rocm*_pjrt")
_PARSER_MARK = b"\0XLA_FLAGS\0"


def _jaxlib_dir() -> Path | None:
    spec = importlib.util.find_spec("jaxlib")  # finds the package without importing it
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations)))


def _contains(path: Path, needles: Iterable[bytes]) -> dict[bytes, bool]:
    """Whether each of ``needles`` occurs in the file at ``path`` (memory-mapped, not read into memory)."""
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        return {n: mm.find(n) >= 0 for n in needles}


def _candidates() -> list[Path]:
    """Shared libraries under jaxlib and the JAX GPU plugins large enough to hold XLA (found by stat only)."""
    root = _jaxlib_dir()
    if root is None:
        return []
    dirs = [root, *(p for g in PLUGIN_GLOBS for p in root.parent.glob(g) if p.is_dir())]
    # Python extension stubs of a few kB only load the real library.
    return [so for d in dirs for so in sorted(d.rglob("*.so")) if so.stat().st_size > 1 << 20]


def libraries() -> list[Path]:
    """The shared libraries of the installed jaxlib (and JAX GPU plugins) that parse ``XLA_FLAGS``."""
    return [so for so in _candidates() if _contains(so, [_PARSER_MARK])[_PARSER_MARK]]


def _cache_key(candidates: list[Path]) -> str:
    try:
        version = importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    parts = [f"jaxlib {version}", *(f"{p} {p.stat().st_size} {p.stat().st_mtime_ns}" for p in candidates)]
    return "; ".join(parts)


def _read_cache(path: Path | None, key: str) -> dict:
    if path is None:
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) and data.get("key") == key else {}


def _write_cache(path: Path, data: dict) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
        os.replace(tmp, path)  # atomic: concurrent workers never read half a file
    except OSError as exc:  # a read-only cache only costs the next run the search again
        log.debug("could not write the XLA flag cache %s: %s", path, exc)


def probe(name: str, value: str) -> bool:
    """Whether a fresh process starts JAX's CPU backend with only ``--name=value`` in ``XLA_FLAGS``."""
    env = {**os.environ, "XLA_FLAGS": f"--{name}={value}", "JAX_PLATFORMS": "cpu"}
    cmd = [sys.executable, "-c", "import jax; jax.devices()"]
    try:
        return subprocess.run(cmd, env=env, capture_output=True, timeout=300).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def known(flags: dict[str, str], cache_file: Path | None) -> dict[str, bool]:
    """For each flag name (without ``--``) whether the installed jaxlib knows it; values are for the probe.

    ``cache_file``: where answers are kept between processes (None: not kept). A cached answer is used while
    jaxlib's version and its libraries' sizes and modification times are unchanged.
    """
    key = _cache_key(_candidates())
    data = _read_cache(cache_file, key)
    if "parsers" not in data:
        data = {"key": key, "parsers": [str(p) for p in libraries()], "flags": {}}
    answers: dict[str, bool] = dict(data["flags"])
    todo = [n for n in flags if n not in answers]
    if todo:
        parsers = [Path(p) for p in data["parsers"]]
        if parsers:
            hits = [_contains(p, [f"\0{n}\0".encode() for n in todo]) for p in parsers]
            answers.update({n: all(h[f"\0{n}\0".encode()] for h in hits) for n in todo})
        else:
            log.debug("no jaxlib library with an XLA_FLAGS parser found: probing %s in subprocesses", todo)
            answers.update({n: probe(n, flags[n]) for n in todo})
        if cache_file is not None:
            _write_cache(cache_file, {**data, "flags": answers})
    return {n: answers[n] for n in flags}
