"""What a run may write: never an input or a reference, nor anything inside their folders;
and an output place that cannot be written is one line before any work, not a traceback
after it."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _inode(path: Path):
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_dev, st.st_ino


def refuse_overlap(out: Path, files: list[Path], folders: list[Path | None], written: list[str]) -> None:
    """ValueError (one line) when OUT/<w> for any `w` of `written` (paths relative to OUT),
    symlinks resolved, would be one of `files` (the inputs and references, or a hard link to
    one) or lie inside one of `folders` (the input and reference folders), or when OUT itself
    lies inside one of them."""
    out = Path(out)
    real_files = {Path(f).resolve() for f in files}
    inodes = {i for i in map(_inode, files) if i is not None}
    real_dirs = [Path(d).resolve() for d in folders if d is not None]

    def inside(p: Path) -> Path | None:
        for d in real_dirs:
            if p == d or d in p.parents:
                return d
        return None

    real_out = out.resolve()
    d = inside(real_out)
    if d is not None:
        raise ValueError(f"OUT {out} lies inside {d}, an input or reference folder (they are never written)")
    for w in written:
        p = out / w
        real = p.resolve()
        if real in real_files or (p.exists() and _inode(p) in inodes):
            raise ValueError(f"OUT would overwrite an input or a reference: {p} is {real}")
        d = inside(real)
        if d is not None:
            raise ValueError(f"OUT would write into an input or reference folder: {p} lies in {d}")


def check_writable(path: Path, folder: bool = True) -> None:
    """ValueError (one line) unless `path` (a folder when `folder`, else a file to be written)
    can be created and written: its folder is made if missing, and a probe file is written
    there and removed."""
    path = Path(path)
    target = path if folder else path.parent
    if not folder and path.is_dir():
        raise ValueError(f"{path} is a folder, not a file")
    if folder and path.exists() and not path.is_dir():
        raise ValueError(f"{path} exists and is not a folder")
    try:
        target.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".meshfim-probe-", dir=target)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"cannot write to {target}: {exc.strerror or exc}") from None
