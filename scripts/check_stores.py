"""CI's check of sweep stores with plain xarray (no robustrack import): layout, status, numpy against JAX.

    python scripts/check_stores.py TINY_NUMPY.zarr TINY_JAX.zarr NOISE.zarr

TINY_*: the 2 x 2 grid of .ci/run, 4 trials per point, on numpy and on JAX;
NOISE: configs/sweeps/noise.yaml. Exits non-zero with the failed check.
"""

from __future__ import annotations

import sys

import numpy as np
import xarray as xr


def main(tiny: str, tiny_jax: str, noise: str) -> None:
    a, j, n = xr.open_zarr(tiny), xr.open_zarr(tiny_jax), xr.open_zarr(noise)
    assert dict(a.sizes) == {"point": 4, "trial": 4, "param": 5}, dict(a.sizes)
    assert (a.point_status.values == 1).all() and (j.point_status.values == 1).all(), "a point not done"
    # The same trials on both backends: equal to float64 rounding of two compilers.
    np.testing.assert_allclose(a.tracking_error_final_m, j.tracking_error_final_m, rtol=1e-6)
    assert n.sizes["point"] == 15 and {"noise_scale", "sensor_group"} <= set(n.coords), dict(n.sizes)
    assert (n.point_status.values == 1).all(), n.point_message.values
    assert n.tracking_error_final_m.attrs["units"] == "m" and "sweep_yaml" in n.attrs
    print("sweep stores OK")


if __name__ == "__main__":
    main(*sys.argv[1:4])
