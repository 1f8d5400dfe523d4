"""pipeline/pool.py: a worker process that dies loses only its own job, retried once."""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from pipeline.pool import run_supervised


def _work(name: str, marker: str):
    """'die': the process kills itself every time; 'once': only the first time (a marker file
    tells); 'hang': never returns; anything else: answers."""
    if name == "die" or (name == "once" and not Path(marker).exists()):
        Path(marker).touch()
        os.kill(os.getpid(), signal.SIGKILL)
    if name == "hang":
        time.sleep(3600)
    return f"{name} from {os.getpid()}"


def test_a_dead_worker_loses_only_its_own_job_and_it_is_retried_once(tmp_path):
    names = ["a", "die", "b", "once", "c", "d"]
    jobs = [(n, str(tmp_path / f"{n}.seen")) for n in names]
    seen = []
    got = run_supervised(_work, jobs, 2, lambda job, why: f"LOST {job[0]}: {why}", on_result=seen.append)
    assert [g.split(" ")[0] for g in got] == ["a", "LOST", "b", "once", "c", "d"]
    assert got[1] == "LOST die: worker lost: its worker process died on each of 2 tries"
    assert sorted(seen) == sorted(got)                      # every result reported as it came
    assert len({g.split()[-1] for g in got if not g.startswith("LOST")}) >= 2   # fresh processes took over


def test_a_job_past_its_time_is_stopped_and_the_rest_go_on(tmp_path):
    jobs = [(n, str(tmp_path / n)) for n in ["hang", "a", "b"]]
    t0 = time.monotonic()
    got = run_supervised(_work, jobs, 2, lambda job, why: why, seconds=2.0)
    assert got[0].startswith("timeout: still running after 2 s")
    assert got[1].startswith("a from") and got[2].startswith("b from")
    assert time.monotonic() - t0 < 60
