"""`meshfim repair`: Alg. 4 rounds, the batch, resume after SIGKILL, Ray = in-process."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.batch import repair_batch
from pipeline.rounds import repair_mesh
from polymesh import load
from configs import GateConfig, DetectConfig, RoundsConfig
from detection.views import fibonacci_sphere

from conftest import ROOT, SAMPLES, flip_faces

FAST = ["--repairers", "flip,liepa", "--quiet"]


def corpus(tmp_path: Path) -> tuple[Path, Path]:
    """The bundled samples plus an unreadable mesh and a mesh without a reference."""
    meshes, refs = tmp_path / "in", tmp_path / "refs"
    shutil.copytree(SAMPLES / "meshes", meshes)
    shutil.copytree(SAMPLES / "refs", refs)
    (meshes / "garbage.obj").write_text("v 0 0 nan\nf 1 2\n")
    shutil.copy(SAMPLES / "meshes" / "well_clean.obj", meshes / "orphan.obj")
    return meshes, refs


def run_cli(*args, check=True) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "pipeline.cli", "repair", *map(str, args)]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    if check and p.returncode not in (0, 2):
        raise AssertionError(p.stderr)
    return p


def outputs(out: Path) -> dict:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted((out / "meshes").rglob("*")) if p.is_file()}


def test_rounds_repair_the_flipped_sample_and_touch_nothing_else():
    mesh = load(SAMPLES / "meshes" / "rock_flipped.obj")
    ref = load(SAMPLES / "refs" / "rock_flipped.ply")
    res = repair_mesh(mesh, ref, cfg=RoundsConfig(repairers=("flip", "liepa")))
    assert res.status == "repaired" and res.fixed_round == 1
    assert res.rounds[-1]["broken_points"] == 0                       # the paper's criterion
    region = res.rounds[0]["regions"][0]
    assert region["fixed_by"] == "flip"
    kept = mesh.n_faces - res.faces_changed
    assert np.array_equal(res.mesh.vertices[:mesh.n_vertices], mesh.vertices)
    # the kept faces are the input's, in order; the replaced ones are the same set, re-wound
    out_f = res.mesh.faces
    assert res.faces_added == res.faces_changed
    assert set(map(tuple, np.sort(out_f[kept:], 1).tolist())) <= set(map(tuple, np.sort(mesh.faces, 1).tolist()))


def test_a_flip_no_view_sees_is_found_by_the_facing_test_and_flipped_back(sphere):
    # (detection's inside-out faces, DetectConfig.facing)
    # One view: face a faces it, face b is on the far side where no pixel can see it.
    det_cfg = DetectConfig(N_v=1)
    view = fibonacci_sphere(1)[0]
    along = sphere.face_centroids() @ view
    a, b = int(np.argmax(along)), int(np.argmin(along))
    bad = flip_faces(sphere, [a, b])
    cycles = lambda m: {tuple(np.roll(f, -int(np.argmin(f))).tolist()) for f in m.faces}
    res = repair_mesh(bad, sphere, det_cfg, cfg=RoundsConfig(repairers=("flip",)))
    assert res.status == "repaired" and res.rounds[0]["inside_out_clusters"] == 1   # a is a raster cluster
    assert cycles(res.mesh) == cycles(sphere)              # both wound as the clean mesh again
    off = repair_mesh(bad, sphere, det_cfg.override(facing=False), cfg=RoundsConfig(repairers=("flip",)))
    assert off.status == "repaired"                        # by the paper's criterion ...
    assert cycles(off.mesh) == cycles(flip_faces(sphere, [b]))   # ... with b still inside out


def test_a_flip_on_a_two_sided_reference_is_flipped_back_on_the_detectors_evidence(sphere):
    """The reference is two-sided (a reversed copy 0.001 inside): at a flipped face the facing
    test finds a layer facing each way and cannot tell, but the detector saw the face from
    behind against the outer layer; flip-back reverses the faces its points lie on."""
    from polymesh import PolyMesh
    from polymesh.facing import inverted_faces
    from repair.flip import flip_back
    from repair.reference import ReferenceQueries

    inner = PolyMesh(sphere.vertices * 0.999, sphere.faces[:, ::-1])
    ref = PolyMesh(np.concatenate([sphere.vertices, inner.vertices]),
                   np.concatenate([sphere.faces, inner.faces + sphere.n_vertices]))
    bad = flip_faces(sphere, [100, 101])
    assert not inverted_faces(bad, ReferenceQueries(ref), 0.01).any()                    # cannot tell
    # (the windings can: the flip-back's last candidate; the detector's comes first)
    p = flip_back(bad, np.arange(bad.n_faces), ReferenceQueries(ref), 0.01, also=np.array([100, 101]))
    assert p.info["flipped"] == 2 and np.array_equal(p.faces, sphere.faces)
    res = repair_mesh(bad, ref, cfg=RoundsConfig(repairers=("flip",)))
    cycles = lambda m: {tuple(np.roll(f, -int(np.argmin(f))).tolist()) for f in m.faces}
    assert res.status == "repaired" and res.fixed_round == 1
    assert cycles(res.mesh) == cycles(sphere)               # every face wound as the clean one


class _InvertingRepairer:
    """A patch source that returns the target wound the other way round: what a bad model
    could propose, and what the gate passes once its facing and winding tests are switched off."""

    def candidates(self, mesh, target, reference, k=8, seed=0, gate_cfg=None, context=None):
        from types import SimpleNamespace

        from repair.gate import Patch

        return [SimpleNamespace(patch=Patch(np.zeros((0, 3)), flip_faces(mesh, target).faces[target], "meshfim"))]


def test_a_round_that_leaves_the_mesh_worse_is_undone_and_its_patches_never_return(sphere):
    from bench.inject import subdivide_reference
    from configs import GateConfig

    bad = flip_faces(sphere, 40)
    res = repair_mesh(bad, subdivide_reference(sphere), gate_cfg=GateConfig(forbid_inverted=False, forbid_new_misoriented=False),
                      cfg=RoundsConfig(repairers=("meshfim",), seal=False), meshfim=_InvertingRepairer())
    first, second = res.rounds[0], res.rounds[1]
    assert first["accepted"] >= 1 and second["broken_points"] > first["broken_points"]   # it was worse ...
    assert second["verdict"].startswith("worse after round 1")                            # ... and undone
    assert all(e["fixed_by"] is None and e["undone"] == "meshfim" for e in first["regions"])
    # the next round starts again from the mesh as it was, the undone patch barred
    third = res.rounds[2]
    assert third["broken_points"] == first["broken_points"] and third["accepted"] == 0
    assert all("made the mesh worse in an earlier round (undone)" in e["tried"][0]["reasons"] for e in third["regions"])
    assert res.status == "broken" and res.faces_changed == 0 and res.faces_added == 0
    assert np.array_equal(res.mesh.faces, bad.faces) and np.array_equal(res.mesh.vertices, bad.vertices)


class _InvertingOneRepairer(_InvertingRepairer):
    """The same bad proposal, only for the region holding face `only` (none elsewhere)."""

    def __init__(self, only):
        self.only = only

    def candidates(self, mesh, target, reference, **kw):
        return super().candidates(mesh, target, reference, **kw) if self.only in target else []


def test_an_undone_round_bars_only_the_patches_that_alone_leave_the_mesh_worse(sphere):
    """Two flips far apart in one round: flip-back repairs the first, a bad proposal for the
    second (its region wound the other way) makes the mesh worse, and the round is undone.
    Tried alone, only the bad patch leaves more broken points, so only it is barred: the next
    round merges the flip-back again, and flip-back then takes the second region too."""
    from bench.inject import subdivide_reference
    from configs import GateConfig

    c = sphere.face_centroids()
    far = int(np.argmin(c @ c[40]))
    bad = flip_faces(sphere, [40, far])
    res = repair_mesh(bad, subdivide_reference(sphere), gate_cfg=GateConfig(forbid_inverted=False, forbid_new_misoriented=False),
                      cfg=RoundsConfig(repairers=("meshfim", "flip"), seal=False), meshfim=_InvertingOneRepairer(far))
    first, second, third = res.rounds[:3]
    assert sorted(e["fixed_by"] or e["undone"] for e in first["regions"]) == ["flip", "meshfim"]
    assert second["verdict"].startswith("worse after round 1") and second["barred"] == 1
    assert sorted(e["fixed_by"] for e in third["regions"]) == ["flip", "flip"]
    assert res.status == "repaired"
    cycles = lambda m: {tuple(np.roll(f, -int(np.argmin(f))).tolist()) for f in m.faces}
    assert cycles(res.mesh) == cycles(sphere)


@pytest.mark.slow
def test_batch_outputs_errors_and_clean_copies(tmp_path):
    meshes, refs = corpus(tmp_path)
    out = tmp_path / "out"
    p = run_cli(meshes, "--ref-dir", refs, "--out", out, "--workers", "0", *FAST)
    assert p.returncode == 2                          # not everything could be processed
    stats = json.loads((out / "stats.json").read_text())
    by = {m["name"]: m for m in stats["meshes"]}
    assert by["garbage.obj"]["status"] == "error" and "\n" not in by["garbage.obj"]["error"]
    assert by["orphan.obj"]["error"] == "no reference mesh found"
    assert by["well_clean.obj"]["status"] == "clean"
    assert (out / "meshes" / "well_clean.obj").read_bytes() == (meshes / "well_clean.obj").read_bytes()
    assert by["rock_flipped.obj"]["status"] == "repaired"
    assert stats["stats"]["initially_damaged"] == 2 and stats["stats"]["repaired"] >= 1
    assert "Cumulative Fixed" in (out / "stats.md").read_text()
    html = (out / "report.html").read_text()
    assert "rock_flipped.obj" in html and "renders/rock_flipped.obj/r1-0-before.png" in html
    assert "<table>" in html and "<pre>" not in html
    rock = by["rock_flipped.obj"]
    assert rock["faces_in"] == rock["faces_out"] and stats["stats"]["faces"]["regions_over_budget"] == 0
    assert (out / "renders" / "rock_flipped.obj" / "r1-0-after.png").read_bytes()[:4] == b"\x89PNG"
    # the input folder is never written
    assert sorted(p.name for p in meshes.iterdir()) == sorted(["garbage.obj", "orphan.obj", "rock_flipped.obj",
                                                              "terrace_hole.obj", "well_clean.obj"])


@pytest.mark.slow
def test_batch_killed_with_sigkill_resumes_to_the_same_result(tmp_path):
    meshes, refs = corpus(tmp_path)
    ref_out, out = tmp_path / "uninterrupted", tmp_path / "killed"
    run_cli(meshes, "--ref-dir", refs, "--out", ref_out, "--workers", "0", *FAST)
    cmd = [sys.executable, "-m", "pipeline.cli", "repair", str(meshes), "--ref-dir", str(refs),
           "--out", str(out), "--workers", "0", *FAST]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and len(list((out / "records").glob("*.json"))) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = {p.name: p.stat().st_mtime_ns for p in (out / "records").glob("*.json")}
    assert 2 <= len(done) < 5                                  # killed in the middle
    assert not (out / "stats.json").exists()
    run_cli(meshes, "--ref-dir", refs, "--out", out, "--workers", "0", *FAST)
    for name, mtime in done.items():                           # finished meshes not redone
        assert (out / "records" / name).stat().st_mtime_ns == mtime
    assert outputs(out) == outputs(ref_out)
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]  # no temporary left behind
    a = json.loads((out / "stats.json").read_text())["stats"]
    b = json.loads((ref_out / "stats.json").read_text())["stats"]
    assert {k: v for k, v in a.items() if k != "seconds"} == {k: v for k, v in b.items() if k != "seconds"}


@pytest.mark.slow
def test_ray_batch_equals_in_process_batch(tmp_path):
    meshes, refs = corpus(tmp_path)
    rounds = RoundsConfig(repairers=("flip", "liepa"), seed=3)
    repair_batch(meshes, refs, tmp_path / "local", workers=0, rounds=rounds, progress=False)
    repair_batch(meshes, refs, tmp_path / "ray", workers=2, rounds=rounds, progress=False)
    a, b = outputs(tmp_path / "local"), outputs(tmp_path / "ray")
    assert a == b and len(a) == 5
    ray_files = list((tmp_path / "ray").rglob("session_*"))
    assert not ray_files                                   # nothing of Ray's lands in OUT


def test_meshfim_repairer_runs_in_the_rounds_and_the_gate_judges_it(small_ckpt):
    from repair.infill import MeshFIMRepairer
    mesh = load(SAMPLES / "meshes" / "rock_flipped.obj")
    ref = load(SAMPLES / "refs" / "rock_flipped.ply")
    res = repair_mesh(mesh, ref, cfg=RoundsConfig(repairers=("meshfim", "flip"), K=2, T=1),
                      meshfim=MeshFIMRepairer(small_ckpt))
    tried = res.rounds[0]["regions"][0]["tried"]
    assert tried[0]["repairer"] == "meshfim"
    assert tried[0]["result"] == "not applicable" or tried[0]["candidates"] >= 1
    assert res.rounds[0]["regions"][0]["fixed_by"] in ("meshfim", "flip")
    assert np.array_equal(res.mesh.vertices[:mesh.n_vertices], mesh.vertices)


def test_meshfim_infill_with_the_shipped_weights_keeps_every_other_face_and_vertex(small_ckpt, tmp_path, capsys):
    from pipeline.cli import main
    faces = tmp_path / "faces.json"
    faces.write_text("[10, 11, 12]")
    src = SAMPLES / "meshes" / "well_clean.obj"
    out = tmp_path / "edited.obj"
    rc = main(["infill", str(src), "--ref", str(SAMPLES / "refs" / "well_clean.ply"), "--faces", str(faces),
               "--out", str(out), "--samples", "8"])          # the default model, out of the box
    line = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and len(line) == 1 and line[0].startswith("faces in 3, faces out ")
    mesh, got = load(src), load(out)
    keep = np.setdiff1d(np.arange(mesh.n_faces), [10, 11, 12])
    k = mesh.faces.shape[1]
    assert np.array_equal(got.faces[:len(keep), :k], mesh.faces[keep])
    assert np.array_equal(got.vertices[:mesh.n_vertices], mesh.vertices)
    assert got.n_faces > len(keep)
    faces.write_text("[10, 99999]")
    assert main(["infill", str(src), "--ref", str(SAMPLES / "refs" / "well_clean.ply"), "--faces", str(faces),
                 "--out", str(tmp_path / "x.obj"), "--weights", str(small_ckpt)]) == 2


def test_shipped_model_puts_every_new_vertex_on_the_reference():
    from polymesh.graph import grow
    from polymesh.proximity import distance_to_triangles
    from polymesh.transform import Similarity
    from polymesh.triangulate import triangulate
    from repair.infill import MeshFIMRepairer
    mesh = load(SAMPLES / "meshes" / "well_clean.obj")
    ref = load(SAMPLES / "refs" / "well_clean.ply")
    fr = Similarity.unit_sphere(np.concatenate([ref.vertices, mesh.vertices]))
    mesh_u, ref_u = fr.apply_mesh(mesh), fr.apply_mesh(ref)
    target = grow(mesh_u, [10], 1)
    tris, _ = triangulate(ref_u)
    rep = MeshFIMRepairer()

    def new_vertices(r):
        c = r.candidates(mesh_u, target, ref_u, k=4, seed=0)
        return np.concatenate([x.patch.vertices for x in c] + [np.zeros((0, 3))])

    # decoded and held (before the fit and the refinement, which may move a vertex off the
    # reference to bring the patch's faces nearer it: tests/test_fit.py); without face redraws, which hold every
    # draw the same way but here keep to context vertices alone
    held = new_vertices(rep.with_sampling(fit_iterations=0, refine_candidates=0, face_retries=0))
    assert len(held) and distance_to_triangles(held, ref_u.vertices, tris).max() < 1e-9
    free = new_vertices(rep.with_sampling(on_reference=False, fit_iterations=0, refine_candidates=0, face_retries=0))
    assert len(free) and distance_to_triangles(free, ref_u.vertices, tris).max() > 1e-3


def well_region():
    """The bundled well in the unit-sphere frame, its reference, a target (face 10 and its
    ring) and the faces kept around it."""
    from polymesh.graph import grow
    from polymesh.transform import Similarity
    mesh = load(SAMPLES / "meshes" / "well_clean.obj")
    ref = load(SAMPLES / "refs" / "well_clean.ply")
    fr = Similarity.unit_sphere(np.concatenate([ref.vertices, mesh.vertices]))
    mesh_u, ref_u = fr.apply_mesh(mesh), fr.apply_mesh(ref)
    target = grow(mesh_u, [10], 1)
    return mesh_u, ref_u, target, mesh_u.faces[np.setdiff1d(np.arange(mesh_u.n_faces), target)]


def test_shipped_model_candidates_are_wound_as_the_rim_decides():
    """Each candidate's faces are the decoded faces turned over where the rim says so
    (polymesh/orient.py): the same faces as without the step, with nothing left to turn, and
    on this region some decoded faces were wound against their neighbours."""
    from polymesh.orient import orient_coherently
    from repair.infill import MeshFIMRepairer
    mesh_u, ref_u, target, kept = well_region()
    # without the manifold rule, which winds faces like the rim as they are decoded
    rep = MeshFIMRepairer().with_sampling(fit_iterations=0, refine_candidates=0, manifold=False)

    def by_candidate(r):
        return {c.patch.info["candidate"]: c.patch.faces for c in r.candidates(mesh_u, target, ref_u, k=8, seed=0)}

    plain, oriented = by_candidate(rep.with_sampling(orient=False)), by_candidate(rep)
    assert plain.keys() == oriented.keys() and len(plain)
    turned = 0
    for i, faces in plain.items():
        want, flipped = orient_coherently(faces, kept)
        assert np.array_equal(oriented[i], want)
        assert not orient_coherently(oriented[i], kept)[1].any()      # nothing left to turn
        turned += int(flipped.sum())
    assert turned > 0


def test_shipped_model_decodes_manifold_patches_wound_like_the_rim():
    """With the manifold rule (the default) no candidate, as decoded (not turned over
    afterwards), uses an edge more than twice or twice the same way, the mesh's faces around it
    counted; without the rule some do on this region."""
    from polymesh.graph import half_edges
    from repair.infill import MeshFIMRepairer
    mesh_u, ref_u, target, kept = well_region()
    rep = MeshFIMRepairer().with_sampling(fit_iterations=0, orient=False)

    def faults(r):
        out = []
        for c in r.candidates(mesh_u, target, ref_u, k=8, seed=0):
            he = np.concatenate([half_edges(kept)[0], half_edges(c.patch.faces)[0]])
            _, n = np.unique(np.sort(he, 1), axis=0, return_counts=True)
            out.append((len(np.unique(he, axis=0)) < len(he)) or (n > 2).any())
        return out

    ruled, free = faults(rep), faults(rep.with_sampling(manifold=False))
    assert len(ruled) and not any(ruled)
    assert any(free)


def test_infill_of_a_whole_separate_part_is_a_one_line_error(tmp_path, capsys):
    from conftest import cube_sphere
    from pipeline.cli import main
    from polymesh import PolyMesh, save
    a, b = cube_sphere(3), cube_sphere(3)
    two = PolyMesh(np.concatenate([a.vertices, b.vertices + 3.0]),
                   np.concatenate([a.faces, b.faces + a.n_vertices]))
    save(two, tmp_path / "two.obj")
    (tmp_path / "faces.json").write_text(json.dumps(list(range(a.n_faces, two.n_faces))))
    rc = main(["infill", str(tmp_path / "two.obj"), "--ref", str(tmp_path / "two.obj"),
               "--faces", str(tmp_path / "faces.json"), "--out", str(tmp_path / "x.obj")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and not (tmp_path / "x.obj").exists()
    assert len(err) == 1 and "separate part" in err[0]


@pytest.mark.parametrize("faces, extra, text", [
    ("[100000000000000000000000000000]", [], "face 100000000000000000000000000000 does not exist"),
    ("[" * 100000 + "]" * 100000, [], "nested too deeply"),
    ("[true, false]", [], "integer face ids"),
    ("[-1]", [], "integer face ids"),
    ("[]", [], "non-empty"),
    ("{not json", [], "not JSON"),
    ("[3]", ["--samples", "0"], "--samples must be at least 1"),
    ("[3]", ["--samples", "-3"], "--samples must be at least 1"),
    ("[3]", ["--weights", "typo.pt"], "weights not found"),
    ("[3]", ["--weights", "garbage.pt"], "not a MeshFIM checkpoint"),
])
def test_infill_refuses_bad_faces_samples_and_weights_in_one_line(tmp_path, capsys, faces, extra, text):
    from pipeline.cli import main
    (tmp_path / "faces.json").write_text(faces)
    (tmp_path / "garbage.pt").write_bytes(b"PK\x03\x04 not a checkpoint")
    extra = [str(tmp_path / e) if e.endswith(".pt") else e for e in extra]
    rc = main(["infill", str(SAMPLES / "meshes" / "well_clean.obj"), "--ref", str(SAMPLES / "refs" / "well_clean.ply"),
               "--faces", str(tmp_path / "faces.json"), "--out", str(tmp_path / "x.obj"), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and not (tmp_path / "x.obj").exists()
    assert len(err) == 1 and text in err[0], err


def test_two_patches_of_a_round_never_close_the_same_hole():
    """A hole whose rim runs along two regions: each region's fill passes the gate alone, but
    merged together they would close it twice (non-manifold rim edges); the second clashes."""
    from bench.inject import subdivide_reference
    from conftest import grid_plane, remove_faces
    from pipeline.rounds import _clashes
    from polymesh.graph import nonmanifold_edges
    from repair import gate
    from repair.fill import fill_candidates

    clean = grid_plane(8)                                    # face 8 i + j
    holed = remove_faces(clean, [3 * 8 + 3])                 # faces after it shift down by one
    ref = gate.ReferenceQueries(subdivide_reference(clean))
    left, right = np.array([2 * 8 + 3]), np.array([4 * 8 + 3 - 1])   # across the hole from each other
    welded = []
    for t in (left, right):
        p = fill_candidates(holed, t, ref, GateConfig())[0]
        res, w = gate.check(holed, t, np.array([0]), p, ref, GateConfig())
        assert res.ok, res.reason
        welded.append((t, w))
    assert len(nonmanifold_edges(gate.apply(holed, welded))) > 0          # what the rule prevents
    assert len(nonmanifold_edges(gate.apply(holed, welded[:1]))) == 0
    assert _clashes(holed, welded[:1], *welded[1])
    assert not _clashes(holed, [], *welded[0])


def test_a_region_rebuilt_first_never_bars_the_fill_of_the_hole_beside_it():
    """The same two fills, the first as a region rebuild (refill) accepted earlier in the
    round: the second, a hole fill, is not barred by it, since the round then defers the
    rebuild (`RoundsConfig.defer_rebuilds`); what is merged closes the hole once.  Without
    deferral, or for a second rebuild, the clash stands."""
    from dataclasses import replace

    from bench.inject import subdivide_reference
    from conftest import grid_plane, remove_faces
    from pipeline.rounds import _clashes, _defer_rebuilds, _rivals
    from polymesh.graph import boundary_edges, nonmanifold_edges
    from repair import gate
    from repair.fill import fill_candidates

    clean = grid_plane(8)
    holed = remove_faces(clean, [3 * 8 + 3])
    ref = gate.ReferenceQueries(subdivide_reference(clean))
    welded = []
    for t in (np.array([2 * 8 + 3]), np.array([4 * 8 + 3 - 1])):
        res, w = gate.check(holed, t, np.array([0]), fill_candidates(holed, t, ref, GateConfig())[0], ref, GateConfig())
        assert res.ok, res.reason
        welded.append((t, w))
    rebuilt = [(welded[0][0], replace(welded[0][1], repairer="refill"))]
    t, w = welded[1]
    assert w.repairer == "liepa"
    assert not _clashes(holed, _rivals(rebuilt, w, True), t, w)
    assert _clashes(holed, _rivals(rebuilt, w, False), t, w)
    assert _clashes(holed, _rivals(rebuilt, replace(w, repairer="regraft"), True), t, w)
    regions = [{"fixed_by": "refill"}, {"fixed_by": "liepa"}]
    kept = _defer_rebuilds(rebuilt + [(t, w)], regions)
    merged = gate.apply(holed, kept)
    assert [x.repairer for _, x in kept] == ["liepa"] and regions[0]["deferred"] == "refill"
    assert len(nonmanifold_edges(merged)) == 0 and len(boundary_edges(merged)) == len(boundary_edges(clean))


def test_a_hole_one_patch_of_the_round_closes_is_left_out_of_the_next_regions_fill():
    """Two holes, the second region's rims running along both: once the first region's patch
    closes the hole they share (`Patch.info["loops"]`), the second region's fill leaves it
    out and closes only its own other hole, so both patches merge with no edge used twice."""
    from bench.inject import subdivide_reference
    from conftest import grid_plane, remove_faces
    from polymesh.graph import boundary_edges, nonmanifold_edges
    from repair import gate
    from repair.fill import fill_candidates

    clean = grid_plane(8)                                    # face 8 i + j
    holes = [3 * 8 + 3, 3 * 8 + 5]
    holed = remove_faces(clean, holes)
    ref = gate.ReferenceQueries(subdivide_reference(clean))
    first, second = np.array([3 * 8 + 2]), np.array([3 * 8 + 4 - 1])   # left of hole 1; between the two
    p1 = fill_candidates(holed, first, ref, GateConfig())[0]
    res, w1 = gate.check(holed, first, np.array([0]), p1, ref, GateConfig())
    assert res.ok and p1.info["filled_loops"] == 1
    both = fill_candidates(holed, second, ref, GateConfig())[0]
    assert both.info["filled_loops"] == 2                  # alone it would close both holes
    p2 = fill_candidates(holed, second, ref, GateConfig(), closed=set(w1.info["loops"]))[0]
    assert p2.info["filled_loops"] == 1
    res, w2 = gate.check(holed, second, np.array([0]), p2, ref, GateConfig())
    assert res.ok, res.reason
    merged = gate.apply(holed, [(first, w1), (second, w2)])
    assert len(nonmanifold_edges(merged)) == 0
    assert len(boundary_edges(merged)) == len(boundary_edges(clean))


def test_repair_takes_meshfims_sampling_settings(tmp_path, capsys):
    """`--set sampling.NAME=V` reaches the MeshFIM repairer each worker loads; an unknown name
    is a one-line error and exit 2, before any mesh is touched."""
    from configs import SamplingConfig
    from pipeline.batch import Worker
    from pipeline.cli import main

    w = Worker(None, True, sampling=SamplingConfig().override(face_retries=0))
    assert w.meshfim.sampling.face_retries == 0 and w.meshfim.sampler.face_retries == 0
    assert Worker(None, True).meshfim.sampler.face_retries == SamplingConfig().face_retries
    rc = main(["repair", str(SAMPLES / "meshes"), "--ref-dir", str(SAMPLES / "refs"), "--out", str(tmp_path / "o"),
               "--workers", "0", "--quiet", "--set", "sampling.no_such_setting=1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no_such_setting" in err[0] and not (tmp_path / "o").exists()


def test_repair_takes_alg2_region_settings(tmp_path):
    """`--set region.NAME=V` reaches Alg. 2 in every mesh's job: with no rings grown around
    the seeds (w_B = 0) the flipped rock's first region is the flipped faces' seeds alone,
    smaller than with the paper's 3 rings."""
    from pipeline.cli import main

    (tmp_path / "m").mkdir()
    shutil.copy(SAMPLES / "meshes" / "rock_flipped.obj", tmp_path / "m")
    sizes = {}
    for w in (0, 3):
        out = tmp_path / f"o{w}"
        rc = main(["repair", str(tmp_path / "m"), "--ref-dir", str(SAMPLES / "refs"), "--out", str(out),
                   "--workers", "0", "--quiet", "--repairers", "flip", "--set", f"region.w_B={w}"])
        rec = json.loads((out / "records" / "rock_flipped.obj.json").read_text())
        assert rc == 0 and rec["status"] == "repaired"
        sizes[w] = rec["rounds"][0]["regions"][0]["target_faces"]
    assert 0 < sizes[0] < sizes[3]


