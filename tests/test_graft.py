"""The graft (repair/graft.py): the reference's surface over a hole, stitched and simplified."""
from __future__ import annotations

import numpy as np
import pytest

from polymesh import PolyMesh
from polymesh.graph import boundary_edges, nonmanifold_edges
from polymesh.sampling import sample_surface
from polymesh.triangulate import triangle_normals, triangulate
from repair.gate import ReferenceNormals, apply, check
from repair.graft import graft, graft_candidates, outlines, simplify, zipper
from repair.liepa import fill_candidates

from conftest import box_grid, grid_plane, merged_watertight, remove_faces


def _end_faces(mesh: PolyMesh, x: float) -> np.ndarray:
    """The faces of a beam along x whose centroid lies beyond x (its end)."""
    return np.flatnonzero(mesh.face_centroids()[:, 0] > x)


def _distance(points: np.ndarray, mesh: PolyMesh) -> np.ndarray:
    return ReferenceNormals(mesh).distance(points, 1.0)


def _context(mesh: PolyMesh, target: np.ndarray) -> np.ndarray:
    """Alg. 2's one ring of context round the target."""
    from polymesh.graph import grow

    return np.setdiff1d(grow(mesh, target, 1), target)


def _exact(out: PolyMesh, ref: PolyMesh, tol: float = 1e-9) -> None:
    """`out` lies on `ref` and covers it, both to within tol."""
    rng = np.random.default_rng(0)
    pts, _ = sample_surface(out, 4000, rng)
    assert _distance(pts, ref).max() < tol
    pts, _ = sample_surface(ref, 4000, rng)
    assert _distance(pts, out).max() < tol


@pytest.fixture
def beam():
    """A beam of 8 quads along x (1.6 long, 0.3 square), its reference the same box in
    finer quads (a different, denser mesh of the same surface), and the beam with its end
    lost: the cap and the last ring of sides, so the hole wraps round four corners."""
    clean = box_grid((1.6, 0.3, 0.3), (8, 1, 1))
    ref = box_grid((1.6, 0.3, 0.3), (32, 4, 4))
    return clean, ref, remove_faces(clean, _end_faces(clean, 0.6))


def test_a_lost_beam_end_is_grafted_back_exactly_where_the_liepa_fill_cuts_the_corners(beam):
    clean, ref, damaged = beam
    rn = ReferenceNormals(ref)
    target = np.flatnonzero(damaged.face_centroids()[:, 0] > 0.4)      # the ring round the hole
    context = _context(damaged, target)
    cands = graft_candidates(damaged, target, rn)
    # the piece less its ring along the loop, then the piece as cut (160 reference triangles)
    assert [p.info["reference_triangles"] for p in cands] == [128, 160]
    assert all(p.repairer == "graft" for p in cands)
    out = merged_watertight(damaged, target, context, cands[0], rn)
    _exact(out, ref)                                                        # the corners are back
    # simplified: the 5 lost quads' surface in 10 triangles, two a quad, either way
    assert [p.info["fill_faces"] for p in cands] == [10, 10]
    # every Liepa fill, moved onto the reference as it is, cuts the end's corners
    cands = fill_candidates(damaged, target, rn)
    assert cands
    for p in cands:
        merged = apply(damaged, [(target, check(damaged, target, context, p, rn)[1])])
        pts, _ = sample_surface(ref, 4000, np.random.default_rng(0))
        assert _distance(pts, merged).max() > 0.02


def test_a_jittered_beam_end_is_grafted_along_its_loop_by_slivers_not_across_the_corners(beam):
    """The beam with its vertices jittered (sigma 0.001, as the bench's damaged copies): the
    piece as cut reaches the loop, so the strip between them is slivers a jitter wide whose
    facing is noise.  Judged turned away, they made the zipper span the corners with fat
    triangles (22% of the patch off the reference); now the strip follows the loop, the
    mesh's corners snap onto the reference's, and the end comes back in 10 triangles."""
    clean, ref, damaged = beam
    rng = np.random.default_rng(3)
    damaged = PolyMesh(damaged.vertices + rng.normal(0, 1e-3, damaged.vertices.shape), damaged.faces)
    rn = ReferenceNormals(ref)
    target = np.flatnonzero(damaged.face_centroids()[:, 0] > 0.4)
    context = _context(damaged, target)
    whole = [p for p in graft_candidates(damaged, target, rn) if p.info["reference_triangles"] == 160]
    assert len(whole) == 1
    res, welded = check(damaged, target, context, whole[0], rn)
    assert res.ok, res.reason
    assert whole[0].info["fill_faces"] == 10
    out = apply(damaged, [(target, welded)])
    assert len(boundary_edges(out)) == 0 and len(nonmanifold_edges(out)) == 0
    pts, _ = sample_surface(out, 4000, np.random.default_rng(0))
    assert _distance(pts, ref).max() < 5e-3                 # on the surface to within the jitter


