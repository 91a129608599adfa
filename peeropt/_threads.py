"""Host work spread over the cores: numpy's reductions, partitions and conversions and OpenCV's filters release
the GIL, so a thread per core runs them in parallel on per-image data.

One pool of worker threads serves every call, started on first use: a pool per call started and joined a thread
per core each time (118 thread starts in one warm autofocus on a 16-core host, 0.07 s of its 0.37 s).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

__all__ = ["each_index"]

_POOL: ThreadPoolExecutor | None = None
_LOCK = threading.Lock()
_WORKER = threading.local()


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1), thread_name_prefix="peeropt",
                                       initializer=_mark_worker)
        return _POOL


def _mark_worker() -> None:
    _WORKER.active = True


def _forget_pool() -> None:
    # A forked child has none of the parent's threads: it starts its own pool when it needs one.
    global _POOL, _LOCK
    _POOL, _LOCK = None, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def each_index(fn, n: int) -> None:
    """`fn(i)` for every i < n, on every core; exceptions propagate. Called from inside such an `fn` (a
    worker of the shared pool), it runs serially, so that nested calls cannot wait on their own workers."""
    if n <= 1 or getattr(_WORKER, "active", False) or (os.cpu_count() or 1) == 1:
        for i in range(n):
            fn(i)
        return
    list(_pool().map(fn, range(n)))