def test_at_a_hole_the_fill_is_tried_before_the_flip_back():
    """`hole_faces` marks the faces along a hole's rim and not those along the mesh's own
    outline (which the reference shares); a region holding them tries the hole fills (graft,
    Liepa, in their own order) before the flip-back, and every other region keeps the
    configured order."""
    from conftest import grid_plane, remove_faces
    from pipeline.rounds import hole_faces, _order
    from repair.reference import ReferenceQueries

    clean = grid_plane(8)
    damaged = remove_faces(clean, [27])
    holed = hole_faces(damaged, ReferenceQueries(clean), 0.01)
    rim = np.flatnonzero([np.isin(f, clean.faces[27]).sum() == 2 for f in damaged.faces])
    assert set(np.flatnonzero(holed)) == set(rim) and len(rim) == 4
    order = RoundsConfig().repairers
    assert _order(order, True) == ("graft", "liepa", "flip", "regraft", "refill", "meshfim", "drop")
    assert _order(order, False) == order
    assert _order(("flip", "liepa", "graft"), True) == ("liepa", "graft", "flip")
    assert _order(("liepa", "flip"), True) == ("liepa", "flip")
    assert _order(("flip", "drop"), True) == ("flip", "drop")


def test_meshfims_target_at_a_hole_is_the_regions_faces_along_it_and_rings_around_them():
    """`hole_target`: the faces along the hole plus `rings` rings, never outside the region,
    the rest of the region context; the whole region with rings = -1 or where no face of it is
    along a hole."""
    from conftest import grid_plane, remove_faces
    from polymesh.graph import grow
    from pipeline.rounds import hole_faces
    from repair.infill import hole_target
    from repair.reference import ReferenceQueries

    clean = grid_plane(10)
    damaged = remove_faces(clean, [44])                 # one face out of the sheet's middle
    holed = hole_faces(damaged, ReferenceQueries(clean), 0.01)
    rim = np.flatnonzero(holed)
    region = grow(damaged, rim, 3)
    ctx = np.setdiff1d(grow(damaged, region, 1), region)
    assert np.array_equal(hole_target(damaged, region, ctx, holed, 0)[0], rim)
    one, one_ctx = hole_target(damaged, region, ctx, holed, 1)
    assert np.array_equal(one, grow(damaged, rim, 1)) and len(rim) < len(one) < len(region)
    assert np.array_equal(one_ctx, np.union1d(ctx, np.setdiff1d(region, one)))   # the rest of the region
    assert np.array_equal(hole_target(damaged, one, ctx, holed, 4)[0], one)    # never beyond the region
    assert np.array_equal(hole_target(damaged, region, ctx, holed, -1)[0], region)
    far = np.setdiff1d(np.arange(damaged.n_faces), grow(damaged, rim, 4))[:6]
    assert np.array_equal(hole_target(damaged, far, ctx, holed, 1)[0], far)