def test_a_fine_reference_is_cut_out_up_to_the_loop():
    """Four quads lost from a slab's top, its reference 8 times finer (triangles 0.03 across,
    a few times the gap): the piece as cut is every reference triangle over the hole, 512.
    A small triangle's inner points a fifth of the way in lay within a quarter gap of the
    mesh face across the rim, which covered it: 58 of the ring were left out."""
    clean = box_grid((1.0, 1.0, 0.2), (4, 4, 1))
    ref = box_grid((1.0, 1.0, 0.2), (32, 32, 2))
    c = clean.face_centroids()
    top = np.flatnonzero((c[:, 2] > 0) & (np.abs(c[:, 0]) < 0.3) & (np.abs(c[:, 1]) < 0.3))
    damaged = remove_faces(clean, top)
    dc = damaged.face_centroids()
    target = np.flatnonzero((dc[:, 2] > 0) & (np.abs(dc[:, :2]) < 0.6).all(1))
    rn = ReferenceNormals(ref)
    cands = graft_candidates(damaged, target, rn)
    assert [p.info["reference_triangles"] for p in cands] == [392, 512]   # less its ring, as cut
    for p in cands:
        _exact(merged_watertight(damaged, target, _context(damaged, target), p, rn), ref)


def test_the_other_side_of_a_thin_plate_does_not_cover_the_hole():
    """A plate 0.004 thick (less than the half gap a reference triangle must be off the mesh
    to count as bare) with a hole in its top: its bottom lies within that distance of the
    lost top, but faces the other way, so the top is grafted back."""
    clean = box_grid((1.0, 1.0, 0.004), (4, 4, 1))
    ref = box_grid((1.0, 1.0, 0.004), (8, 8, 1))
    c = clean.face_centroids()
    top = np.flatnonzero((c[:, 2] > 0) & (np.abs(c[:, 0]) < 0.3) & (np.abs(c[:, 1]) < 0.3))
    assert len(top) == 4
    damaged = remove_faces(clean, top)
    rn = ReferenceNormals(ref)
    target = np.flatnonzero((damaged.face_centroids()[:, 2] > 0) & (np.abs(damaged.face_centroids()[:, :2]) < 0.6).all(1))
    p = graft(damaged, target, rn)
    assert not isinstance(p, str), p
    _exact(merged_watertight(damaged, target, _context(damaged, target), p, rn), ref)


def test_a_badly_rebuilt_end_is_regrafted(beam):
    """The beam's end rebuilt as a pyramid (a fill that cut the corners): no hole, nothing
    to flip; the regraft removes the target and grafts the reference's end in its place."""
    clean, ref, _ = beam
    v = clean.vertices.copy()
    v[np.isclose(v[:, 0], 0.8)] *= [1, 0.2, 0.2]                          # the end squeezed to a point
    squeezed = PolyMesh(v, clean.faces)
    rn = ReferenceNormals(ref)
    target = _end_faces(squeezed, 0.55)
    assert graft(squeezed, target, rn) == "no hole loop"
    cands = graft_candidates(squeezed, target, rn, rebuild=True)
    assert cands and all(p.repairer == "regraft" for p in cands)
    _exact(merged_watertight(squeezed, target, _context(squeezed, target), cands[0], rn), ref)


def test_a_graft_whose_uncovered_reference_reaches_past_the_hole_is_refused(beam):
    """Where the reference has surface the mesh lacks beyond the hole too (a part the mesh
    never had), the piece the graft would cut out is not the hole's: no candidate."""
    clean, ref, _ = beam
    longer = box_grid((2.4, 0.3, 0.3), (48, 4, 4))                        # 0.4 more beam beyond the end
    longer = PolyMesh(longer.vertices + [0.4, 0, 0], longer.faces)
    damaged = remove_faces(clean, _end_faces(clean, 0.6))
    target = np.flatnonzero(damaged.face_centroids()[:, 0] > 0.4)
    why = graft(damaged, target, ReferenceNormals(longer))
    assert isinstance(why, str) and "off the nearest loop" in why


