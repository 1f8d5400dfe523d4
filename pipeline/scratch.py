"""The embedded Ray's scratch folders: one per run, in the system's temp folder, holding Ray's
session files and the run's auth token.

A run stopped by SIGKILL cannot remove its own, so each folder names the process that made it
(`owner.pid`) and the next run removes every folder of ours whose process is gone: only folders
with our prefix, owned by this user, whose owner is not running.  Another user's, or one of a
run still going, is never touched.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

PREFIX = "meshfim-ray-"


def make_scratch(root: Path | None = None) -> Path:
    folder = Path(tempfile.mkdtemp(prefix=PREFIX, dir=root))
    (folder / "owner.pid").write_text(str(os.getpid()))
    return folder


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:       # someone else's process: running
        return True
    return True


def clean_stale(root: Path | None = None) -> list[Path]:
    """Remove the scratch folders of our runs that are no longer running; returns them."""
    root = Path(root or tempfile.gettempdir())
    removed = []
    uid = os.getuid()
    for folder in root.glob(PREFIX + "*"):
        try:
            if folder.is_symlink() or not folder.is_dir() or folder.stat().st_uid != uid:
                continue
            pid = int((folder / "owner.pid").read_text().strip())
        except (OSError, ValueError):
            continue              # not one we can tell is ours and stale: leave it
        if pid != os.getpid() and not _running(pid):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed
