"""Alg. 3: the quality gate and the merge (repair/gate.py), flip-back and the Liepa fill."""
from __future__ import annotations

import numpy as np
import pytest

from configs import GateConfig
from polymesh import PolyMesh
from polymesh.graph import bfs_rings, boundary_edges, grow
from repair.flip import flip_back
from repair.gate import Patch, ReferenceNormals, apply, check
from repair.liepa import fill_candidates, fill_holes, fill_region, triangulate_loop

from conftest import cube_sphere, flip_faces, merged_watertight, remove_faces


@pytest.fixture(scope="module")
def ref():
    return cube_sphere(6)


@pytest.fixture(scope="module")
def normals(ref):
    return ReferenceNormals(ref)


def region(mesh, seed=20, rings=2):
    t = grow(mesh, [seed], rings)
    c = np.concatenate(bfs_rings(mesh, t, 1)[1:])
    return t, c


def test_the_unchanged_target_passes(ref, normals):
    t, c = region(ref)
    res, _ = check(ref, t, c, Patch(np.zeros((0, 3)), ref.faces[t]), normals)
    assert res.ok and res.overflow == 0.0 and res.reason == ""


def test_gate_rejects_an_overflowing_patch(ref, normals):
    t, c = region(ref)
    far = np.setdiff1d(np.arange(ref.n_faces), np.concatenate([t, c]))[:6]  # faces of K
    patch = Patch(np.zeros((0, 3)), np.concatenate([ref.faces[t], ref.faces[far][:, ::-1]]))
    res, _ = check(ref, t, c, patch, normals, GateConfig(forbid_new_nonmanifold=False))
    assert not res.ok and res.reason.startswith("overflow") and res.overflow > 0.01


def test_gate_rejects_an_unmatched_boundary_vertex(ref, normals):
    t, c = region(ref)
    from polymesh.graph import region_boundary_vertices
    bd = region_boundary_vertices(ref, t)
    f = ref.faces[t].copy()
    moved = ref.vertices[bd[0]] * 1.001                      # 1e-3 away: beyond tau_weld
    f[f == bd[0]] = ref.n_vertices                           # a new vertex instead of the rim one
    res, _ = check(ref, t, c, Patch(moved[None], f), normals)
    assert not res.ok and res.unmatched == 1 and "boundary" in res.reason


def test_weld_snaps_vertices_within_tau_weld(ref, normals):
    t, c = region(ref)
    from polymesh.graph import region_boundary_vertices
    bd = region_boundary_vertices(ref, t)
    f = ref.faces[t].copy()
    f[f == bd[0]] = ref.n_vertices
    near = ref.vertices[bd[0]] + 1e-7
    res, welded = check(ref, t, c, Patch(near[None], f), normals)
    assert res.ok and len(welded.vertices) == 0 and np.array_equal(np.sort(welded.faces, 1), np.sort(ref.faces[t], 1))


def test_gate_rejects_an_inverted_face(ref, normals):
    t, c = region(ref)
    f = ref.faces[t].copy()
    f[3] = f[3][::-1]
    res, _ = check(ref, t, c, Patch(np.zeros((0, 3)), f), normals, GateConfig(forbid_new_misoriented=False))
    assert not res.ok and res.inverted == 1 and "reference" in res.reason


def test_a_turned_away_sliver_narrower_than_a_pixel_is_not_judged_by_its_facing(ref, normals):
    """A patch whose quad takes a vertex m just off one of its edges, on the far side, and a
    sliver (v0, v1, m) to close the edge: wound with its neighbours, yet turned away from the
    reference by its 2e-4 of width (a strip's sliver between a loop and a jittered corner).
    Under GateConfig.sliver_width its facing is not judged; 0.01 wide, it is."""
    t, c = region(ref)
    f = ref.faces[t].copy()
    v0, v1 = f[3][0], f[3][1]
    P = ref.vertices
    n = np.cross(P[f[3][1]] - P[f[3][0]], P[f[3][2]] - P[f[3][0]])
    out_dir = np.cross(P[v1] - P[v0], n)                    # in the quad's plane, away from it
    out_dir /= np.linalg.norm(out_dir)
    for width, ok in ((2e-4, True), (1e-2, False)):
        m = (P[v0] + P[v1]) / 2 + width * out_dir
        quads = np.pad(f, ((0, 0), (0, 1)), constant_values=-1)
        quads[3] = [v0, ref.n_vertices, v1, f[3][2], f[3][3]]
        sliver = [v0, v1, ref.n_vertices, -1, -1]
        res, _ = check(ref, t, c, Patch(m[None], np.concatenate([quads, [sliver]])), normals)
        assert res.ok == ok, (width, res.reason)
        if not ok:
            assert res.inverted == 1 and "turned away" in res.reason


def test_gate_rejects_a_face_wound_against_its_neighbours_where_the_reference_cannot_tell(ref):
    """A two-sided reference (both windings present) cannot say a reversed face is wrong;
    its windings disagreeing with its untouched neighbours can.  Flipping back a face that
    was reversed removes such edges and passes."""
    two_sided = ReferenceNormals(PolyMesh(ref.vertices, np.concatenate([ref.faces, ref.faces[:, ::-1]])))
    t, c = region(ref)
    f = ref.faces[t].copy()
    f[3] = f[3][::-1]
    res, _ = check(ref, t, c, Patch(np.zeros((0, 3)), f), two_sided)
    assert not res.ok and res.new_misoriented == 4 and res.inverted == 0, res.reason
    bad = flip_faces(ref, [t[3]])
    res, _ = check(bad, t, c, Patch(np.zeros((0, 3)), ref.faces[t]), two_sided)
    assert res.ok, res.reason


def test_gate_rejects_new_open_edges(ref, normals):
    t, c = region(ref)
    res, _ = check(ref, t, c, Patch(np.zeros((0, 3)), ref.faces[t][1:]), normals, GateConfig(require_boundary=False))
    assert not res.ok and res.new_open > 0


def test_merge_leaves_faces_outside_the_target_identical(ref):
    t, _ = region(ref)
    new_v = ref.vertices[ref.faces[t[0]]].mean(0, keepdims=True)
    patch = Patch(new_v, np.array([[ref.faces[t[0], 0], ref.faces[t[0], 1], ref.n_vertices, -1]]))
    out = apply(ref, [(t, patch)])
    keep = np.setdiff1d(np.arange(ref.n_faces), t)
    assert np.array_equal(out.faces[:len(keep)], ref.faces[keep])         # same faces, same order
    assert np.array_equal(out.vertices[:ref.n_vertices], ref.vertices)     # bit-identical
    assert out.n_faces == len(keep) + 1 and np.allclose(out.vertices[-1], new_v[0])


def test_liepa_closes_a_hole_and_passes_the_gate(ref, normals):
    holed = remove_faces(ref, [40, 41, 46])
    rim = np.unique(np.concatenate([ref.faces[40], ref.faces[41], ref.faces[46]]))
    seeds = [i for i in range(holed.n_faces) if np.isin(holed.faces[i], rim).any()]
    t = grow(holed, seeds, 1)
    c = np.concatenate(bfs_rings(holed, t, 1)[1:])
    p = fill_holes(holed, t)
    assert p is not None and p.info["filled_loops"] == 1
    res, w = check(holed, t, c, p, normals)
    assert res.ok
    out = apply(holed, [(t, w)])
    assert len(boundary_edges(holed)) == 8 and len(boundary_edges(out)) == 0


def test_liepa_region_fill_is_watertight(ref, normals):
    t, c = region(ref, rings=1)
    p = fill_region(ref, t)
    out = apply(ref, [(t, p)])
    assert len(boundary_edges(out)) == 0 and len(p.vertices) == 0


