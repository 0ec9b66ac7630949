"""Array-namespace lookup shared by the pure maths modules.

Every numerical function asks for the namespace of its inputs so that the
same code runs on numpy and on JAX arrays (DEVELOPERS.md, "one maths, two
array backends"). ``array_api_compat.array_namespace`` costs about 2 us a
call; numpy inputs take a fast path.
"""

from __future__ import annotations

from typing import Any

import array_api_compat
import numpy as np

from robustrack.core.trials_last import TrialsLast

__all__ = ["namespace"]


def namespace(*arrays: Any) -> Any:
    """Return the array-API namespace of ``arrays``.

    numpy (>= 2) arrays get numpy itself, whose main namespace follows the
    array API standard for every function used here; this skips the wrapper's
    per-call overhead in the hot loop. A :class:`~robustrack.core.trials_last.TrialsLast`
    among the arguments selects its namespace.
    """
    for a in arrays:
        if type(a) is TrialsLast:
            # Trials stored last (the JAX driver's layout); plain arrays among the arguments broadcast.
            return a.__array_namespace__()
    if type(arrays[0]) is np.ndarray or isinstance(arrays[0], np.generic):
        return np
    return array_api_compat.array_namespace(*(a for a in arrays if not isinstance(a, (float, int))))