def test_a_round_with_a_fix_defers_its_region_rebuilds():
    """Where a flip-back or a hole fill (graft, Liepa) is accepted, the round's refills,
    regrafts and drops wait (a region may only look broken through the defect being fixed);
    a round of rebuilds alone keeps them all."""
    from pipeline.rounds import _defer_rebuilds
    from repair.gate import Patch

    def patch(name):
        return Patch(np.zeros((0, 3)), np.zeros((0, 3), np.int64), name)

    regions = [{"fixed_by": n} for n in ("flip", "refill", "graft", "regraft", "liepa", "drop")]
    acc = [(np.array([i]), patch(e["fixed_by"])) for i, e in enumerate(regions)]
    kept = _defer_rebuilds(acc, regions)
    assert [w.repairer for _, w in kept] == ["flip", "graft", "liepa"]
    assert [e["fixed_by"] for e in regions] == ["flip", None, "graft", None, "liepa", None]
    assert [e.get("deferred") for e in regions] == [None, "refill", None, "regraft", None, "drop"]
    alone = [{"fixed_by": "refill"}]
    assert len(_defer_rebuilds([(np.array([0]), patch("refill"))], alone)) == 1 and alone[0]["fixed_by"] == "refill"


def test_flip_back_reverses_faces_wound_against_their_neighbours_where_the_reference_cannot_tell(sphere):
    """On a two-sided reference the facing test cannot say which faces are inside out; the
    windings can: the flipped patch disagrees with its neighbours across its outline, and
    the flip-back reverses exactly it (and the gate accepts it)."""
    from polymesh import PolyMesh
    from polymesh.graph import bfs_rings, grow
    from repair.flip import flip_candidates
    from repair.gate import check
    from repair.reference import ReferenceQueries

    two_sided = ReferenceQueries(PolyMesh(sphere.vertices, np.concatenate([sphere.faces, sphere.faces[:, ::-1]])))
    bad = grow(sphere, [20], 1)
    mesh = flip_faces(sphere, bad)
    t = grow(mesh, bad, 2)
    c = np.concatenate(bfs_rings(mesh, t, 1)[1:])
    cands = flip_candidates(mesh, t, two_sided, 0.01)
    assert cands
    changed = t[(cands[0].faces != mesh.faces[t]).any(1)]
    assert set(changed.tolist()) == set(bad.tolist())
    res, _ = check(mesh, t, c, cands[0], two_sided, GateConfig())
    assert res.ok, res.reason