def test_triangulate_loop_of_a_planar_polygon_covers_it():
    ang = np.linspace(0, 2 * np.pi, 9)[:-1]
    P = np.stack([np.cos(ang), np.sin(ang), np.zeros(8)], 1)
    tri = triangulate_loop(P, np.tile([0, 0, 1.0], (8, 1)))
    area = 0.5 * np.linalg.norm(np.cross(P[tri[:, 1]] - P[tri[:, 0]], P[tri[:, 2]] - P[tri[:, 0]]), axis=1).sum()
    assert len(tri) == 6 and np.isclose(area, 0.5 * 8 * np.sin(2 * np.pi / 8))
    n = np.cross(P[tri[:, 1]] - P[tri[:, 0]], P[tri[:, 2]] - P[tri[:, 0]])
    assert (n[:, 2] > 0).all()                                 # loop orientation kept


def test_flip_back_repairs_flipped_faces(ref, normals):
    bad = flip_faces(ref, [20, 21])
    t, c = region(bad, seed=20, rings=2)
    p = flip_back(bad, t, normals, 0.01)
    assert p is not None and p.info["flipped"] == 2
    res, w = check(bad, t, c, p, normals)
    assert res.ok
    out = apply(bad, [(t, w)])
    keep = np.setdiff1d(np.arange(bad.n_faces), t)
    assert np.array_equal(out.faces[:len(keep)], bad.faces[keep])
    assert flip_back(ref, t, normals, 0.01) is None                 # nothing inverted: not applicable


def test_gate_never_closes_an_opening_the_reference_has_too():
    opened = remove_faces(cube_sphere(6), [40, 41, 46])      # an intended opening, in both
    normals = ReferenceNormals(opened)
    rim = np.unique(np.concatenate([cube_sphere(6).faces[i] for i in (40, 41, 46)]))
    seeds = [i for i in range(opened.n_faces) if np.isin(opened.faces[i], rim).any()]
    t = grow(opened, seeds, 1)
    c = np.concatenate(bfs_rings(opened, t, 1)[1:])
    p = fill_holes(opened, t)
    res, _ = check(opened, t, c, p, normals)
    assert not res.ok and "off the reference" in res.reason and res.off_reference > 0.05
    assert fill_holes(opened, t, normals) is None and fill_candidates(opened, t, normals) == []


def test_a_hole_is_filled_and_an_opening_beside_it_left_open():
    """Both loops run along the target; the reference has the opening but not the hole."""
    full = cube_sphere(12)
    opening = grow(full, [12 * 6 + 3], 1)
    reference = remove_faces(full, opening)
    hole = grow(full, [12 * 6 + 8], 1)
    damaged = remove_faces(full, np.concatenate([opening, hole]))
    ref_n = ReferenceNormals(reference)
    rim = np.unique(full.faces[np.concatenate([opening, hole])])
    seeds = [i for i in range(damaged.n_faces) if np.isin(damaged.faces[i], rim).any()]
    t = grow(damaged, seeds, 1)
    assert fill_holes(damaged, t).info["filled_loops"] == 2
    p = fill_holes(damaged, t, ref_n)
    assert p.info["filled_loops"] == 1 and p.info["left_open"] == 1
    c = np.concatenate(bfs_rings(damaged, t, 1)[1:])
    res, w = check(damaged, t, c, p, ref_n)
    assert res.ok, res.reason
    out = apply(damaged, [(t, w)])
    assert len(boundary_edges(out)) == len(boundary_edges(reference))   # the opening's rim only


def test_refine_splits_interior_chords_only_and_keeps_the_loop():
    from repair.liepa import refine
    ang = np.linspace(0, 2 * np.pi, 13)[:-1]
    P = np.stack([np.cos(ang), np.sin(ang), np.zeros(12)], 1)
    tri = triangulate_loop(P, np.tile([0, 0, 1.0], (12, 1)))
    new_v, out = refine(P, tri, max_edge=0.6, levels=6)
    allv = np.concatenate([P, new_v])
    e = np.sort(np.stack([out, np.roll(out, -1, axis=1)], 2).reshape(-1, 2), 1)
    uniq, cnt = np.unique(e, axis=0, return_counts=True)
    loop = np.sort(np.stack([np.arange(12), (np.arange(12) + 1) % 12], 1), 1)
    assert sorted(map(tuple, uniq[cnt == 1].tolist())) == sorted(map(tuple, loop.tolist()))  # rim = loop
    assert (cnt <= 2).all()                                             # no T-junction, manifold
    inner = uniq[cnt == 2]
    assert np.linalg.norm(allv[inner[:, 0]] - allv[inner[:, 1]], axis=1).max() <= 0.6
    n = np.cross(allv[out[:, 1]] - allv[out[:, 0]], allv[out[:, 2]] - allv[out[:, 0]])
    assert (n[:, 2] > 0).all()                                          # winding kept
    area = 0.5 * np.linalg.norm(n, axis=1).sum()
    assert np.isclose(area, 0.5 * 12 * np.sin(2 * np.pi / 12))         # same surface, subdivided


def test_liepa_fill_follows_a_curved_reference():
    """A 13-face hole in a quad sphere, the reference a fine sphere: the flat fill cuts the
    chord and the gate refuses it; with the reference its new vertices lie on it and it passes."""
    from polymesh.proximity import distance_to_triangles
    from polymesh.triangulate import triangulate
    coarse = cube_sphere(12)
    fine = cube_sphere(48)
    fine_n = ReferenceNormals(fine)
    hole = grow(coarse, [12 * 6 + 6], 2)
    holed = remove_faces(coarse, hole)
    rim = np.unique(coarse.faces[hole])
    seeds = [i for i in range(holed.n_faces) if np.isin(holed.faces[i], rim).any()]
    t = grow(holed, seeds, 1)
    c = np.concatenate(bfs_rings(holed, t, 1)[1:])
    flat, onref = fill_holes(holed, t), fill_holes(holed, t, fine_n)
    assert len(flat.vertices) == 0 and len(onref.vertices) > 0
    tris, _ = triangulate(fine)
    d = distance_to_triangles(onref.vertices, fine.vertices, tris)
    assert d.max() < 1e-6                                               # on the reference
    assert not check(holed, t, c, flat, fine_n)[0].ok
    res, w = check(holed, t, c, onref, fine_n)
    assert res.ok, res.reason
    out = apply(holed, [(t, w)])
    assert len(boundary_edges(out)) == 0
    cands = fill_candidates(holed, t, fine_n)
    assert [p.info["projection"] for p in cands] == ["closest", "normal"]   # the flat one is off it
    along = cands[1]
    n = len(holed.faces[t])
    assert np.array_equal(along.faces[:n], onref.faces[:n])              # the target, then a fill
    assert distance_to_triangles(along.vertices, fine.vertices, tris).max() < 1e-6
    assert check(holed, t, c, along, fine_n)[0].ok


@pytest.mark.parametrize("outer", ["reversed", "same", "coincident"])
def test_facing_sees_both_layers_of_a_two_sided_sheet(outer):
    # A reference sheet plus its reversed copy 1e-7 above or below it (closer than Embree steps) or on it (own vertices, as an
    # exporter writes a two-sided leaf): neither winding of a mesh face on it is inside out.
    from conftest import grid_plane
    from polymesh import PolyMesh
    from polymesh.facing import inverted_faces

    sheet = grid_plane(4)
    n = sheet.n_vertices
    back = np.array([np.r_[f[f >= 0][::-1] + n, f[f < 0]] for f in sheet.faces])
    lift = np.array([0.0, 0.0, {"reversed": 1e-7, "same": -1e-7, "coincident": 0.0}[outer]])
    two_sided = ReferenceNormals(PolyMesh(np.concatenate([sheet.vertices, sheet.vertices + lift]),
                                          np.concatenate([sheet.faces, back])))
    flipped = flip_faces(sheet, np.arange(sheet.n_faces))
    for mesh in (sheet, flipped):
        assert not inverted_faces(mesh, two_sided, GateConfig().facing_radius).any()
    # against the one-sided sheet, the flipped copy is inside out everywhere
    assert inverted_faces(flipped, ReferenceNormals(sheet), GateConfig().facing_radius).all()


