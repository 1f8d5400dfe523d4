"""`meshfim edit` end to end in real headless Chromium (Debian's /usr/bin/chromium, driven by
playwright-core from npm with real mouse events); the page's screenshots are test artifacts
in test-artifacts/."""
from __future__ import annotations

import json
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

from editor import selection as sel
from editor.server import THREE, Session, serve
from polymesh import load
from polymesh.graph import grow, neighbors

from conftest import ROOT, SAMPLES

ARTIFACTS = ROOT / "test-artifacts"


@pytest.mark.slow
def test_editor_in_headless_chromium(tmp_path):
    assert Path("/usr/bin/chromium").exists(), "install Debian's chromium (.ci/run does)"
    assert (THREE / "build" / "three.module.js").exists(), "run npm install (.ci/run does)"
    src = tmp_path / "well.obj"
    shutil.copy(SAMPLES / "meshes" / "well_clean.obj", src)
    session = Session(src, SAMPLES / "refs" / "well_clean.ply")    # the shipped weights
    mesh0 = session.mesh
    srv = serve(session)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    ARTIFACTS.mkdir(exist_ok=True)
    try:
        p = subprocess.run(["node", str(ROOT / "tests" / "e2e" / "editor.mjs"),
                            f"http://127.0.0.1:{srv.server_address[1]}/", str(ARTIFACTS)],
                           cwd=ROOT, capture_output=True, text=True, timeout=600)
    finally:
        srv.shutdown()
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["errors"] == []
    # 2D stroke: exactly the server's own BFS of the faces the drag passed over
    s2 = out["stroke2d"]
    hits, rings = s2["request"]["faces"], s2["request"]["rings"]
    assert s2["status"] == "added" and rings == 1
    assert s2["selection"] == sel.largest_component(mesh0, grow(mesh0, hits, rings)).tolist()
    # 3D stroke: the faces whose centroids are in the spheres, added to the selection
    s3 = out["stroke3d"]
    c = mesh0.face_centroids()
    inside = {i for ctr in s3["request"]["centers"] for i in
              np.flatnonzero(np.linalg.norm(c - np.array(ctr), axis=1) <= s3["request"]["radius"])}
    if "eye" in s3["request"]:
        inside &= set(sel.facing_camera(mesh0, sorted(inside), s3["request"]["eye"]).tolist())
    assert set(s3["stroke"]) == inside and s3["status"] == "added"
    assert set(s2["selection"]) <= set(s3["selection"])
    # orphan: not adjacent to the selection, refused, the selection unchanged
    o = out["orphan"]
    assert o is not None and o["status"] == "orphan" and o["selection"] == s3["selection"]
    touch = set(neighbors(mesh0, np.array(s3["selection"])).tolist()) | set(s3["selection"])
    assert not set(o["stroke"]) & touch
    # context ring width 1 and 3
    t = np.array(out["context1"]["selection"])
    assert out["context1"]["context"] == sel.context_ring(mesh0, t, 1).tolist()
    assert out["context3"]["context"] == sel.context_ring(mesh0, t, 3).tolist()
    # regenerate, accept, undo, redo, save; the saved file keeps every face outside the target
    assert out["regenerate"].startswith("patch:"), out["regenerate"]
    assert out["status"] == {"accept": "accepted", "undo": "undone", "redo": "redone"}
    assert out["accept"]["undo"] == 1 and out["undo"]["redo"] == 1
    # the page draws the mesh the server holds after each step
    edited = load(tmp_path / "well.edited.obj")
    assert out["shownAccepted"] == out["shownRedone"] == {"faces": edited.n_faces, "drawn": True}
    assert out["shownUndone"] == {"faces": mesh0.n_faces, "drawn": True}
    assert out["save"].startswith("saved ")
    saved = load(tmp_path / "well.edited.obj")
    keep = np.setdiff1d(np.arange(mesh0.n_faces), out["selectionBeforeRegenerate"])
    k = mesh0.faces.shape[1]
    assert np.array_equal(saved.faces[:len(keep), :k], mesh0.faces[keep])
    assert np.array_equal(saved.vertices[:mesh0.n_vertices], mesh0.vertices)
    assert src.read_bytes() == (SAMPLES / "meshes" / "well_clean.obj").read_bytes()   # input untouched
    assert (ARTIFACTS / "editor.png").read_bytes()[:4] == b"\x89PNG"