# --- nothing lost, whatever the user gives ------------------------------------------------

def _tree(tmp_path: Path) -> tuple[Path, Path]:
    meshes, refs = tmp_path / "proj" / "meshes", tmp_path / "refs"
    shutil.copytree(SAMPLES / "meshes", meshes)
    shutil.copytree(SAMPLES / "refs", refs)
    return meshes, refs


def _snapshot(*folders: Path) -> dict:
    return {str(p): p.read_bytes() for f in folders for p in sorted(f.rglob("*")) if p.is_file()}


def test_an_out_that_would_write_into_the_inputs_is_refused_before_any_work(tmp_path):
    meshes, refs = _tree(tmp_path)
    before = _snapshot(meshes, refs)
    for args in ([meshes, "--ref-dir", refs, "--out", meshes.parent],          # OUT/meshes is the input
                 [meshes / "rock_flipped.obj", "--ref", refs / "rock_flipped.ply", "--out", meshes.parent],
                 [meshes, "--ref-dir", refs, "--out", refs / "out"]):
        p = run_cli(*args, *FAST, "--workers", "0")
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and "OUT" in p.stderr, p.stderr
    assert _snapshot(meshes, refs) == before
    assert not (meshes.parent / "stats.json").exists() and not (meshes.parent / "records").exists()


