"""Array-namespace lookup shared by the pure maths modules.

Every numerical function asks for the namespace of its inputs so that the
same code runs on numpy and on JAX arrays (DEVELOPERS.md, "one maths, two
array backends"). ``array_api_compat.array_namespace`` costs about 2 us a
call; numpy inputs take a fast path to the same namespace object.
"""

from __future__ import annotations

from typing import Any

import array_api_compat
import array_api_compat.numpy as _np_xp
import numpy as np

__all__ = ["namespace"]


def namespace(*arrays: Any) -> Any:
    """Return the array-API namespace of ``arrays`` (numpy fast path)."""
    if all(isinstance(a, (np.ndarray, float, int, np.generic)) for a in arrays):
        return _np_xp
    return array_api_compat.array_namespace(*(a for a in arrays if not isinstance(a, (float, int))))
