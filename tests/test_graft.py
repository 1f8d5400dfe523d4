"""The graft (repair/graft.py): the reference's surface over a hole, stitched and simplified."""
from __future__ import annotations

import numpy as np
import pytest

from bench.inject import subdivide_reference
from configs import GateConfig
from polymesh import PolyMesh
from polymesh.graph import boundary_edges, nonmanifold_edges, triangle_outlines
from polymesh.sampling import sample_surface
from polymesh.triangulate import triangle_normals, triangulate
from repair.gate import apply, check
from repair.fill import fill_candidates
from repair.graft import graft, graft_candidates, grafts, zipper
from repair.reference import ReferenceQueries

from conftest import box_grid, grid_plane, merged_watertight, remove_faces


def _end_faces(mesh: PolyMesh, x: float) -> np.ndarray:
    """The faces of a beam along x whose centroid lies beyond x (its end)."""
    return np.flatnonzero(mesh.face_centroids()[:, 0] > x)


def _distance(points: np.ndarray, mesh: PolyMesh) -> np.ndarray:
    return ReferenceQueries(mesh).distance(points, 1.0)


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
    rn = ReferenceQueries(ref)
    target = np.flatnonzero(damaged.face_centroids()[:, 0] > 0.4)      # the ring round the hole
    context = _context(damaged, target)
    cands = graft_candidates(damaged, target, rn, GateConfig())
    # the piece less its ring along the loop, then the piece as cut (160 reference triangles)
    assert [p.info["reference_triangles"] for p in cands] == [128, 160]
    assert all(p.repairer == "graft" for p in cands)
    out = merged_watertight(damaged, target, context, cands[0], rn)
    _exact(out, ref)                                                        # the corners are back
    # simplified: the 5 lost quads' surface in 10 triangles, two a quad, either way
    assert [p.info["fill_faces"] for p in cands] == [10, 10]
    # every Liepa fill, moved onto the reference as it is, cuts the end's corners
    cands = fill_candidates(damaged, target, rn, GateConfig())
    assert cands
    for p in cands:
        merged = apply(damaged, [(target, check(damaged, target, context, p, rn, GateConfig())[1])])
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
    rn = ReferenceQueries(ref)
    target = np.flatnonzero(damaged.face_centroids()[:, 0] > 0.4)
    context = _context(damaged, target)
    whole = [p for p in graft_candidates(damaged, target, rn, GateConfig()) if p.info["reference_triangles"] == 160]
    assert len(whole) == 1
    res, welded = check(damaged, target, context, whole[0], rn, GateConfig())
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
    rn = ReferenceQueries(ref)
    cands = graft_candidates(damaged, target, rn, GateConfig())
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
    rn = ReferenceQueries(ref)
    target = np.flatnonzero((damaged.face_centroids()[:, 2] > 0) & (np.abs(damaged.face_centroids()[:, :2]) < 0.6).all(1))
    p = graft(damaged, target, rn, GateConfig())
    assert p is not None, grafts(damaged, target, rn, GateConfig()).why
    _exact(merged_watertight(damaged, target, _context(damaged, target), p, rn), ref)


def test_a_badly_rebuilt_end_is_regrafted(beam):
    """The beam's end rebuilt as a pyramid (a fill that cut the corners): no hole, nothing
    to flip; the regraft removes the target and grafts the reference's end in its place."""
    clean, ref, _ = beam
    v = clean.vertices.copy()
    v[np.isclose(v[:, 0], 0.8)] *= [1, 0.2, 0.2]                          # the end squeezed to a point
    squeezed = PolyMesh(v, clean.faces)
    rn = ReferenceQueries(ref)
    target = _end_faces(squeezed, 0.55)
    assert grafts(squeezed, target, rn, GateConfig()).why == "no hole loop"
    cands = graft_candidates(squeezed, target, rn, GateConfig(), rebuild=True)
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
    out = grafts(damaged, target, ReferenceQueries(longer), GateConfig())
    assert out.patches == [] and "off the nearest loop" in out.why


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
    assert [len(c) for c in triangle_outlines(disk)] == [m]
    strip = zipper(A, PA, B, PB)
    assert len(strip) == n + m
    both = PolyMesh(V, np.concatenate([strip, disk]))
    assert (triangle_normals(both)[:, 2] > 0).all()
    assert len(nonmanifold_edges(both)) == 0
    assert set(map(tuple, np.sort(boundary_edges(both), 1).tolist())) == \
        set(map(tuple, np.sort(np.stack([A, np.roll(A, -1)], 1), 1).tolist()))


