"""Shared helpers for the tests."""

from __future__ import annotations

import numpy as np
import pytest

from robustrack.config import Scenario


class Collect:
    """A simulation sink that keeps every chunk (tests only; runs are short)."""

    def __init__(self) -> None:
        self.chunks: list[dict[str, np.ndarray]] = []

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        self.chunks.append(chunk)

    def __getitem__(self, name: str) -> np.ndarray:
        return np.concatenate([c[name] for c in self.chunks])


@pytest.fixture
def short_filter() -> Scenario:
    """The paper's both-sensor scenario, 2 s long."""
    return Scenario().with_overrides(simulation={"duration_s": 2.0})
