"""Per-trial random generators: trial ``k`` of a run with seed ``s`` draws from ``SeedSequence(s + k)``.

Its two children are the trial's noise stream and its truth stream, so a trial's noise does not depend on
how many trials run beside it, nor on whether its truth is drawn (docs/architecture.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["seed_rngs", "trial_rngs"]


def trial_rngs(seed: int, trials: int) -> tuple[list[np.random.Generator], list[np.random.Generator]]:
    """Per-trial (noise, truth) generators from ``SeedSequence(seed + k)``, k = 0 .. trials - 1."""
    return seed_rngs(range(seed, seed + trials))


def seed_rngs(seeds: Sequence[int]) -> tuple[list[np.random.Generator], list[np.random.Generator]]:
    """(noise, truth) generators of trials with the given seeds: ``SeedSequence(seed).spawn(2)``.

    The sensors draw from their own grandchildren of the noise child (:func:`robustrack.sim.simulate.sensor_rngs`),
    not from it.
    """
    noise, truth = [], []
    for seed in seeds:
        n_ss, t_ss = np.random.SeedSequence(seed).spawn(2)
        noise.append(np.random.default_rng(n_ss))
        truth.append(np.random.default_rng(t_ss))
    return noise, truth