def test_the_zipper_measures_each_probe_of_its_strip_triangles_once():
    """Against a reference, each of the zipper's candidate triangles is judged at its centre
    and its edges' midpoints; a midpoint is shared by up to four of them (a loop's edge by
    every triangle on it) and is measured once, and the walk is still the n + m triangle ring, facing up."""
    n, m = 12, 20
    ta, tb = np.linspace(0, 2 * np.pi, n, endpoint=False), np.linspace(0, 2 * np.pi, m, endpoint=False) + 0.1
    PA = np.stack([np.cos(ta), np.sin(ta), np.zeros(n)], 1)
    PB = np.stack([0.8 * np.cos(tb), 0.8 * np.sin(tb), np.zeros(m)], 1)
    ref = subdivide_reference(PolyMesh(np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0.0]]), np.array([[0, 1, 2, 3]])))
    rn = ReferenceQueries(ref)
    asked = []
    strip = zipper(np.arange(n), PA, n + np.arange(m), PB, rn,
                   lambda q: (asked.append(np.array(q)), rn.distance(q, 0.05))[1],
                   thin=0.0, facing_radius=GateConfig().facing_radius)
    points = np.concatenate(asked)
    # (the closed loops' first vertices come again at their ends: the seam's midpoints twice)
    assert len(points) - len(np.unique(points, axis=0)) <= n + m + 1
    triangles = n * (m + 1) + (n + 1) * m    # the grid's (a_i, a_i+1, b_j) and (a_i, b_j+1, b_j)
    assert len(points) < triangles + (n + 1) * (m + 1) + 2 * (n + m)
    assert len(strip) == n + m
    V = np.concatenate([PA, PB])
    assert (np.cross(V[strip[:, 1]] - V[strip[:, 0]], V[strip[:, 2]] - V[strip[:, 0]])[:, 2] > 0).all()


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


def test_a_closed_part_lost_all_but_one_face_is_grafted_back_whole():
    """A box that kept one quad: the quad's outline is a loose piece's (Liepa leaves it, its
    fill would be the quad's reversed twin), and the graft puts the other five sides back
    from the reference, exactly."""
    box = box_grid((0.8, 0.4, 0.4), (2, 1, 1))
    ref = box_grid((0.8, 0.4, 0.4), (8, 4, 4))
    rn = ReferenceQueries(ref)
    lone = remove_faces(box, np.arange(1, box.n_faces))
    assert not fill_candidates(lone, np.array([0]), rn, GateConfig())
    cands = graft_candidates(lone, np.array([0]), rn, GateConfig())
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
    rn = ReferenceQueries(ref)
    damaged = remove_faces(sheet, np.setdiff1d(np.arange(16), kept))
    target = np.array([0])
    # the piece's outline follows the dense reference's rim, 64 vertices the budget's
    # decimation keeps (it never moves an outline): the geometry is what is tested here
    free = GateConfig(face_budget=0)
    cands = graft_candidates(damaged, target, rn, free)
    assert cands and cands[0].info["at_border"]
    res, welded = check(damaged, target, np.array([], dtype=np.int64), cands[0], rn, free)
    assert res.ok, res.reason
    out = apply(damaged, [(target, welded)])
    assert len(nonmanifold_edges(out)) == 0
    e = boundary_edges(out)
    mid = out.vertices[e].mean(1)
    assert np.all(np.isclose(np.abs(mid[:, :2]), 0.8).any(1))              # open only along the outline
    _exact(out, ref)


@pytest.mark.parametrize("kept", [[0], [0, 5]])
def test_a_sheet_grafted_back_at_the_border_stays_low_poly(kept):
    """The same lost sheet with the default face budget: its outline left open slides along
    the reference's rim as the piece is decimated (kept vertex for vertex, the dense rim
    alone would be over the budget), and the sheet comes back flat, whole and within it."""
    sheet, ref = grid_plane(4), grid_plane(16)
    rn = ReferenceQueries(ref)
    damaged = remove_faces(sheet, np.setdiff1d(np.arange(16), kept))
    target = np.array([0])
    cfg = GateConfig()
    cands = graft_candidates(damaged, target, rn, cfg)
    assert cands and cands[0].info["at_border"] and cands[0].info["decimated"]
    res, welded = check(damaged, target, np.array([], dtype=np.int64), cands[0], rn, cfg)
    assert res.ok, res.reason
    assert cands[0].info["fill_faces"] <= 10 < res.face_budget      # a handful of large flat triangles, of 400
    out = apply(damaged, [(target, welded)])
    assert len(nonmanifold_edges(out)) == 0
    mid = out.vertices[boundary_edges(out)].mean(1)
    assert np.all(np.isclose(np.abs(mid[:, :2]), 0.8).any(1))              # open only along the outline
    tri, _ = triangulate(out)
    n = np.cross(out.vertices[tri[:, 1]] - out.vertices[tri[:, 0]], out.vertices[tri[:, 2]] - out.vertices[tri[:, 0]])
    assert np.isclose(np.abs(out.vertices[:, 2]).max(), 0.0) and (n[:, 2] > 0).all()
    assert np.isclose(0.5 * n[:, 2].sum(), 1.6 ** 2)                       # the whole square, once
