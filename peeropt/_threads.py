"""Host work spread over the cores: numpy's reductions, partitions and conversions and OpenCV's filters release
the GIL, so a thread per core runs them in parallel on per-image data."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

__all__ = ["each_index"]


def each_index(fn, n: int) -> None:
    """`fn(i)` for every i < n, on every core (at most n threads); exceptions propagate."""
    if n <= 1:
        for i in range(n):
            fn(i)
        return
    with ThreadPoolExecutor(max_workers=max(1, min(n, os.cpu_count() or 1))) as pool:
        list(pool.map(fn, range(n)))