@pytest.mark.parametrize("bite", [[24], [24, 32]])
def test_a_bite_out_of_a_sheets_border_is_filled_up_to_the_border(bite):
    """The hole's rim and the sheet's outline are one open loop; only the part of it the
    reference does not share is filled, closed by a chord along the reference's rim."""
    from conftest import grid_plane
    from polymesh.sampling import sample_surface
    from repair.gate import ReferenceNormals as Ref

    clean = grid_plane(8)                      # face 8 i + j; j = 0 is the border y = -0.8
    damaged = remove_faces(clean, bite)
    ref_n = Ref(clean)
    rim = np.unique(clean.faces[bite])
    seeds = [i for i in range(damaged.n_faces) if np.isin(damaged.faces[i], rim).any()]
    t = grow(damaged, seeds, 1)
    c = np.concatenate(bfs_rings(damaged, t, 1)[1:])
    assert fill_holes(damaged, t, ref_n) is None or fill_holes(damaged, t, ref_n).info["filled_loops"] == 1
    cands = fill_candidates(damaged, t, ref_n)
    assert cands
    res, w = check(damaged, t, c, cands[0], ref_n)
    assert res.ok, res.reason
    out = apply(damaged, [(t, w)])
    open_out = boundary_edges(out)
    assert ref_n.along_rim(out.vertices, open_out, 1e-3).all()         # open only where the sheet ends
    if len(bite) == 1:   # the chord is the removed face's own border edge: the clean outline exactly
        key = lambda e: set(map(tuple, np.sort(e, 1).tolist()))
        assert key(open_out) == key(boundary_edges(clean))
    pts, _ = sample_surface(clean, 2000, np.random.default_rng(0), faces=bite)
    tris, _ = __import__("polymesh.triangulate", fromlist=["triangulate"]).triangulate(out)
    from polymesh.proximity import distance_to_triangles
    assert distance_to_triangles(pts, out.vertices, tris).max() < 1e-9      # the bite is covered


@pytest.mark.parametrize("band,sides", [([3], "both"), ([3, 4], "both"), ([3, 4], "one")])
def test_a_band_cut_across_a_sheet_is_bridged_along_the_reference_rim(band, sides):
    """A band of columns removed right across a sheet leaves two pieces, each with a chain of
    hole edges between two points of the outline: neither chain closes back to itself along
    the reference's rim, but the two close through each other (the rim crossing the cut on
    both sides), also when the region holds one side's faces only (the other side's points
    may map elsewhere).  The fill joins the pieces into one, open only where the sheet ends,
    and covers the band."""
    from conftest import grid_plane
    from polymesh.graph import connected_components

    clean = grid_plane(8)                      # face 8 i + j, i the column
    cut = [8 * i + j for i in band for j in range(8)]
    damaged = remove_faces(clean, cut)
    assert len(connected_components(damaged)) == 2
    rim = np.unique(clean.faces[cut])
    seeds = [i for i in range(damaged.n_faces) if np.isin(damaged.faces[i], rim).any()]
    if sides == "one":
        left = connected_components(damaged)[0]
        seeds = [i for i in seeds if i in set(left.tolist())]
    out = _check_fill(clean, damaged, seeds)
    assert len(connected_components(out)) == 1
    assert ReferenceNormals(clean).along_rim(out.vertices, boundary_edges(out), 1e-3).all()
    assert _covered(clean, cut, out) < 1e-3


@pytest.mark.parametrize("kept_corner", [None, 36])
def test_a_hole_round_a_loose_face_is_filled_as_a_ring_round_it(kept_corner):
    """A hole grown round a face leaves it floating inside (every edge open), on its own or
    pinched to the hole's rim at a corner.  The fill is a ring joining the hole's rim and the
    face's outline: the merged sheet is open only along its outline, the face kept as it is,
    the hole covered; a fill that ignored the face would lie over it."""
    from conftest import grid_plane

    clean = grid_plane(8)                      # face 8 i + j; the loose one is 27
    ring = [f for f in (18, 19, 20, 26, 28, 34, 35, 36) if f != kept_corner]
    damaged = remove_faces(clean, ring)
    keep = np.setdiff1d(np.arange(clean.n_faces), ring)
    island = int(np.flatnonzero(keep == 27)[0])
    rim = np.unique(clean.faces[ring])
    seeds = [i for i in range(damaged.n_faces) if i != island and np.isin(damaged.faces[i], rim).any()]
    out = _check_fill(clean, damaged, seeds)
    assert any((f == damaged.faces[island]).all() for f in out.faces)     # the loose face, as it was
    key = lambda e: set(map(tuple, np.sort(e, 1).tolist()))
    assert key(boundary_edges(out)) == key(boundary_edges(clean))
    assert _covered(clean, ring, out) < 1e-3


def _check_fill(clean, damaged, seeds):
    """Liepa's candidates for the region around `seeds`, gated; the merged mesh."""
    from bench.inject import subdivide_reference

    ref_n = ReferenceNormals(subdivide_reference(clean))
    t = grow(damaged, seeds, 1)
    c = np.concatenate(bfs_rings(damaged, t, 1)[1:])
    cands = fill_candidates(damaged, t, ref_n)
    assert cands, "no fill proposed"
    res, w = check(damaged, t, c, cands[0], ref_n)
    assert res.ok, res.reason
    return apply(damaged, [(t, w)])


def _covered(clean, faces, out) -> float:
    from polymesh.proximity import distance_to_triangles
    from polymesh.sampling import sample_surface
    from polymesh.triangulate import triangulate

    pts, _ = sample_surface(clean, 2000, np.random.default_rng(0), faces=faces)
    tris, _ = triangulate(out)
    return float(distance_to_triangles(pts, out.vertices, tris).max())


def test_a_bitten_off_tip_is_rebuilt_along_the_reference_rim():
    """The tip stood beyond the sheet's outline: the one exposed edge is all the mesh has of
    its rim, and the reference's rim says where the rest ran (around the apex)."""
    from conftest import grid_plane
    from polymesh import PolyMesh

    sheet = grid_plane(4)                                   # vertex 5 i + j, face 4 i + j
    apex = sheet.n_vertices
    v = np.concatenate([sheet.vertices, [[-0.2, -1.0, 0.0]]])
    tip = [[10, 5, apex, -1]]                                # on the border edge (1,0)-(2,0), wound as the sheet
    clean = PolyMesh(v, np.concatenate([np.pad(sheet.faces, ((0, 0), (0, 0))), tip]))
    damaged = remove_faces(clean, [clean.n_faces - 1])
    out = _check_fill(clean, damaged, [4])
    assert _covered(clean, [clean.n_faces - 1], out) < 1e-9  # the tip is back, apex and all
    rim = ReferenceNormals(clean)
    assert rim.along_rim(out.vertices, boundary_edges(out), 1e-3).all()   # open only along the outline


