"""Scenario files a command writes (``excite``'s design, ``calibrate``'s setting): claimed before the work,
atomic, never another file.

A file is ours when its first line is the command's header. :func:`claim` refuses any other file at the path
and locks its partial file before the work starts (so an unwritable path, or another run writing it, is found
before any simulation); :func:`write` fills the partial, fsyncs it and renames it over the path. Leaving the
claim's ``with`` block without writing removes the partial.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from robustrack.io import outpath


def ours(header: str) -> Callable[[Path], bool]:
    """Whether the file at a path starts with ``header``."""

    def test(path: Path) -> bool:
        with open(path, "rb") as f:
            return f.read(len(header)).decode("utf-8", "replace") == header

    return test


def claim(path: Path, header: str, what: str) -> outpath.Claim:
    """Lock ``path``'s partial file for a file of ``header``; raise :class:`~robustrack.io.outpath.OutputError`."""
    return outpath.claim(path, ours(header), what)


def write(claimed: outpath.Claim, header: str, first_line: str, yaml_text: str) -> None:
    """``header first_line`` then ``yaml_text`` at the claimed path, all or nothing."""
    with open(claimed.partial, "w", encoding="utf-8") as f:
        f.write(f"{header} {first_line}\n{yaml_text}")
        f.flush()
        os.fsync(f.fileno())
    claimed.commit()
