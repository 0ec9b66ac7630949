"""Scenario files a command writes (``excite``'s design, ``calibrate``'s setting): claimed, atomic, never
another file.

A file is ours when its first line is the command's header; :func:`check` refuses any other file at the path
before the work, :func:`write` replaces only ours, through a claimed partial file that is fsynced and renamed.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from robustrack.io.outpath import check as check_path
from robustrack.io.outpath import claim


def ours(header: str) -> Callable[[Path], bool]:
    """Whether the file at a path starts with ``header``."""

    def test(path: Path) -> bool:
        with open(path, "rb") as f:
            return f.read(len(header)).decode("utf-8", "replace") == header

    return test


def check(path: Path, header: str, what: str) -> None:
    """Raise :class:`~robustrack.io.outpath.OutputError` unless ``path`` may take a file of ``header``."""
    check_path(path, ours(header), what)


def write(path: Path, header: str, first_line: str, yaml_text: str, what: str) -> None:
    """``header first_line`` then ``yaml_text`` at ``path``, all or nothing."""
    with claim(path, ours(header), what) as c:
        with open(c.partial, "w", encoding="utf-8") as f:
            f.write(f"{header} {first_line}\n{yaml_text}")
            f.flush()
            os.fsync(f.fileno())
        c.commit()