def test_a_hole_touching_the_outline_at_a_vertex_is_filled():
    """A triangle with one vertex on the border and no edge on it: its rim and the outline
    meet at that vertex, where chaining the whole rim is ambiguous."""
    from conftest import grid_plane
    from polymesh import PolyMesh

    q = grid_plane(8).faces
    tri = np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], 1).reshape(-1, 3)   # quad k -> faces 2k, 2k + 1
    clean = PolyMesh(grid_plane(8).vertices, tri)
    hole = 2 * 24 + 1                                       # quad (3, 0)'s second triangle: vertex (3, 0) on the border
    assert np.isin(clean.faces[hole], boundary_edges(clean)).sum() == 1
    damaged = remove_faces(clean, [hole])
    out = _check_fill(clean, damaged, [hole - 1, hole + 1])
    key = lambda e: set(map(tuple, np.sort(e, 1).tolist()))
    assert key(boundary_edges(out)) == key(boundary_edges(clean))    # the outline, exactly
    assert _covered(clean, [hole], out) < 1e-9
    # each of the hole's rim edges is filled once, and nothing else is
    from bench.inject import subdivide_reference
    from repair.liepa import _target_loops

    loops = _target_loops(damaged, grow(damaged, [hole - 1, hole + 1], 1), ReferenceNormals(subdivide_reference(clean)))
    filled = [frozenset(e) for t, lp, _ in loops if t is not None for e in zip(lp, lp[1:] + lp[:1])]
    assert len(filled) == len(set(filled)) == 3


def test_a_slit_the_reference_has_too_is_never_closed():
    """A narrow opening: a fill across it would lie within reference_gap of the reference on
    both sides, so only the rim tells that the reference is open there too."""
    from conftest import narrow_column_plane
    from polymesh.sampling import sample_surface

    sheet = narrow_column_plane(0.007)
    opened = remove_faces(sheet, [3 * 8 + 4])               # in the mesh and in its reference
    ref_n = ReferenceNormals(opened)
    t = grow(opened, [3 * 8 + 3], 2)
    plain = fill_holes(opened, t)                             # no reference: the slit is filled
    fill = plain.faces[len(t):]
    pts, _ = sample_surface(PolyMesh(opened.vertices, fill), 500, np.random.default_rng(0))
    assert (ref_n.distance(pts, 0.05) <= GateConfig().reference_gap).all()   # all "on the reference"
    assert fill_holes(opened, t, ref_n) is None and fill_candidates(opened, t, ref_n) == []


def test_two_holes_touching_at_a_vertex_are_both_filled():
    """A bowtie: two removed quads share one corner, whose vertex then has two outgoing rim
    edges; each hole keeps its own loop (the fan around that vertex says which edge follows
    which), where chaining by vertex alone is ambiguous."""
    from conftest import grid_plane

    clean = grid_plane(8)                                   # face 8 i + j, vertex 9 i + j
    damaged = remove_faces(clean, [18, 27])                 # quads (2, 2) and (3, 3) share vertex 30
    he = boundary_edges(damaged)
    assert (np.bincount(he[:, 0]) == 2).sum() == 1          # the pinch
    seeds = [f for f in range(damaged.n_faces) if np.isin(damaged.faces[f], [30]).any()]
    out = _check_fill(clean, damaged, seeds)
    key = lambda e: set(map(tuple, np.sort(e, 1).tolist()))
    assert key(boundary_edges(out)) == key(boundary_edges(clean))    # the outline, exactly
    assert _covered(clean, [18, 27], out) < 1e-9


@pytest.mark.parametrize("banned", [(0, 2), (1, 3)])
def test_a_fill_chord_never_doubles_a_mesh_edge(banned):
    """A chord of the fill that a mesh edge already joins would make that edge non-manifold."""
    P = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    for taken in ([banned], None):
        t = triangulate_loop(P, taken=None if taken is None else np.array(taken))
        chords = {tuple(sorted(e)) for tri in t.tolist() for e in zip(tri, tri[1:] + tri[:1])} - {
            (0, 1), (1, 2), (2, 3), (0, 3)}
        assert len(t) == 2 and len(chords) == 1
        if taken is not None:
            assert chords != {banned}


def test_a_bite_out_of_a_round_outline_is_rebuilt_to_within_the_reference_gap():
    """A disk's 45-degree sector bitten out: the rebuilt outline follows the reference's rim
    to within the gate's reference_gap (a chord across the sector would bulge 0.038 in)."""
    from polymesh import PolyMesh

    n = 64
    a = 2 * np.pi * np.arange(n) / n
    v = np.concatenate([[[0, 0, 0]], 0.5 * np.stack([np.cos(a), np.sin(a), 0 * a], 1)])
    fan = np.stack([np.zeros(n, np.int64), 1 + np.arange(n), 1 + (np.arange(n) + 1) % n], 1)
    clean = PolyMesh(v, fan)
    bite = list(range(8))
    damaged = remove_faces(clean, bite)
    out = _check_fill(clean, damaged, [0, 1, damaged.n_faces - 1])
    key = lambda e: set(map(tuple, np.sort(e, 1).tolist()))
    assert not any(0 in e for e in key(boundary_edges(out)))        # the centre is inside again
    assert _covered(clean, bite, out) < 0.006


def test_refill_rebuilds_a_crumpled_region_on_the_reference(ref, normals):
    """A region whose interior vertices were pushed in and out (a crumpled earlier fill):
    nothing to fill, nothing to flip; the refill removes it and rebuilds it on the reference,
    watertight, with every other face untouched."""
    from repair.liepa import refill_candidates

    t, c = region(ref, seed=20, rings=2)
    inner = np.setdiff1d(np.unique(ref.faces[t]), np.unique(ref.faces[np.setdiff1d(np.arange(ref.n_faces), t)]))
    assert len(inner) >= 4
    v = ref.vertices.copy()
    v[inner] *= (1 + 0.15 * (-1.0) ** np.arange(len(inner)))[:, None]
    crumpled = PolyMesh(v, ref.faces)
    cands = refill_candidates(crumpled, t, normals)
    assert cands and all(p.repairer == "refill" for p in cands)
    out = merged_watertight(crumpled, t, c, cands[0], normals)
    keep = np.setdiff1d(np.arange(ref.n_faces), t)
    new = PolyMesh(out.vertices, out.faces[len(keep):])
    from polymesh.sampling import sample_surface

    pts, _ = sample_surface(new, 2000, np.random.default_rng(0))
    d, g = normals.distance(pts, 0.2), GateConfig()
    assert (d > g.reference_gap).mean() <= g.max_off_reference and d.max() < 2 * g.reference_gap  # on it
    pts, _ = sample_surface(PolyMesh(crumpled.vertices, crumpled.faces[t]), 2000, np.random.default_rng(0))
    assert normals.distance(pts, 0.2).max() > 0.1                                  # it was far off


def test_refill_leaves_a_region_at_the_outline_alone():
    from conftest import grid_plane
    from repair.liepa import refill_candidates

    sheet = grid_plane(8)
    assert refill_candidates(sheet, grow(sheet, [0], 1), ReferenceNormals(sheet)) == []
    assert refill_candidates(sheet, grow(sheet, [27], 1), ReferenceNormals(sheet))      # interior: rebuilt


def test_a_fill_on_a_curved_reference_is_split_until_its_edges_lie_on_it():
    """Interior fill edges whose midpoint runs off the curved reference by more than
    FIT_TOLERANCE are split and their midpoints moved onto it (the detector reads a chord
    across a curved shell as a hole); without that, 41% of them stay off here."""
    from repair import liepa

    coarse, fine = cube_sphere(6), cube_sphere(48)
    fine_n = ReferenceNormals(fine)
    holed = remove_faces(coarse, grow(coarse, [6 * 3 + 3], 1))
    rim = np.unique(coarse.faces[grow(coarse, [6 * 3 + 3], 1)])
    t = grow(holed, [i for i in range(holed.n_faces) if np.isin(holed.faces[i], rim).any()], 1)
    p = fill_holes(holed, t, fine_n)
    fill = p.faces[len(t):, :3]
    v = np.concatenate([holed.vertices, p.vertices])
    e, cnt = np.unique(np.sort(np.stack([fill, np.roll(fill, -1, 1)], 2).reshape(-1, 2), 1),
                       axis=0, return_counts=True)
    mid = v[e[cnt == 2]].mean(1)
    assert (fine_n.distance(mid, 0.2) > liepa.FIT_TOLERANCE).mean() < 0.1


