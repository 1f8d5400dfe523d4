"""pipeline/scratch.py: a killed run's scratch folder is removed by the next run; nobody else's."""
from __future__ import annotations

import os
import subprocess
import sys

from pipeline.scratch import PREFIX, clean_stale, make_scratch


def test_only_our_own_folders_of_runs_that_are_gone_are_removed(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = make_scratch(tmp_path)
    (stale / "owner.pid").write_text(str(dead.pid))
    (stale / "auth_token").write_text("secret")
    live = make_scratch(tmp_path)                                  # this process: running
    other = make_scratch(tmp_path)
    (other / "owner.pid").write_text(str(dead.pid))
    os.chown(other, os.getuid() + 1, -1)                           # another user's
    unknown = tmp_path / (PREFIX + "noowner")                      # cannot tell: left alone
    unknown.mkdir()
    unrelated = tmp_path / "something-else"
    unrelated.mkdir()
    (unrelated / "owner.pid").write_text(str(dead.pid))
    assert clean_stale(tmp_path) == [stale]
    assert not stale.exists() and live.is_dir() and other.is_dir() and unknown.is_dir() and unrelated.is_dir()