def test_every_input_has_its_own_output_in_its_own_format(tmp_path):
    import trimesh

    meshes, refs = tmp_path / "in", tmp_path / "refs"
    meshes.mkdir()
    refs.mkdir()
    shutil.copy(SAMPLES / "meshes" / "rock_flipped.obj", meshes / "rock.obj")
    trimesh.load(SAMPLES / "meshes" / "rock_flipped.obj", process=False).export(meshes / "rock.stl")
    shutil.copy(SAMPLES / "refs" / "rock_flipped.ply", refs / "rock.ply")
    out = tmp_path / "out"
    p = run_cli(meshes, "--ref-dir", refs, "--out", out, "--workers", "0", *FAST)
    assert p.returncode == 0, p.stderr
    stats = json.loads((out / "stats.json").read_text())
    by = {m["name"]: m for m in stats["meshes"]}
    assert {n: (m["status"], m["output"]) for n, m in by.items()} == {
        "rock.obj": ("repaired", "meshes/rock.obj"), "rock.stl": ("repaired", "meshes/rock.stl")}
    obj, stl = load(out / "meshes" / "rock.obj"), load(out / "meshes" / "rock.stl")
    assert stl.faces.shape[1] == 3
    canon = lambda m: sorted(tuple(sorted(np.round(m.vertices[f], 6).tolist())) for f in m.faces)
    assert canon(obj) == canon(stl)                       # the same repair, each in its own file