def test_a_fill_between_stacked_cards_is_not_overflow_where_the_reference_is_stacked_too():
    """Two same-facing leaf cards 0.002 apart (closer than eps_ovf), the top one holed: its
    fill lies within eps_ovf of the lower card everywhere, as the clean top card did.  The
    paper's test refuses it; counting only points where the reference has one surface, it
    passes (and a patch laid over the lower card alone would still overflow)."""
    from bench.inject import subdivide_reference
    from conftest import grid_plane
    from polymesh import PolyMesh

    a = grid_plane(8)
    b = PolyMesh(a.vertices + [0, 0, -0.002], a.faces)
    clean = PolyMesh(np.concatenate([a.vertices, b.vertices]), np.concatenate([a.faces, b.faces + a.n_vertices]))
    holed = remove_faces(clean, [27])
    ref_n = ReferenceNormals(subdivide_reference(clean))
    t = grow(holed, [26], 1)
    t = t[t < 63]                                                # the top card's faces only
    c = np.concatenate(bfs_rings(holed, t, 1)[1:])
    c = c[c < 63]
    p = fill_candidates(holed, t, ref_n)[0]
    absolute = GateConfig(relative_overflow=False)               # not even the no-edit allowance
    res = check(holed, t, c, p, ref_n, absolute)[0]
    assert res.ok and res.overflow == 0, res.reason
    res = check(holed, t, c, p, ref_n, absolute.override(layered_overflow=False))[0]
    assert not res.ok and res.reason.startswith("overflow") and res.overflow > 0.9
    single = ReferenceNormals(subdivide_reference(remove_faces(clean, np.arange(63))))   # the lower card only
    res = check(holed, t, c, p, single, absolute)[0]
    assert not res.ok and res.reason.startswith("overflow")


def test_a_fill_on_a_part_that_overlaps_another_coplanar_is_not_overflow_where_the_reference_has_both():
    """Two coplanar quad sheets that overlap (wheels whose caps pass through each other), the
    top one holed: its fill lies on the other sheet, as the clean one did.  Rays cast along
    the normal see one surface there (Embree steps over the coincident one), so only counting
    the reference's parts near the point excuses it; a reference with the other sheet alone
    still refuses the same fill."""
    from bench.inject import subdivide_reference
    from conftest import grid_plane
    from polymesh import PolyMesh
    from repair.gate import reference_layers

    a = grid_plane(8)
    b = PolyMesh(a.vertices + [0.1, 0.05, 0.0], a.faces)         # no corner of b on a corner of a
    clean = PolyMesh(np.concatenate([a.vertices, b.vertices]), np.concatenate([a.faces, b.faces + a.n_vertices]))
    holed = remove_faces(clean, [27])
    ref_n = ReferenceNormals(subdivide_reference(clean))
    t = grow(holed, [26], 1)
    t = t[t < 63]
    c = np.concatenate(bfs_rings(holed, t, 1)[1:])
    c = c[c < 63]
    p = fill_candidates(holed, t, ref_n)[0]
    on_fill = holed.vertices[holed.faces[26]].mean(0) + [0.2, 0, 0]   # in the hole, on b
    assert reference_layers(ref_n, on_fill[None], np.array([[0, 0, 1.0]]), 2 / 256).tolist() == [1]
    assert ref_n.parts_within(on_fill[None], 2 / 256).tolist() == [2]
    absolute = GateConfig(relative_overflow=False)
    res = check(holed, t, c, p, ref_n, absolute)[0]
    assert res.ok and res.overflow == 0, res.reason
    res = check(holed, t, c, p, ref_n, absolute.override(layered_overflow=False))[0]
    assert not res.ok and res.reason.startswith("overflow")
    single = ReferenceNormals(subdivide_reference(remove_faces(clean, np.arange(64))))   # b alone
    res = check(holed, t, c, p, single, absolute)[0]
    assert not res.ok and res.reason.startswith("overflow")


def test_parts_within_counts_parts_not_triangles_and_merges_coincident_corners():
    from conftest import grid_plane
    from polymesh import PolyMesh
    from polymesh.triangulate import triangulate

    a = grid_plane(2)
    tris, _ = triangulate(a)
    soup = PolyMesh(a.vertices[tris].reshape(-1, 3), np.arange(3 * len(tris)).reshape(-1, 3))   # corners duplicated
    far = PolyMesh(soup.vertices + [0, 0, 0.5], soup.faces)
    two = PolyMesh(np.concatenate([soup.vertices, far.vertices]),
                   np.concatenate([soup.faces, far.faces + soup.n_vertices]))
    p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.25], [0.1, 0.1, 0.49], [5.0, 0, 0]])
    assert ReferenceNormals(soup).parts_within(p, 0.02).tolist() == [1, 0, 0, 0]
    assert ReferenceNormals(two).parts_within(p, 0.02).tolist() == [1, 0, 1, 0]
    assert ReferenceNormals(two).parts_within(p, 0.3).tolist() == [1, 2, 1, 0]
    assert ReferenceNormals(two).parts_within(p, 0.6).tolist() == [2, 2, 2, 0]


def test_reference_layers_counts_the_surfaces_crossing_each_normal():
    from conftest import grid_plane
    from polymesh import PolyMesh
    from repair.gate import reference_layers

    a = grid_plane(4)
    two = PolyMesh(np.concatenate([a.vertices, a.vertices + [0, 0, -0.002]]),
                   np.concatenate([a.faces, a.faces + a.n_vertices]))
    p = np.array([[0.1, 0.1, 0.0], [0.1, 0.1, 0.5], [0.3, -0.2, -0.001]])
    n = np.tile([0.0, 0.0, 1.0], (3, 1))
    # on both layers; hits exist but all beyond reach; between the layers
    assert reference_layers(ReferenceNormals(two), p, n, 0.008).tolist() == [2, 0, 2]
    assert reference_layers(ReferenceNormals(a), p, n, 0.008).tolist() == [1, 0, 1]
    assert reference_layers(ReferenceNormals(a), p[:0], n[:0], 0.008).tolist() == []


def test_flip_back_never_reverses_a_detector_face_into_one_turned_away(ref, normals):
    """`also` (faces the detector saw from behind) adds faces to reverse, but not one that
    the facing test says would then face away from the reference."""
    bad = flip_faces(ref, [100, 101])
    p = flip_back(bad, np.arange(bad.n_faces), normals, 0.01, also=[50, 100])
    assert p.info["flipped"] == 2                            # 100 and 101; 50 is right as it is
    cycles = lambda f: {tuple(np.roll(x, -int(np.argmin(x))).tolist()) for x in f}
    assert cycles(p.faces) == cycles(ref.faces)


@pytest.mark.parametrize("P", [
    [[0.5, 0, 0], [0, 0, 0], [0, 0, 0.5], [0, 1, 0.5], [0, 1, 0], [0.5, 1, 0]],
    [[0.6, 0, 0], [0.3, 0, 0], [0, 0, 0], [0, 0, 0.3], [0, 0, 0.6], [0, 0.5, 0.6], [0, 1, 0.6], [0, 1, 0.3],
     [0, 1, 0], [0.3, 1, 0], [0.6, 1, 0], [0.6, 0.5, 0]]])
