"""Compiled per-pixel depth conversions (numba, ``nogil``): imported only where used, so that
importing ``tasks.mapping.tsdf_mesh`` does not import numba."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def depth_to_mm(depth, out):
    """``out`` (uint16) = ``depth`` (float32 metres) in millimetres, rounded half to even, clipped
    to [0, 65535]; NaN and negative depth become 0."""
    h, w = depth.shape
    for y in range(h):
        for x in range(w):
            v = depth[y, x] * np.float32(1000.0)
            if not (v > 0):  # NaN too
                out[y, x] = 0
            elif v >= np.float32(65535.0):
                out[y, x] = 65535
            else:
                out[y, x] = np.uint16(np.rint(v))
