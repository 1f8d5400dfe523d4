"""pipeline/safety.py: OUT never overlaps an input or a reference, however it is reached."""
from __future__ import annotations

import os

import pytest

from pipeline.safety import check_writable, refuse_overlap


def _tree(tmp_path):
    meshes, refs = tmp_path / "proj" / "meshes", tmp_path / "refs"
    meshes.mkdir(parents=True)
    refs.mkdir()
    (meshes / "a.obj").write_text("v 0 0 0\n")
    (refs / "a.ply").write_text("ply\n")
    return meshes, refs


def _check(out, meshes, refs):
    files = [meshes / "a.obj", refs / "a.ply"]
    refuse_overlap(out, files, [meshes, refs], ["meshes/a.obj", "records/a.obj.json", "renders/a.obj", "stats.json"])


def test_out_that_reaches_an_input_or_reference_by_any_path_is_refused(tmp_path):
    meshes, refs = _tree(tmp_path)
    for out in (tmp_path / "proj", meshes, meshes / "sub", refs, refs / "out"):    # parent, same, inside
        with pytest.raises(ValueError):
            _check(out, meshes, refs)
    link = tmp_path / "link"                      # OUT/meshes a symlink to the input folder
    (link).mkdir()
    os.symlink(meshes, link / "meshes")
    with pytest.raises(ValueError, match="OUT would"):
        _check(link, meshes, refs)
    hard = tmp_path / "hard"                      # OUT/meshes/a.obj a hard link to the input
    (hard / "meshes").mkdir(parents=True)
    os.link(meshes / "a.obj", hard / "meshes" / "a.obj")
    with pytest.raises(ValueError, match="overwrite an input"):
        _check(hard, meshes, refs)
    filelink = tmp_path / "filelink"              # OUT/meshes/a.obj a symlink to a reference
    (filelink / "meshes").mkdir(parents=True)
    os.symlink(refs / "a.ply", filelink / "meshes" / "a.obj")
    with pytest.raises(ValueError, match="overwrite an input"):
        _check(filelink, meshes, refs)
    _check(tmp_path / "out", meshes, refs)        # a folder of its own is fine


def test_an_output_place_that_cannot_be_written_is_one_line(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    for path, folder in ((f / "out", True), (f, True), (f / "report.json", False), (tmp_path, False)):
        with pytest.raises(ValueError) as e:
            check_writable(path, folder=folder)
        assert "\n" not in str(e.value)
    check_writable(tmp_path / "new" / "out")
    assert (tmp_path / "new" / "out").is_dir() and not list((tmp_path / "new" / "out").iterdir())