def test_liepa_with_a_reference_fills_a_loop_round_a_fold_along_the_surface(P):
    """A loop round a right-angled fold (floor and wall): Liepa's own weights cut across the
    fold through the air; minimizing the chords' distance from the reference first keeps
    every triangle on the floor or the wall."""
    from polymesh import PolyMesh
    from repair import liepa

    P = np.array(P, dtype=np.float64)[::-1]      # wound as the fold's faces are: up and towards +x
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [0, 1, 1.0]])
    ref_n = ReferenceNormals(PolyMesh(V, np.array([[0, 1, 2], [0, 2, 3], [0, 3, 5], [0, 5, 4]])))
    on, off = triangulate_loop(P, reference=ref_n), triangulate_loop(P)
    assert len(on) == len(P) - 2
    assert ref_n.distance(P[on].mean(1), 1.0).max() <= liepa.FIT_TOLERANCE
    assert ref_n.distance(P[off].mean(1), 1.0).max() > 0.1


def _triangulations(i: int, k: int):
    """Every triangulation of the polygon i..k (positions), as lists of (i, m, k)."""
    if k - i < 2:
        yield []
        return
    for m in range(i + 1, k):
        for left in _triangulations(i, m):
            for right in _triangulations(m, k):
                yield [(i, m, k)] + left + right


def test_liepa_with_a_reference_fills_with_the_fewest_triangles_turned_away():
    """A flat loop over a reference that faces the fill's way on one side of x = 0.2 and the
    other way beyond it (two sheets wound oppositely, as a thin wall's inner and outer side
    meet at a lip): of all the loop's triangulations, Liepa with the reference returns one
    with the fewest triangles the gate's facing test says are turned away.  Liepa's own
    weights (every triangulation lies in the plane) pick one with more."""
    from polymesh import PolyMesh
    from polymesh.facing import inverted_faces
    from repair import liepa

    V = np.array([[-1, -1, 0], [0.2, -1, 0], [0.2, 1, 0], [-1, 1, 0], [1, -1, 0], [1, 1, 0.0]])
    ref_n = ReferenceNormals(PolyMesh(V, np.array([[0, 1, 2], [0, 2, 3], [1, 5, 4], [1, 2, 5]])))
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False) + 0.3
    P = np.stack([0.7 * np.cos(a), 0.7 * np.sin(a), np.zeros(8)], 1)        # counter-clockwise: faces +z
    turned = lambda t: int(inverted_faces(PolyMesh(P, np.asarray(t)), ref_n, 0.01).sum())
    fewest = min(turned(t) for t in _triangulations(0, len(P) - 1))
    assert turned(triangulate_loop(P, reference=ref_n)) == fewest
    saved, liepa.TURN_LOOP = liepa.TURN_LOOP, 0
    try:
        assert turned(triangulate_loop(P, reference=ref_n)) > fewest
    finally:
        liepa.TURN_LOOP = saved


def test_project_onto_with_a_normal_per_point_looks_for_the_reference_facing_its_way():
    """A thin slab's two sides (top facing +z at z = 0.004, bottom facing -z at z = 0): a
    point just above the bottom moves to the top when its normal is +z, to the bottom when
    it is -z, whichever is nearer."""
    from polymesh import PolyMesh
    from repair.liepa import project_onto

    sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1.0]])
    V = np.concatenate([np.c_[sq, np.full(4, 0.004)], np.c_[sq, np.zeros(4)]])
    ref_n = ReferenceNormals(PolyMesh(V, np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]])))
    pts = np.array([[0.1, 0.2, 0.001], [0.3, -0.2, 0.001]])
    out = project_onto(ref_n, pts, np.array([[0, 0, 1.0], [0, 0, -1.0]]), 0.1)
    assert np.allclose(out, [[0.1, 0.2, 0.004], [0.3, -0.2, 0.0]])
    assert np.allclose(project_onto(ref_n, pts, np.array([0, 0, 1.0]), 0.1)[:, 2], 0.004)



@pytest.mark.parametrize("lift, ok", [(0.0005, True), (0.1, False)])
def test_a_loose_fragment_is_dropped_only_over_surface_the_mesh_already_has(lift, ok):
    """A loose triangle (every edge open) on a sheet: lying on the sheet (a duplicate left
    floating on a fill), its removal loses nothing and the gate accepts the empty patch;
    0.1 above it, removing it would lose surface, and the gate refuses."""
    from conftest import grid_plane
    from polymesh import PolyMesh
    from polymesh.graph import boundary_edges
    from repair.drop import drop_candidates

    sheet = grid_plane(8)
    tri = np.array([[0.0, 0.0, lift], [0.15, 0.0, lift], [0.0, 0.15, lift]])
    n = sheet.n_vertices
    faces = np.concatenate([sheet.faces, [[n, n + 1, n + 2, -1]]])
    mesh = PolyMesh(np.concatenate([sheet.vertices, tri]), faces)
    target = np.array([sheet.n_faces])
    (p,) = drop_candidates(mesh, target)
    res, w = check(mesh, target, np.zeros(0, np.int64), p, ReferenceNormals(sheet))
    assert res.ok == ok, res.reason
    if ok:
        merged = apply(mesh, [(target, w)])
        assert np.array_equal(merged.faces, sheet.faces)
        assert len(boundary_edges(merged)) == len(boundary_edges(sheet))


def test_an_empty_patch_never_removes_faces_that_share_an_edge_with_the_rest():
    """Dropping a face of the sheet itself would open its rim: no drop candidate, and the
    gate refuses an empty patch there."""
    from conftest import grid_plane
    from repair.drop import drop_candidates

    sheet = grid_plane(8)
    assert drop_candidates(sheet, np.array([27])) == []
    res, _ = check(sheet, np.array([27]), np.zeros(0, np.int64), Patch(np.zeros((0, 3)), np.zeros((0, 4), np.int64)),
                   ReferenceNormals(sheet))
    assert not res.ok and "rim" in res.reason


def test_a_loose_fragment_is_never_dropped_where_only_a_surface_facing_the_other_way_covers_it():
    """A two-sided card: a loose triangle over the sheet but wound the other way (the card's
    other layer).  Removing it would leave that side bare; the gate refuses."""
    from conftest import grid_plane
    from polymesh import PolyMesh
    from repair.drop import drop_candidates

    sheet = grid_plane(8)
    tri = np.array([[0.0, 0.0, 0.0005], [0.0, 0.15, 0.0005], [0.15, 0.0, 0.0005]])   # facing -z
    n = sheet.n_vertices
    mesh = PolyMesh(np.concatenate([sheet.vertices, tri]), np.concatenate([sheet.faces, [[n, n + 1, n + 2, -1]]]))
    target = np.array([sheet.n_faces])
    (p,) = drop_candidates(mesh, target)
    res, _ = check(mesh, target, np.zeros(0, np.int64), p, ReferenceNormals(sheet))
    assert not res.ok and "loses surface" in res.reason


@pytest.mark.parametrize("share, ok", [(0.013, False), (0.007, True)])
def test_an_overflow_near_the_threshold_does_not_hang_on_the_gates_seed(ref, share, ok):
    """The unchanged target plus a small copy of a face of K lying on it, sized so that
    `share` of the patch's area overflows (the threshold is 1%).  Measured on the first 2,000
    points alone, the verdict changes with the seed; measured again on 20,000 where it is
    within 3 standard errors of the threshold, all 20 seeds give the true verdict."""
    from polymesh.triangulate import triangle_areas, triangulate

    t, c = region(ref)
    k = np.setdiff1d(np.arange(ref.n_faces), np.concatenate([t, c]))[0]        # a face of K
    area = lambda f: triangle_areas(ref.vertices, triangulate(PolyMesh(ref.vertices, f))[0]).sum()
    a_t, a_k = area(ref.faces[t]), area(ref.faces[[k]])
    s = np.sqrt(share * a_t / (1 - share) / a_k)
    corners = ref.vertices[ref.faces[k]]
    small = corners.mean(0) + s * (corners - corners.mean(0))            # on K's face, share of the area
    faces = np.concatenate([ref.faces[t], ref.n_vertices + np.arange(4)[None]])
    patch = Patch(small, faces)
    cfg = GateConfig(relative_overflow=False, forbid_new_open=False, forbid_new_nonmanifold=False)
    noisy = [check(ref, t, c, patch, None, cfg.override(n_points_recheck=0), seed=s)[0] for s in range(20)]
    assert len({r.ok for r in noisy}) == 2                             # the sample decides
    steady = [check(ref, t, c, patch, None, cfg, seed=s)[0] for s in range(20)]
    assert all(r.ok == ok for r in steady), [r.overflow for r in steady]