def test_resume_redoes_a_mesh_whose_output_is_gone_or_whose_settings_changed(tmp_path):
    meshes, refs = _tree(tmp_path)
    out = tmp_path / "out"
    run_cli(meshes, "--ref-dir", refs, "--out", out, "--workers", "0", *FAST)
    rec = lambda n: out / "records" / f"{n}.json"
    names = ["rock_flipped.obj", "terrace_hole.obj", "well_clean.obj"]
    first = {n: rec(n).stat().st_mtime_ns for n in names}
    made = {n: json.loads(rec(n).read_text())["made_with"] for n in names}
    full = outputs(out)
    (out / "meshes" / "rock_flipped.obj").unlink()
    run_cli(meshes, "--ref-dir", refs, "--out", out, "--workers", "0", *FAST)
    again = {n: rec(n).stat().st_mtime_ns for n in names}
    assert [n for n in names if again[n] != first[n]] == ["rock_flipped.obj"]     # only the lost one
    assert outputs(out) == full
    (meshes / "well_clean.obj").write_bytes((meshes / "well_clean.obj").read_bytes() + b"# edited\n")
    run_cli(meshes, "--ref-dir", refs, "--out", out, "--workers", "0", *FAST)
    third = {n: rec(n).stat().st_mtime_ns for n in names}
    assert [n for n in names if third[n] != again[n]] == ["well_clean.obj"]       # only the changed input
    for flag in (["--seed", "5"], ["--rounds", "2"], ["--repairers", "flip"]):
        args = [meshes, "--ref-dir", refs, "--out", out, "--workers", "0", "--quiet"]
        args += flag + (["--repairers", "flip,liepa"] if "--repairers" not in flag else [])
        run_cli(*args)
        now = {n: json.loads(rec(n).read_text())["made_with"] for n in names}
        assert all(now[n] != made[n] for n in names), flag                        # every mesh redone
        made = now


