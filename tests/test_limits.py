"""pipeline/limits.py: a mesh's work stops at its time or memory limit, and only that work."""
from __future__ import annotations

import time

import numpy as np
import pytest

from pipeline.limits import MeshMemory, MeshTimeout, mesh_limits


def test_work_past_its_time_stops_and_no_except_exception_swallows_it():
    t0 = time.monotonic()
    with pytest.raises(MeshTimeout, match="timeout: still running after 0.3 s"):
        with mesh_limits(0.3, None):
            while True:
                try:
                    sum(range(10000))
                except Exception:          # what a repairer's own guard would catch
                    pass
    assert 0.3 <= time.monotonic() - t0 < 5
    with mesh_limits(5.0, None):           # the timer is gone after the limit's body
        pass
    time.sleep(0.1)


def test_memory_grown_past_the_limit_stops_the_work_and_nothing_after():
    t0 = time.monotonic()
    with pytest.raises(MeshMemory, match="memory: needed more than 0.0625 GiB"):
        with mesh_limits(None, 2 ** 26):
            held = []
            while True:                           # 8 MiB more every step, touched
                held.append(np.ones(2 ** 20))
                time.sleep(0.001)
    assert time.monotonic() - t0 < 10
    del held
    with mesh_limits(None, 2 ** 26):
        a = np.ones(2 ** 20)                      # well inside the limit
    big = np.ones(2 ** 25)                        # 256 MiB outside it: the watch is gone
    time.sleep(0.1)
    assert a.sum() == 2 ** 20 and big.sum() == 2 ** 25


def test_an_allocation_the_system_refuses_is_mesh_memory():
    with pytest.raises(MeshMemory, match="refused"):
        with mesh_limits(None, 2 ** 30):
            np.empty(2 ** 62, dtype=np.uint8)     # more than any machine: refused at once


def test_a_timeout_dropped_where_it_surfaced_is_raised_again():
    """The first MeshTimeout swallowed (as Python drops one that surfaces in a finalizer or a
    callback from native code): the alarm repeats, and the next one stops the body."""
    from pipeline.limits import RETRY

    dropped = []
    t0 = time.perf_counter()
    with pytest.raises(MeshTimeout):
        with mesh_limits(0.05, None):
            while True:
                try:
                    while True:
                        sum(range(100))
                except MeshTimeout:
                    if dropped:
                        raise
                    dropped.append(time.perf_counter() - t0)
    assert len(dropped) == 1 and 0.05 <= dropped[0] < 0.05 + RETRY
    assert time.perf_counter() - t0 < 0.05 + 3 * RETRY
