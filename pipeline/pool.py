"""Worker processes that may die: `check --workers N`'s pool.

Each worker process takes one job at a time over its own pipe, so the driver always knows
which job a dead worker held: that job alone is tried again on a fresh process (up to
`retries` times) and then given up with a one-line reason, while the other workers go on.  A
worker still busy after `seconds` is killed the same way.  (A standard process pool cannot do
this: one dead worker breaks the whole pool and every job in it.)
"""
from __future__ import annotations

import time
from collections import deque
from multiprocessing import get_context
from multiprocessing.connection import wait


def _serve(conn, fn):
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        conn.send(fn(*job))


class _Slot:
    def __init__(self, ctx, fn):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, fn), daemon=True)
        self.proc.start()
        child.close()
        self.index = None
        self.attempt = 0
        self.started = 0.0

    def stop(self):
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5)
        self.conn.close()


def run_supervised(fn, jobs: list[tuple], workers: int, lost, seconds: float | None = None, retries: int = 1,
                   on_result=None) -> list:
    """fn(*job) for every job, in `workers` processes; the results in job order.  A job whose
    worker died on each of its 1 + `retries` tries, or ran past `seconds` (None: no limit), gets
    `lost(job, reason)` as its result.  `on_result(result)` is called as each one arrives."""
    ctx = get_context("spawn")
    results: list = [None] * len(jobs)
    queue = deque((i, 0) for i in range(len(jobs)))
    slots = [_Slot(ctx, fn) for _ in range(min(workers, len(jobs)))]

    def give(i, r):
        results[i] = r
        if on_result:
            on_result(r)

    try:
        while queue or any(s.index is not None for s in slots):
            for k, s in enumerate(slots):
                if s.index is None and queue:
                    if not s.proc.is_alive():          # died while idle: nothing of its was lost
                        s.stop()
                        slots[k] = s = _Slot(ctx, fn)
                    s.index, s.attempt = queue.popleft()
                    s.started = time.monotonic()
                    try:
                        s.conn.send(jobs[s.index])
                    except OSError:                    # died just now: the wait below sees it
                        pass
            busy = [s for s in slots if s.index is not None]
            wait([s.conn for s in busy] + [s.proc.sentinel for s in busy], timeout=1.0)
            for k, s in enumerate(slots):
                if s.index is None:
                    continue
                reason = None
                if s.conn.poll():
                    try:
                        give(s.index, s.conn.recv())
                        s.index = None
                        continue
                    except (EOFError, OSError):
                        pass
                if not s.proc.is_alive():
                    if s.attempt < retries:
                        queue.appendleft((s.index, s.attempt + 1))
                    else:
                        reason = f"worker lost: its worker process died on each of {s.attempt + 1} tries"
                elif seconds is not None and time.monotonic() - s.started > seconds:
                    reason = f"timeout: still running after {seconds:g} s; its worker was stopped"
                else:
                    continue
                index = s.index
                s.stop()
                slots[k] = _Slot(ctx, fn)
                if reason is not None:
                    give(index, lost(jobs[index], reason))
    finally:
        for s in slots:
            s.stop()
    return results