def test_a_mesh_past_its_time_or_memory_limit_is_an_error_with_its_input_copied(tmp_path):
    meshes, refs = _tree(tmp_path)
    for setting, error in (("batch.mesh_seconds=0.05", "timeout: still running after 0.05 s"),
                           ("batch.mesh_memory_gb=0.02", "memory: needed more than 0.02 GiB")):
        out = tmp_path / setting
        p = run_cli(meshes, "--ref-dir", refs, "--out", out, "--workers", "0", "--set", setting, *FAST)
        assert p.returncode == 2 and "Traceback" not in p.stderr
        stats = json.loads((out / "stats.json").read_text())
        assert [m["error"].split(" (")[0] for m in stats["meshes"]] == [error] * 3
        assert outputs(out) == {f"meshes/{p.name}": p.read_bytes() for p in sorted(meshes.iterdir())}
        assert (out / "report.html").is_file()


def test_coordinates_that_would_normalize_to_a_point_are_an_error_never_clean(tmp_path):
    from polymesh import PolyMesh, save
    meshes, refs = tmp_path / "in", tmp_path / "refs"
    meshes.mkdir()
    refs.mkdir()
    m, r = load(SAMPLES / "meshes" / "well_clean.obj"), load(SAMPLES / "refs" / "well_clean.ply")
    for name, scale in (("huge", 1e300), ("tiny", 1e-300)):
        save(PolyMesh(m.vertices * scale, m.faces), meshes / f"{name}.obj")
        save(PolyMesh(r.vertices * scale, r.faces), refs / f"{name}.ply")
    spike = m.vertices.copy()
    spike[0] = 1e300
    save(PolyMesh(spike, m.faces), meshes / "spike.obj")
    shutil.copy(SAMPLES / "refs" / "well_clean.ply", refs / "spike.ply")
    out = tmp_path / "out"
    p = run_cli(meshes, "--ref-dir", refs, "--out", out, "--workers", "0", *FAST)
    by = {m["name"]: m for m in json.loads((out / "stats.json").read_text())["meshes"]}
    assert p.returncode == 2
    assert "coordinates too large" in by["huge.obj"]["error"] and "coordinates too large" in by["spike.obj"]["error"]
    assert "too small to normalize" in by["tiny.obj"]["error"]


def test_a_file_name_that_is_not_utf8_is_repaired_like_any_other(tmp_path):
    meshes, refs = tmp_path / "in", tmp_path / "refs"
    meshes.mkdir()
    refs.mkdir()
    name = os.fsdecode(b"caf\xe9.obj")
    shutil.copy(SAMPLES / "meshes" / "rock_flipped.obj", meshes / name)
    shutil.copy(SAMPLES / "refs" / "rock_flipped.ply", refs / os.fsdecode(b"caf\xe9.ply"))
    shutil.copy(SAMPLES / "meshes" / "well_clean.obj", meshes / "well.obj")
    shutil.copy(SAMPLES / "refs" / "well_clean.ply", refs / "well.ply")
    out = tmp_path / "out"
    p = run_cli(meshes, "--ref-dir", refs, "--out", out, "--workers", "0", *FAST)
    assert p.returncode == 0, p.stderr
    by = {m["name"]: m["status"] for m in json.loads((out / "stats.json").read_text())["meshes"]}
    assert by == {name: "repaired", "well.obj": "clean"}
    assert (out / "meshes" / name).is_file() and "caf\\xe9.obj" in (out / "report.html").read_text()


