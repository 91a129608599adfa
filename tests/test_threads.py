"""`_threads.each_index`: every index once, errors raised in the caller, nested calls, one pool for all calls."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

from peeropt import _threads


def test_every_index_runs_once_and_results_land_where_they_belong():
    out = np.zeros(37, np.int64)
    seen = []

    def fn(i):
        out[i] += i * i
        seen.append(i)

    _threads.each_index(fn, 37)
    np.testing.assert_array_equal(out, np.arange(37) ** 2)
    assert sorted(seen) == list(range(37))
    _threads.each_index(fn, 0)  # nothing to do
    assert len(seen) == 37


def test_an_error_in_a_worker_reaches_the_caller():
    def fn(i):
        if i == 5:
            raise ValueError("image 5 is broken")

    with pytest.raises(ValueError, match="image 5 is broken"):
        _threads.each_index(fn, 9)


def test_nested_calls_run_serially_inside_a_worker_and_finish():
    out = np.zeros((6, 5), np.int64)

    def outer(i):
        def inner(j):
            out[i, j] = i * 10 + j

        _threads.each_index(inner, 5)

    _threads.each_index(outer, 6)  # would deadlock if inner calls waited on a full pool of outer calls
    np.testing.assert_array_equal(out, np.arange(6)[:, None] * 10 + np.arange(5)[None, :])


def test_calls_reuse_one_pool_of_at_most_a_thread_per_core():
    """A pool per call would start a thread per core each time (0.07 s of a warm 0.37 s autofocus)."""
    pool = _threads._pool()
    started = []
    for _ in range(20):
        _threads.each_index(lambda i: started.append(threading.get_ident()), 16)
    workers = [t for t in threading.enumerate() if t.name.startswith("peeropt")]
    assert 1 <= len(workers) <= (os.cpu_count() or 1)
    assert set(started) <= {t.ident for t in workers} | {threading.get_ident()}
    assert _threads._pool() is pool