def test_simplify_leaves_a_flat_patch_with_no_interior_vertex():
    """A flat square of 8 x 8 x 2 triangles, its outline fixed: every interior vertex is
    collapsed away, the square stays covered exactly once, every triangle faces up."""
    n = 8
    xs = np.linspace(0, 1, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    idx = np.arange(X.size).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    fixed = (V[:, 0] == 0) | (V[:, 0] == 1) | (V[:, 1] == 0) | (V[:, 1] == 1)
    out = simplify(V, tris, fixed)
    assert not np.isin(out, np.flatnonzero(~fixed)).any()
    assert len(out) == fixed.sum() - 2                                     # a polygon's triangulation
    m = PolyMesh(V, out)
    nrm = triangle_normals(m)
    assert (nrm[:, 2] > 0.999).all()
    area = 0.5 * np.linalg.norm(np.cross(V[out[:, 1]] - V[out[:, 0]], V[out[:, 2]] - V[out[:, 0]]), axis=1)
    assert np.isclose(area.sum(), 1.0)
    assert len(nonmanifold_edges(m)) == 0 and len(boundary_edges(m)) == 4 * n


def test_simplify_keeps_a_corner():
    """On a box's reference triangles with nothing fixed, collapses run along faces and
    creases but never move a corner: the box keeps its eight corners and its volume."""
    box = box_grid((1.0, 1.0, 1.0), (3, 3, 3))
    tris, _ = triangulate(box)
    out = simplify(box.vertices, tris, np.zeros(box.n_vertices, bool))
    used = np.unique(out)
    corners = np.flatnonzero((np.abs(box.vertices) == 0.5).all(1))
    assert set(corners) <= set(used.tolist()) and len(out) < len(tris)
    V = box.vertices
    vol = np.einsum("ij,ij->i", V[out[:, 0]], np.cross(V[out[:, 1]], V[out[:, 2]])).sum() / 6
    assert np.isclose(vol, 1.0)
    m = PolyMesh(V, out)
    assert len(nonmanifold_edges(m)) == 0 and len(boundary_edges(m)) == 0


def test_zipper_joins_two_loops_with_one_strip():
    """A ring between a loop of 12 and an inner disk's outline of 20 (both in the plane):
    n + m triangles, all facing up, and with the disk only the loop's edges stay open."""
    n, m = 12, 20
    ta, tb = np.linspace(0, 2 * np.pi, n, endpoint=False), np.linspace(0, 2 * np.pi, m, endpoint=False) + 0.1
    PA = np.stack([np.cos(ta), np.sin(ta), np.zeros(n)], 1)
    PB = np.stack([0.8 * np.cos(tb), 0.8 * np.sin(tb), np.zeros(m)], 1)
    V = np.concatenate([PA, PB, [[0, 0, 0]]])
    A, B = np.arange(n), n + np.arange(m)
    disk = np.stack([B, np.roll(B, -1), np.full(m, n + m)], 1)            # counter-clockwise, facing up
    assert [len(c) for c in outlines(disk)] == [m]
    strip = zipper(A, PA, B, PB)
    assert len(strip) == n + m
    both = PolyMesh(V, np.concatenate([strip, disk]))
    assert (triangle_normals(both)[:, 2] > 0).all()
    assert len(nonmanifold_edges(both)) == 0
    assert set(map(tuple, np.sort(boundary_edges(both), 1).tolist())) == \
        set(map(tuple, np.sort(np.stack([A, np.roll(A, -1)], 1), 1).tolist()))


def test_outlines_refuse_a_pinch():
    """Two triangles touching at one vertex: their outline passes it twice."""
    tris = np.array([[0, 1, 2], [0, 3, 4]])
    assert outlines(tris) is None
    assert [len(c) for c in outlines(tris[:1])] == [3]


def test_the_batch_grafts_a_lost_beam_end(beam):
    """End to end (detection, regions, rounds): the lost end is repaired by the graft in the
    first round, and no face outside its region changes."""
    from pipeline.rounds import repair_mesh

    clean, ref, damaged = beam
    res = repair_mesh(damaged, ref)
    assert res.status == "repaired", res.rounds
    assert [e["fixed_by"] for e in res.rounds[0]["regions"]] == ["graft"]
    assert len(boundary_edges(res.mesh)) == 0
    _exact(res.mesh, ref, 1e-6)


def test_fit_strips_brings_a_chord_across_a_curved_reference_onto_it():
    """Two triangles across a patch of a sphere (their diagonal sagging 0.02 below it): after
    the fit every edge between new vertices has its midpoint within liepa.FIT_TOLERANCE of the
    sphere, the outline is never split, and the triangles still make one manifold sheet with
    that outline."""
    from conftest import cube_sphere
    from repair.graft import _fit_strips
    from repair.liepa import FIT_TOLERANCE

    ref = ReferenceNormals(cube_sphere(16))
    corners = np.array([[0.15, 0.15], [-0.15, 0.15], [-0.15, -0.15], [0.15, -0.15]])
    V = np.c_[corners, np.sqrt(1 - (corners ** 2).sum(1))]
    V = V / np.linalg.norm(V, axis=1, keepdims=True) * 0.999      # on the polygonal sphere's side
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    assert not ref.within(V[[0, 2]].mean(0)[None], 0.01)[0]           # the diagonal sags
    V2, t2 = _fit_strips(V, tris, ref)
    assert np.array_equal(V2[:4], V) and len(t2) > 2
    m = PolyMesh(V2, t2)
    rim = set(map(tuple, np.sort(boundary_edges(m), 1).tolist()))
    assert len(nonmanifold_edges(m)) == 0
    # the outline's four edges, each still whole (never split)
    assert rim == {(0, 1), (1, 2), (2, 3), (0, 3)}
    e = np.sort(np.concatenate([t2[:, [0, 1]], t2[:, [1, 2]], t2[:, [2, 0]]]), 1)
    inner = np.array([x for x in set(map(tuple, e.tolist())) if x not in rim])
    inner = inner[(inner >= 4).all(1)]          # between new vertices (the outline's own chords sag)
    assert len(inner) and ref.within(V2[inner].mean(1), FIT_TOLERANCE).all()


def test_a_closed_part_lost_all_but_one_face_is_grafted_back_whole():
    """A box that kept one quad: the quad's outline is a loose piece's (Liepa leaves it, its
    fill would be the quad's reversed twin), and the graft puts the other five sides back
    from the reference, exactly."""
    box = box_grid((0.8, 0.4, 0.4), (2, 1, 1))
    ref = box_grid((0.8, 0.4, 0.4), (8, 4, 4))
    rn = ReferenceNormals(ref)
    lone = remove_faces(box, np.arange(1, box.n_faces))
    assert not fill_candidates(lone, np.array([0]), rn)
    cands = graft_candidates(lone, np.array([0]), rn)
    assert cands and not cands[0].info["at_border"]
    out = merged_watertight(lone, np.array([0]), np.array([], dtype=np.int64), cands[0], rn)
    _exact(out, ref)
    assert cands[0].info["fill_faces"] == 10                                # 5 quads, two triangles each


@pytest.mark.parametrize("kept", [[0], [0, 5]])
def test_a_sheet_lost_all_but_a_corner_is_grafted_back_up_to_its_rim(kept):
    """A 4 x 4 sheet that kept its corner face (and one touching it at a vertex, in another
    region): no hole loop closes, since the hole runs into the sheet's own rim.  The graft at
    the border stitches the piece's outline to the kept faces' hole edges (both faces', joined
    at their common corner) and leaves it open along the reference's rim: the sheet is back,
    exactly, open only along its outline."""
    sheet, ref = grid_plane(4), grid_plane(16)
    rn = ReferenceNormals(ref)
    damaged = remove_faces(sheet, np.setdiff1d(np.arange(16), kept))
    target = np.array([0])
    cands = graft_candidates(damaged, target, rn)
    assert cands and cands[0].info["at_border"]
    res, welded = check(damaged, target, np.array([], dtype=np.int64), cands[0], rn)
    assert res.ok, res.reason
    out = apply(damaged, [(target, welded)])
    assert len(nonmanifold_edges(out)) == 0
    e = boundary_edges(out)
    mid = out.vertices[e].mean(1)
    assert np.all(np.isclose(np.abs(mid[:, :2]), 0.8).any(1))              # open only along the outline
    _exact(out, ref)
