"""A time and memory limit for one mesh of a batch (ours; `BatchConfig.mesh_seconds`,
`mesh_memory_gb`).

Inside the limit the work runs as usual; past it the mesh's work stops with `MeshTimeout` or
`MeshMemory`, which the batch records as `error: timeout` / `error: memory` before going on with
the next mesh.

- Time: an interval timer (SIGALRM) raises `MeshTimeout` in the main thread, between two Python
  steps.  The exception derives from BaseException so that no `except Exception` on the way
  swallows it.  A single numpy call that runs long delays it; the driver's hard limit (it kills
  the worker process) covers that.
- Memory: the process's data segment (RLIMIT_DATA: the heap and every private anonymous map,
  which is where numpy and torch allocate) may grow by at most the limit, so an allocation past
  it fails with MemoryError, which is raised as `MeshMemory`.  Both limits are restored after.
"""
from __future__ import annotations

import contextlib
import resource
import signal
import threading


class MeshTimeout(BaseException):
    """The mesh ran past its time limit."""


class MeshMemory(BaseException):
    """The mesh needed more memory than its limit."""


def _data_segment_bytes() -> int:
    """This process's data segment now (VmData), in bytes; 0 where /proc does not tell."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmData:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _is_out_of_memory(exc: BaseException) -> bool:
    if isinstance(exc, MemoryError):
        return True
    # torch's CPU allocator reports a failed allocation as a RuntimeError
    return isinstance(exc, RuntimeError) and "can't allocate memory" in str(exc)


@contextlib.contextmanager
def mesh_limits(seconds: float | None, memory_bytes: int | None):
    """Run the body under a time limit (seconds; None or <= 0: none) and a memory limit (bytes
    the data segment may grow by; None or <= 0: none)."""
    timer = bool(seconds and seconds > 0) and threading.current_thread() is threading.main_thread()
    old_handler = old_data = None
    if timer:
        def _expired(signum, frame):
            raise MeshTimeout(f"timeout: still running after {seconds:g} s (BatchConfig.mesh_seconds)")
        old_handler = signal.signal(signal.SIGALRM, _expired)
        signal.setitimer(signal.ITIMER_REAL, float(seconds))
    if memory_bytes and memory_bytes > 0:
        old_data = resource.getrlimit(resource.RLIMIT_DATA)
        base = _data_segment_bytes()
        soft = base + int(memory_bytes)
        if old_data[1] != resource.RLIM_INFINITY:
            soft = min(soft, old_data[1])
        if base:
            resource.setrlimit(resource.RLIMIT_DATA, (soft, old_data[1]))
        else:
            old_data = None
    try:
        yield
    except BaseException as exc:
        if memory_bytes and memory_bytes > 0 and _is_out_of_memory(exc):
            raise MeshMemory(f"memory: needed more than {memory_bytes / 2 ** 30:.3g} GiB "
                             f"(BatchConfig.mesh_memory_gb)") from None
        raise
    finally:
        if timer:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old_handler)
        if old_data is not None:
            resource.setrlimit(resource.RLIMIT_DATA, old_data)