def test_a_fill_that_keeps_a_target_face_turned_away_before_is_not_blamed_for_it(ref, normals):
    """A hole next to a face already inside out: Liepa's patch is the target as it is plus
    the fill, so it keeps that face.  The gate counts only the faces the patch turns: the
    fill passes, while the same target with one more face reversed is still refused."""
    hole = 21
    near = grow(ref, [hole], 2)
    bad = int(next(f for f in near if not np.isin(ref.faces[f], ref.faces[hole]).any()))
    mesh = remove_faces(flip_faces(ref, [bad]), [hole])
    bad -= bad > hole
    t = grow(mesh, [f for f in range(mesh.n_faces) if np.isin(mesh.faces[f], ref.faces[hole]).any()], 1)
    assert bad in t
    c = np.concatenate(bfs_rings(mesh, t, 1)[1:])
    cands = fill_candidates(mesh, t, normals)
    assert cands
    res, w = check(mesh, t, c, cands[-1], normals)                      # the plain fill
    assert res.ok and res.inverted == 0, res.reason
    assert any((f[:4] == mesh.faces[bad]).all() for f in w.faces)     # kept inside out
    good = next(i for i in t if i != bad)
    f = cands[-1].faces.copy()
    row = next(r for r in range(len(f)) if (f[r, :4] == mesh.faces[good]).all())
    f[row, :4] = f[row, :4][::-1]
    res, _ = check(mesh, t, c, Patch(cands[-1].vertices, f), normals, GateConfig(forbid_new_misoriented=False))
    assert not res.ok and res.inverted == 1


def test_a_bite_whose_rim_another_part_covers_is_rebuilt_along_the_rim():
    """A sheet's corner bitten off where two walls (parts of their own) stand across its
    outline: the reference's rim round the corner lies on the walls, so the mesh "covers"
    it both ways round; the mesh's own open edges run along one way only, and the fill
    follows the other round the corner (a straight chord would cut it off, a new open edge
    off the reference's rim)."""
    from conftest import grid_plane

    floor = grid_plane(4)                        # face 4 i + j, corner faces i, j in {2, 3}
    ys = np.linspace(-1.0, 1.0, 5)
    zs = np.array([-0.45, 0.05, 0.55])           # no wall corner on the floor's plane
    Y, Z = np.meshgrid(ys, zs, indexing="ij")
    idx = np.arange(Y.size).reshape(Y.shape)
    quads = np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)
    wall_a = np.stack([np.full(Y.size, 0.8), Y.ravel(), Z.ravel()], 1)  # x = 0.8, facing +x
    wall_b = np.stack([Y.ravel(), np.full(Y.size, 0.8), Z.ravel()], 1)  # y = 0.8, facing +y
    n0, n1 = floor.n_vertices, floor.n_vertices + len(wall_a)
    faces = np.concatenate([floor.faces, n0 + quads, n1 + quads[:, ::-1]])
    clean = PolyMesh(np.concatenate([floor.vertices, wall_a, wall_b]), faces)
    bite = [10, 11, 14, 15]
    damaged = remove_faces(clean, bite)
    seeds = [f for f in range(12) if np.isin(damaged.faces[f], np.unique(clean.faces[bite])).any()]
    out = _check_fill(clean, damaged, seeds)
    from bench.inject import subdivide_reference
    assert ReferenceNormals(subdivide_reference(clean)).along_rim(out.vertices, boundary_edges(out), 1e-3).all()
    assert _covered(clean, bite, out) < 1e-3


def test_a_bite_out_of_an_outline_longer_than_a_whole_loop_fill_takes_is_filled():
    """The hole joins a border loop of more than MAX_LOOP edges: only its chain is filled,
    so the loop's length does not matter."""
    from conftest import grid_plane
    from repair.liepa import MAX_LOOP

    clean = grid_plane(56)                     # face 56 i + j; j = 0 is the border y = -0.8
    assert len(boundary_edges(clean)) > MAX_LOOP
    bite = [56 * 27, 56 * 28]
    damaged = remove_faces(clean, bite)
    rim = np.unique(clean.faces[bite])
    seeds = [i for i in range(damaged.n_faces) if np.isin(damaged.faces[i], rim).any()]
    out = _check_fill(clean, damaged, seeds)
    assert _covered(clean, bite, out) < 1e-9
    assert ReferenceNormals(clean).along_rim(out.vertices, boundary_edges(out), 1e-3).all()


def test_the_outline_of_a_loose_split_quad_is_not_filled_as_a_hole():
    """Two loose triangles (a quad split in two) lie in the region beside a hole, with an
    outline the reference does not have: filling it would lay their reversed twin on them
    (non-manifold edges, and the hole's fill refused with it).  The hole is filled, the pair
    kept as it is."""
    from conftest import grid_plane

    sheet = grid_plane(8)
    n = sheet.n_vertices
    quad = np.array([[0.22, 0.22, 0.003], [0.38, 0.22, 0.003], [0.38, 0.38, 0.003], [0.22, 0.38, 0.003]])
    clean = PolyMesh(np.concatenate([sheet.vertices, quad]),
                     np.concatenate([sheet.faces, [[n, n + 1, n + 2, -1], [n, n + 2, n + 3, -1]]]))
    hole = [27]
    damaged = remove_faces(clean, hole)
    ref_n = ReferenceNormals(sheet)
    pair = [damaged.n_faces - 2, damaged.n_faces - 1]
    seeds = [i for i in range(damaged.n_faces) if np.isin(damaged.faces[i], sheet.faces[27]).any()]
    t = np.union1d(grow(damaged, seeds, 1), pair)
    c = np.concatenate(bfs_rings(damaged, t, 1)[1:])
    cands = fill_candidates(damaged, t, ref_n)
    assert cands
    for p in cands:                                                      # none lays a twin on them
        assert sum(set(g[g >= 0].tolist()) <= set(range(n, n + 4)) for g in p.faces) == 2
    res, w = check(damaged, t, c, cands[0], ref_n)
    assert res.ok, res.reason
    out = apply(damaged, [(t, w)])
    for f in pair:
        assert sum((g == damaged.faces[f]).all() for g in out.faces) == 1
    assert _covered(sheet, hole, out) < 1e-9


def test_a_hole_round_a_loose_split_quad_is_filled_as_a_ring_round_it():
    """As for a loose face, when what floats in the hole is a quad split into two triangles:
    the ring joins the hole's rim and the pair's outline, the pair kept as it is."""
    from conftest import grid_plane

    quads = grid_plane(8)
    q = quads.faces[27]
    clean = PolyMesh(quads.vertices, np.concatenate([np.delete(quads.faces, 27, 0)[:, :4],
                                                     [[q[0], q[1], q[2], -1], [q[0], q[2], q[3], -1]]]))
    ring = [f - (f > 27) for f in (18, 19, 20, 26, 28, 34, 35, 36)]
    damaged = remove_faces(clean, ring)
    pair = [damaged.n_faces - 2, damaged.n_faces - 1]
    rim = np.unique(clean.faces[ring][clean.faces[ring] >= 0])
    seeds = [i for i in range(damaged.n_faces) if i not in pair and np.isin(damaged.faces[i], rim).any()]
    out = _check_fill(clean, damaged, seeds)
    for f in pair:
        assert sum((g == damaged.faces[f]).all() for g in out.faces) == 1
    key = lambda e: set(map(tuple, np.sort(e, 1).tolist()))
    assert key(boundary_edges(out)) == key(boundary_edges(clean))
    assert _covered(clean, ring, out) < 1e-3


