"""A time and memory limit for one mesh of a batch (ours; `BatchConfig.mesh_seconds`,
`mesh_memory_gb`).

Inside the limit the work runs as usual; past it the mesh's work stops with `MeshTimeout` or
`MeshMemory`, which the batch records as `error: timeout` / `error: memory` before going on with
the next mesh.

- Time: an interval timer (SIGALRM) raises `MeshTimeout` in the main thread, between two Python
  steps.  The exception derives from BaseException so that no `except Exception` on the way
  swallows it; past the limit the alarm repeats every RETRY seconds, since Python reports and
  drops an exception that surfaces inside a finalizer or a callback from native code (on the
  first mesh of a process, with its imports and the renderer's first objects, a limit of 0.05 s
  went unnoticed that way).  A single numpy call that runs long delays it; the driver's hard
  limit (it kills the worker process) covers that.
- Memory: a watchdog thread reads the process's resident memory every few milliseconds and,
  once it has grown by more than the limit since the mesh began, raises `MeshMemory` in the
  main thread the same way (SIGUSR1).  A MemoryError on the way (an allocation the system
  refuses) is `MeshMemory` too.  A hard cap on the address space (RLIMIT_DATA) was tried and
  not kept: the renderer's and Embree's native code crash on a refused allocation instead of
  reporting it, which would take an in-process batch down with the mesh.
Both the timer and the watchdog are gone when the body ends.
"""
from __future__ import annotations

import contextlib
import resource
import signal
import threading

from polymesh.mesh import first_line


class MeshTimeout(BaseException):
    """The mesh ran past its time limit."""


class MeshMemory(BaseException):
    """The mesh needed more memory than its limit."""


def resident_bytes() -> int:
    """This process's resident memory now, in bytes; 0 where /proc does not tell."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * PAGE
    except (OSError, ValueError, IndexError):
        return 0


PAGE = resource.getpagesize()
WATCH_EVERY = 0.02       # seconds between two looks at the resident memory
RETRY = 0.1              # seconds between two signals once a limit is past (one may be dropped)


@contextlib.contextmanager
def mesh_limits(seconds: float | None, memory_bytes: int | None):
    """Run the body under a time limit (seconds; None or <= 0: none) and a memory limit (bytes
    the resident memory may grow by; None or <= 0: none).  Only in the main thread (signals
    reach no other); elsewhere the body runs without limits."""
    main = threading.current_thread() is threading.main_thread()
    timer = main and bool(seconds and seconds > 0)
    watch = main and bool(memory_bytes and memory_bytes > 0)
    old_alarm = old_usr1 = watcher = None
    stop = threading.Event()
    armed = [True]              # a signal already on its way when the body ends raises nothing
    if timer:
        def _expired(signum, frame):
            if armed[0]:
                raise MeshTimeout(f"timeout: still running after {seconds:g} s (BatchConfig.mesh_seconds)")
        old_alarm = signal.signal(signal.SIGALRM, _expired)
        signal.setitimer(signal.ITIMER_REAL, float(seconds), RETRY)
    if watch:
        message = (f"memory: needed more than {memory_bytes / 2 ** 30:.3g} GiB "
                   f"(BatchConfig.mesh_memory_gb)")

        def _over(signum, frame):
            if armed[0]:
                raise MeshMemory(message)
        old_usr1 = signal.signal(signal.SIGUSR1, _over)
        base = resident_bytes()
        main_id = threading.main_thread().ident

        def _watch():
            while not stop.wait(WATCH_EVERY):
                if resident_bytes() - base > memory_bytes and not stop.is_set():
                    while not stop.is_set():          # again, until the body has stopped
                        signal.pthread_kill(main_id, signal.SIGUSR1)
                        stop.wait(RETRY)
                    return
        watcher = threading.Thread(target=_watch, name="meshfim-memory-watch", daemon=True)
        watcher.start()
    try:
        yield
    except MemoryError:
        raise MeshMemory(f"memory: an allocation was refused (BatchConfig.mesh_memory_gb "
                         f"{(memory_bytes or 0) / 2 ** 30:.3g} GiB)") from None
    except RuntimeError as exc:
        if "can't allocate memory" in str(exc):   # torch's CPU allocator says it so
            raise MeshMemory(f"memory: an allocation was refused: {first_line(exc)}") from None
        raise
    finally:
        armed[0] = False
        stop.set()
        if watcher is not None:
            watcher.join()
        if timer:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old_alarm)
        if watch:
            signal.signal(signal.SIGUSR1, old_usr1)
