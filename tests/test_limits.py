"""pipeline/limits.py: a mesh's work stops at its time or memory limit, and only that work."""
from __future__ import annotations

import resource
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


def test_an_allocation_past_the_memory_limit_is_mesh_memory_and_the_limit_goes_after():
    before = resource.getrlimit(resource.RLIMIT_DATA)
    with pytest.raises(MeshMemory, match="memory: needed more than 0.25 GiB"):
        with mesh_limits(None, 2 ** 28):
            np.ones(2 ** 30 // 8)          # 1 GiB
    assert resource.getrlimit(resource.RLIMIT_DATA) == before
    with mesh_limits(None, 2 ** 28):
        a = np.ones(2 ** 24 // 8)          # well inside the limit
    assert a.sum() == 2 ** 21
    np.ones(2 ** 30 // 8)                  # and outside it, the whole machine again