def test_a_fill_on_a_reference_avoids_a_taken_chord_even_where_it_lies_on_the_reference():
    """A quad folded along its diagonal 0-2 on the reference, but a mesh edge already joins
    0 and 2 (a face sticking into the hole): the fill takes the other diagonal, off the
    reference, rather than make that edge non-manifold."""
    P = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.8], [0, 1, 0.0]])
    ref = ReferenceNormals(PolyMesh(P, np.array([[0, 1, 2], [0, 2, 3]])))
    assert {tuple(sorted(e)) for tri in triangulate_loop(P, reference=ref).tolist()
            for e in zip(tri, tri[1:] + tri[:1])} >= {(0, 2)}                 # free, it folds there
    t = triangulate_loop(P, taken=np.array([[0, 2]]), reference=ref)
    chords = {tuple(sorted(e)) for tri in t.tolist() for e in zip(tri, tri[1:] + tri[:1])}
    assert len(t) == 2 and (0, 2) not in chords and (1, 3) in chords


def test_a_new_open_edge_along_another_parts_open_edge_is_a_seam_not_a_hole():
    """Two sheets side by side, unwelded along x = 0.8, their reference one sheet.  A patch
    that splits the seam edge of a face at its midpoint leaves two new open edges there: along
    the other sheet's open edge they are a seam, as the mesh has it, and pass; with seams off,
    or where no other part lies beside them, they are new open edges."""
    from conftest import grid_plane

    left = grid_plane(4)
    right = PolyMesh(left.vertices + [1.6, 0, 0], left.faces + left.n_vertices)
    both = PolyMesh(np.concatenate([left.vertices, right.vertices]), np.concatenate([left.faces, right.faces]))
    xs, ys = np.linspace(-0.8, 2.4, 33), np.linspace(-0.8, 0.8, 17)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    idx = np.arange(X.size).reshape(X.shape)
    ref = PolyMesh(np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1),
                   np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1))
    rn = ReferenceNormals(ref)
    c = left.face_centroids()
    f = int(np.flatnonzero(np.isclose(c[:, 0], 0.6) & np.isclose(c[:, 1], 0.2))[0])
    quad = left.faces[f]
    k = int(np.flatnonzero(np.isclose(left.vertices[quad, 0], 0.8) & np.isclose(left.vertices[np.roll(quad, -1), 0], 0.8))[0])
    a, b, cc, d = np.roll(quad, -k - 3)                       # b -> cc: the seam edge
    for mesh, cfg, ok in ((both, GateConfig(), True), (both, GateConfig(seam_open=False), False),
                          (left, GateConfig(), False)):
        m = mesh.n_vertices                                   # the edge's midpoint, a new vertex
        patch = Patch(left.vertices[[b, cc]].mean(0)[None], np.array([[a, b, m], [m, cc, d], [a, m, d]]))
        target = np.array([f])
        context = np.setdiff1d(grow(mesh, target, 1), target)
        res, _ = check(mesh, target, context, patch, rn, cfg)
        assert res.ok == ok, res.reason
        if not ok:
            assert res.new_open == 2


def _floor_and_wall():
    """An 8 x 8 floor (z = 0, facing +z; face 8 i + j, x column i) and an unwelded 8 x 2
    wall standing on it along x = 0, facing -x, its foot an open edge lying on the floor."""
    from conftest import grid_plane

    floor = grid_plane(8)
    ys, zs = np.linspace(-0.8, 0.8, 9), np.linspace(0.0, 0.4, 3)
    Y, Z = np.meshgrid(ys, zs, indexing="ij")
    wv = np.stack([np.zeros(Y.size), Y.ravel(), Z.ravel()], 1)
    idx = floor.n_vertices + np.arange(Y.size).reshape(9, 3)
    wf = np.stack([idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()], 1)
    return PolyMesh(np.concatenate([floor.vertices, wv]), np.concatenate([floor.faces, wf]))


def test_a_hole_beside_another_parts_rim_is_a_hole_not_the_rim():
    """A stretch of floor lost beside the foot of a wall: the hole's edge along the foot lies
    on the wall's open edge, yet the floor goes on past it.  Only a rim of the same surface
    (facing the face's way, on its side of the edge) makes an edge the reference's rim, so the
    fill closes the whole hole, and only the outlines stay open."""
    clean = _floor_and_wall()
    assert clean.face_normals()[64:, 0] == pytest.approx(-1.0)
    lost = [8 * 4 + j for j in (3, 4)]          # the floor's column x in [0, 0.2], beside the foot
    damaged = remove_faces(clean, lost)
    ref_n = ReferenceNormals(clean)
    from polymesh.graph import open_half_edges
    he, fo = open_half_edges(damaged)
    foot = np.isclose(damaged.vertices[he][:, :, 0], 0).all(1) & (fo < 62)     # the floor's edges at x = 0
    assert foot.sum() == 2
    assert ref_n.along_rim(damaged.vertices, he[foot], 1e-2).all()     # near the wall's rim, by distance
    assert not ref_n.open_along_rim(damaged, he[foot], fo[foot], 1e-2).any()
    outline = ~np.isin(he, np.unique(clean.faces[lost])).any(1)
    assert ref_n.open_along_rim(damaged, he[outline], fo[outline], 1e-2).all()
    seeds = [i for i in range(62) if np.isin(damaged.faces[i], clean.faces[lost]).any()]
    out = _check_fill(clean, damaged, seeds)
    key = lambda e: set(map(tuple, np.sort(e, 1).tolist()))
    assert key(boundary_edges(out)) == key(boundary_edges(clean))
    assert _covered(clean, lost, out) < 1e-9


def test_a_sliver_at_the_rim_is_judged_by_distance_not_by_its_noisy_normal():
    """A sliver along a sheet's border (0.001 high), its apex lifted 0.002 in the jittered
    copy: its normal turns 60 degrees from the reference's, yet its open edges are the rim.
    A face thinner than half the gap is judged by distance alone."""
    from conftest import grid_plane
    from polymesh.graph import open_half_edges

    sheet = grid_plane(8)                       # vertex 9 i + j; j = 0 is the border y = -0.8
    v = np.concatenate([sheet.vertices, [[-0.7, -0.801, 0.0]]])
    apex = len(v) - 1
    sliver = [[9, 0, apex, -1]]                 # on the border edge (0, 9), wound as the sheet
    clean = PolyMesh(v, np.concatenate([sheet.faces, sliver]))
    moved = clean.vertices.copy()
    moved[apex, 2] = 0.002
    noisy = PolyMesh(moved, clean.faces)
    n_ref, n_noisy = clean.face_normals()[-1], noisy.face_normals()[-1]
    assert n_ref @ n_noisy < 0.5                # more than 60 degrees apart
    he, fo = open_half_edges(noisy)
    on = fo == noisy.n_faces - 1
    assert on.sum() == 2
    ref_n = ReferenceNormals(clean)
    assert not ref_n.along_rim(noisy.vertices, he[on], 1e-2, noisy.face_normals()[fo[on]]).any()
    assert ref_n.open_along_rim(noisy, he[on], fo[on], 1e-2).all()
