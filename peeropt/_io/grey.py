"""`channel_mean`: the grey value (float32 mean over the channels) of stored images, fast and exact."""

from __future__ import annotations

import numpy as np

__all__ = ["channel_mean"]

# numpy reduces fewer than 8 values in order (its pairwise summation starts at 8), so below this the running sum
# here adds in numpy's order and the result is bitwise numpy's.
_SEQUENTIAL = 8


def channel_mean(x) -> np.ndarray:
    """(...) float32 mean over the last axis of `x` (..., C), bitwise equal to `x.mean(axis=-1,
    dtype=np.float32)`: each value cast to float32, summed in float32 in channel order, divided by C.

    numpy's reduction over a short last axis walks every pixel's few channels one at a time (25 ms for a
    1080 x 1080 RGB uint8 image on one core); adding whole channel planes is about 10 x faster and gives the
    same sums. Inputs with 8 or more channels go to numpy (its pairwise summation then orders the adds
    differently)."""
    x = np.asarray(x)
    c = x.shape[-1]
    if c >= _SEQUENTIAL:
        return x.mean(axis=-1, dtype=np.float32)
    acc = x[..., 0].astype(np.float32)
    for k in range(1, c):
        np.add(acc, x[..., k], out=acc, dtype=np.float32)
    if c > 1:
        np.divide(acc, np.float32(c), out=acc)
    return acc