def test_bad_weights_or_an_unwritable_out_are_one_line_before_any_work(tmp_path):
    meshes, refs = _tree(tmp_path)
    (tmp_path / "garbage.pt").write_bytes(b"\x80\x04not a checkpoint")
    (tmp_path / "file").write_text("x")
    cases = ((["--weights", tmp_path / "typo.pt"], "no such weights file"),
             (["--weights", tmp_path / "garbage.pt"], "not a MeshFIM checkpoint"),
             (["--out", tmp_path / "file" / "out"], "cannot write"))
    for extra, text in cases:
        args = [meshes, "--ref-dir", refs, "--out", tmp_path / "out", "--workers", "0", "--quiet"]
        if extra[0] == "--out":
            args = args[:3] + args[5:]
        p = run_cli(*args, *extra)
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and text in p.stderr, p.stderr
        assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_ctrl_c_stops_with_one_line_and_the_same_command_resumes(tmp_path):
    meshes, refs = _tree(tmp_path)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "pipeline.cli", "repair", str(meshes), "--ref-dir", str(refs),
           "--out", str(out), "--workers", "0", *FAST]
    # SIGINT as a terminal delivers it, even where this test runs in the background (a shell
    # starts background jobs with SIGINT ignored, and a child inherits that)
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 300
    while time.time() < deadline and not list((out / "records").glob("*.json")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert "meshes done; the same command resumes" in err.strip().splitlines()[-1]


def _descendants(pid: int) -> list[int]:
    from test_check import _descendants as d
    return d(pid)


@pytest.mark.slow
def test_a_killed_ray_worker_loses_no_mesh(tmp_path):
    """repair --workers 2 on Ray, one worker process killed with SIGKILL while it repairs: its
    mesh runs again on a fresh worker; outputs and stats are the in-process run's."""
    from bench.cluster import cmdline

    meshes, refs = tmp_path / "in", tmp_path / "refs"
    for k in range(3):
        shutil.copytree(SAMPLES / "meshes", meshes / f"c{k}")
        shutil.copytree(SAMPLES / "refs", refs / f"c{k}")
    run_cli(meshes, "--ref-dir", refs, "--out", tmp_path / "local", "--workers", "0", *FAST)
    cmd = [sys.executable, "-m", "pipeline.cli", "repair", str(meshes), "--ref-dir", str(refs),
           "--out", str(tmp_path / "ray"), "--workers", "2", *FAST]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    victim = None
    deadline = time.time() + 300
    while victim is None and time.time() < deadline and proc.poll() is None:
        busy = [p for p in _descendants(proc.pid) if cmdline(p).startswith("ray::Worker.run")]
        if busy:
            victim = busy[0]
            os.kill(victim, signal.SIGKILL)
        time.sleep(0.05)
    _, err = proc.communicate(timeout=600)
    assert victim is not None and proc.returncode == 0 and "Traceback" not in err, err
    assert outputs(tmp_path / "ray") == outputs(tmp_path / "local")
    a = json.loads((tmp_path / "ray" / "stats.json").read_text())["stats"]
    b = json.loads((tmp_path / "local" / "stats.json").read_text())["stats"]
    assert {k: v for k, v in a.items() if k != "seconds"} == {k: v for k, v in b.items() if k != "seconds"}


@pytest.mark.slow
@pytest.mark.skipif(not __import__("bench.cluster").cluster.can_hide(),
                    reason="needs unshare and root for a private mount namespace")
def test_a_two_node_cluster_that_shares_no_files_repairs_everything_and_survives_losing_a_node(tmp_path):
    """A head (`ray start --head`) and a worker node (`ray start --address`) on 127.0.0.1, the
    worker node in its own mount namespace where the data folder is an empty tmpfs: meshes are
    repaired on both nodes, outputs byte-identical to an in-process run; then the worker node's
    raylet is killed mid-batch and no mesh is lost."""
    from bench.cluster import LocalCluster

    data = tmp_path / "data"
    meshes, refs = data / "in", data / "refs"
    for k in range(3):
        shutil.copytree(SAMPLES / "meshes", meshes / f"c{k}")
        shutil.copytree(SAMPLES / "refs", refs / f"c{k}")
    run_cli(meshes, "--ref-dir", refs, "--out", data / "local", "--workers", "0", *FAST)
    with LocalCluster(nodes=2, hidden=[data]) as cluster:
        node_sees = subprocess.run(["nsenter", "-t", str(cluster.raylets(1)[0]), "-m", "ls", str(data)],
                                   capture_output=True, text=True)
        assert node_sees.returncode == 0 and node_sees.stdout.strip() == ""      # the inputs are not there

        def batch(out, kill=False):
            cmd = [sys.executable, "-m", "pipeline.cli", "repair", str(meshes), "--ref-dir", str(refs), "--out",
                   str(out), "--address", cluster.address, *FAST]
            proc = subprocess.Popen(cmd, cwd=ROOT, env=dict(cluster.env, PYTHONPATH=str(ROOT)),
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            killed = None
            while kill and killed is None and proc.poll() is None:
                if len(list((out / "records").rglob("*.json"))) >= 2:
                    killed = cluster.kill_node(1)
                time.sleep(0.05)
            _, err = proc.communicate(timeout=900)
            assert proc.returncode == 0 and "Traceback" not in err, err
            return killed

        batch(data / "cluster")
        assert outputs(data / "cluster") == outputs(data / "local")
        nodes = {json.loads(p.read_text())["node"] for p in (data / "cluster" / "records").rglob("*.json")}
        assert len(nodes) == 2                                      # both nodes repaired meshes
        assert batch(data / "lost", kill=True) is not None
        assert outputs(data / "lost") == outputs(data / "local")    # the lost node's meshes done again
        stats = json.loads((data / "lost" / "stats.json").read_text())
        assert len(stats["meshes"]) == 9 and stats["stats"]["errors"] == 0


def test_an_undone_flip_backs_reversed_faces_are_remembered_by_their_corners(sphere):
    """After a round is undone, the faces its flip-backs reversed are named by their corners
    (sorted vertex ids: the same face in either winding, whatever id a merge gives it), so the
    rounds no longer add them to flip-backs as the detector's extras; a patch of another
    repairer, or one not among the undone, names none."""
    from pipeline.rounds import _Undo, _corners, _fingerprint, _reversed_by_flips
    from repair.flip import reversed_faces
    from repair.gate import Patch

    target = np.array([5, 3, 9])
    t = np.unique(target)
    faces = sphere.faces[t].copy()
    faces[[0, 2]] = reversed_faces(faces[[0, 2]])                 # faces 3 and 9 reversed, 5 kept
    flip = Patch(np.zeros((0, 3)), faces, "flip", {})
    other = Patch(np.zeros((0, 3)), reversed_faces(sphere.faces[[7]]), "graft", {})
    undo = _Undo(sphere, np.arange(sphere.n_faces), 10, [(target, flip), (np.array([7]), other)])
    every = {_fingerprint(target, flip), _fingerprint(np.array([7]), other)}
    assert _reversed_by_flips(undo, every) == {_corners(sphere.faces[3]), _corners(sphere.faces[9])}
    assert _reversed_by_flips(undo, {_fingerprint(np.array([7]), other)}) == set()
    assert _corners(reversed_faces(sphere.faces[[3]])[0]) == _corners(sphere.faces[3])
