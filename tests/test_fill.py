"""The Liepa fills (repair/fill.py): holes closed, openings the reference has left open, regions refilled."""
from __future__ import annotations

import numpy as np
import pytest

from configs import GateConfig
from polymesh import PolyMesh
from polymesh.graph import bfs_rings, boundary_edges, grow
from repair.fill import fill_candidates, fill_holes, fill_region
from repair.gate import apply, check
from repair.reference import ReferenceQueries

from conftest import cube_sphere, merged_watertight, region, remove_faces


def test_liepa_closes_a_hole_and_passes_the_gate(ref, normals):
    holed = remove_faces(ref, [40, 41, 46])
    rim = np.unique(np.concatenate([ref.faces[40], ref.faces[41], ref.faces[46]]))
    seeds = [i for i in range(holed.n_faces) if np.isin(holed.faces[i], rim).any()]
    t = grow(holed, seeds, 1)
    c = np.concatenate(bfs_rings(holed, t, 1)[1:])
    p = fill_holes(holed, t, GateConfig())
    assert p is not None and p.info["filled_loops"] == 1
    res, w = check(holed, t, c, p, normals, GateConfig())
    assert res.ok
    out = apply(holed, [(t, w)])
    assert len(boundary_edges(holed)) == 8 and len(boundary_edges(out)) == 0


def test_liepa_region_fill_is_watertight(ref, normals):
    t, c = region(ref, rings=1)
    p = fill_region(ref, t)
    out = apply(ref, [(t, p)])
    assert len(boundary_edges(out)) == 0 and len(p.vertices) == 0


def test_gate_never_closes_an_opening_the_reference_has_too():
    opened = remove_faces(cube_sphere(6), [40, 41, 46])      # an intended opening, in both
    normals = ReferenceQueries(opened)
    rim = np.unique(np.concatenate([cube_sphere(6).faces[i] for i in (40, 41, 46)]))
    seeds = [i for i in range(opened.n_faces) if np.isin(opened.faces[i], rim).any()]
    t = grow(opened, seeds, 1)
    c = np.concatenate(bfs_rings(opened, t, 1)[1:])
    p = fill_holes(opened, t, GateConfig())
    res, _ = check(opened, t, c, p, normals, GateConfig())
    assert not res.ok and "off the reference" in res.reason and res.off_reference > 0.05
    assert fill_holes(opened, t, GateConfig(), normals) is None and fill_candidates(opened, t, normals, GateConfig()) == []


def test_a_hole_is_filled_and_an_opening_beside_it_left_open():
    """Both loops run along the target; the reference has the opening but not the hole."""
    full = cube_sphere(12)
    opening = grow(full, [12 * 6 + 3], 1)
    reference = remove_faces(full, opening)
    hole = grow(full, [12 * 6 + 8], 1)
    damaged = remove_faces(full, np.concatenate([opening, hole]))
    ref_n = ReferenceQueries(reference)
    rim = np.unique(full.faces[np.concatenate([opening, hole])])
    seeds = [i for i in range(damaged.n_faces) if np.isin(damaged.faces[i], rim).any()]
    t = grow(damaged, seeds, 1)
    assert fill_holes(damaged, t, GateConfig()).info["filled_loops"] == 2
    p = fill_holes(damaged, t, GateConfig(), ref_n)
    assert p.info["filled_loops"] == 1 and p.info["left_open"] == 1
    c = np.concatenate(bfs_rings(damaged, t, 1)[1:])
    res, w = check(damaged, t, c, p, ref_n, GateConfig())
    assert res.ok, res.reason
    out = apply(damaged, [(t, w)])
    assert len(boundary_edges(out)) == len(boundary_edges(reference))   # the opening's rim only


def test_liepa_fill_follows_a_curved_reference():
    """A 13-face hole in a quad sphere, the reference a fine sphere: the flat fill cuts the
    chord and the gate refuses it; with the reference its new vertices lie on it and it passes."""
    from polymesh.proximity import distance_to_triangles
    from polymesh.triangulate import triangulate
    coarse = cube_sphere(12)
    fine = cube_sphere(48)
    fine_n = ReferenceQueries(fine)
    hole = grow(coarse, [12 * 6 + 6], 2)
    holed = remove_faces(coarse, hole)
    rim = np.unique(coarse.faces[hole])
    seeds = [i for i in range(holed.n_faces) if np.isin(holed.faces[i], rim).any()]
    t = grow(holed, seeds, 1)
    c = np.concatenate(bfs_rings(holed, t, 1)[1:])
    flat, onref = fill_holes(holed, t, GateConfig()), fill_holes(holed, t, GateConfig(), fine_n)
    assert len(flat.vertices) == 0 and len(onref.vertices) > 0
    tris, _ = triangulate(fine)
    d = distance_to_triangles(onref.vertices, fine.vertices, tris)
    assert d.max() < 1e-6                                               # on the reference
    assert not check(holed, t, c, flat, fine_n, GateConfig())[0].ok
    res, w = check(holed, t, c, onref, fine_n, GateConfig())
    assert res.ok, res.reason
    out = apply(holed, [(t, w)])
    assert len(boundary_edges(out)) == 0
    cands = fill_candidates(holed, t, fine_n, GateConfig())
    assert [p.info["projection"] for p in cands] == ["closest", "normal"]   # the flat one is off it
    along = cands[1]
    n = len(holed.faces[t])
    assert np.array_equal(along.faces[:n], onref.faces[:n])              # the target, then a fill
    assert distance_to_triangles(along.vertices, fine.vertices, tris).max() < 1e-6
    assert check(holed, t, c, along, fine_n, GateConfig())[0].ok


@pytest.mark.parametrize("bite", [[24], [24, 32]])
def test_a_bite_out_of_a_sheets_border_is_filled_up_to_the_border(bite):
    """The hole's rim and the sheet's outline are one open loop; only the part of it the
    reference does not share is filled, closed by a chord along the reference's rim."""
    from conftest import grid_plane
    from polymesh.sampling import sample_surface
    from repair.reference import ReferenceQueries as Ref

    clean = grid_plane(8)                      # face 8 i + j; j = 0 is the border y = -0.8
    damaged = remove_faces(clean, bite)
    ref_n = Ref(clean)
    rim = np.unique(clean.faces[bite])
    seeds = [i for i in range(damaged.n_faces) if np.isin(damaged.faces[i], rim).any()]
    t = grow(damaged, seeds, 1)
    c = np.concatenate(bfs_rings(damaged, t, 1)[1:])
    assert fill_holes(damaged, t, GateConfig(), ref_n) is None or fill_holes(damaged, t, GateConfig(), ref_n).info["filled_loops"] == 1
    cands = fill_candidates(damaged, t, ref_n, GateConfig())
    assert cands
    res, w = check(damaged, t, c, cands[0], ref_n, GateConfig())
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
    assert ReferenceQueries(clean).along_rim(out.vertices, boundary_edges(out), 1e-3).all()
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

    ref_n = ReferenceQueries(subdivide_reference(clean))
    t = grow(damaged, seeds, 1)
    c = np.concatenate(bfs_rings(damaged, t, 1)[1:])
    cands = fill_candidates(damaged, t, ref_n, GateConfig())
    assert cands, "no fill proposed"
    res, w = check(damaged, t, c, cands[0], ref_n, GateConfig())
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
    rim = ReferenceQueries(clean)
    assert rim.along_rim(out.vertices, boundary_edges(out), 1e-3).all()   # open only along the outline


def test_a_slit_the_reference_has_too_is_never_closed():
    """A narrow opening: a fill across it would lie within reference_gap of the reference on
    both sides, so only the rim tells that the reference is open there too."""
    from conftest import narrow_column_plane
    from polymesh.sampling import sample_surface

    sheet = narrow_column_plane(0.007)
    opened = remove_faces(sheet, [3 * 8 + 4])               # in the mesh and in its reference
    ref_n = ReferenceQueries(opened)
    t = grow(opened, [3 * 8 + 3], 2)
    plain = fill_holes(opened, t, GateConfig())                             # no reference: the slit is filled
    fill = plain.faces[len(t):]
    pts, _ = sample_surface(PolyMesh(opened.vertices, fill), 500, np.random.default_rng(0))
    assert (ref_n.distance(pts, 0.05) <= GateConfig().reference_gap).all()   # all "on the reference"
    assert fill_holes(opened, t, GateConfig(), ref_n) is None and fill_candidates(opened, t, ref_n, GateConfig()) == []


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
    from repair.fill import refill_candidates

    t, c = region(ref, seed=20, rings=2)
    inner = np.setdiff1d(np.unique(ref.faces[t]), np.unique(ref.faces[np.setdiff1d(np.arange(ref.n_faces), t)]))
    assert len(inner) >= 4
    v = ref.vertices.copy()
    v[inner] *= (1 + 0.15 * (-1.0) ** np.arange(len(inner)))[:, None]
    crumpled = PolyMesh(v, ref.faces)
    cands = refill_candidates(crumpled, t, normals, GateConfig())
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
    from repair.fill import refill_candidates

    sheet = grid_plane(8)
    assert refill_candidates(sheet, grow(sheet, [0], 1), ReferenceQueries(sheet), GateConfig()) == []
    assert refill_candidates(sheet, grow(sheet, [27], 1), ReferenceQueries(sheet), GateConfig())      # interior: rebuilt


def test_a_fill_on_a_curved_reference_is_split_until_its_edges_lie_on_it():
    """Interior fill edges whose midpoint runs off the curved reference by more than
    FIT_TOLERANCE are split and their midpoints moved onto it (the detector reads a chord
    across a curved shell as a hole); without that, 41% of them stay off here."""
    from repair import liepa

    coarse, fine = cube_sphere(6), cube_sphere(48)
    fine_n = ReferenceQueries(fine)
    holed = remove_faces(coarse, grow(coarse, [6 * 3 + 3], 1))
    rim = np.unique(coarse.faces[grow(coarse, [6 * 3 + 3], 1)])
    t = grow(holed, [i for i in range(holed.n_faces) if np.isin(holed.faces[i], rim).any()], 1)
    p = fill_holes(holed, t, GateConfig(face_budget=0), fine_n)      # the refinement alone, no budget
    fill = p.faces[len(t):, :3]
    v = np.concatenate([holed.vertices, p.vertices])
    e, cnt = np.unique(np.sort(np.stack([fill, np.roll(fill, -1, 1)], 2).reshape(-1, 2), 1),
                       axis=0, return_counts=True)
    mid = v[e[cnt == 2]].mean(1)
    assert (fine_n.distance(mid, 0.2) > liepa.FIT_TOLERANCE).mean() < 0.1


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
    assert ReferenceQueries(subdivide_reference(clean)).along_rim(out.vertices, boundary_edges(out), 1e-3).all()
    assert _covered(clean, bite, out) < 1e-3


def test_a_bite_out_of_an_outline_longer_than_a_whole_loop_fill_takes_is_filled():
    """The hole joins a border loop of more than MAX_LOOP edges: only its chain is filled,
    so the loop's length does not matter."""
    from conftest import grid_plane
    from repair.holes import MAX_LOOP

    clean = grid_plane(56)                     # face 56 i + j; j = 0 is the border y = -0.8
    assert len(boundary_edges(clean)) > MAX_LOOP
    bite = [56 * 27, 56 * 28]
    damaged = remove_faces(clean, bite)
    rim = np.unique(clean.faces[bite])
    seeds = [i for i in range(damaged.n_faces) if np.isin(damaged.faces[i], rim).any()]
    out = _check_fill(clean, damaged, seeds)
    assert _covered(clean, bite, out) < 1e-9
    assert ReferenceQueries(clean).along_rim(out.vertices, boundary_edges(out), 1e-3).all()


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
    ref_n = ReferenceQueries(sheet)
    pair = [damaged.n_faces - 2, damaged.n_faces - 1]
    seeds = [i for i in range(damaged.n_faces) if np.isin(damaged.faces[i], sheet.faces[27]).any()]
    t = np.union1d(grow(damaged, seeds, 1), pair)
    c = np.concatenate(bfs_rings(damaged, t, 1)[1:])
    cands = fill_candidates(damaged, t, ref_n, GateConfig())
    assert cands
    for p in cands:                                                      # none lays a twin on them
        assert sum(set(g[g >= 0].tolist()) <= set(range(n, n + 4)) for g in p.faces) == 2
    res, w = check(damaged, t, c, cands[0], ref_n, GateConfig())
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
    ref_n = ReferenceQueries(clean)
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
    from repair.holes import target_loops

    loops = target_loops(damaged, grow(damaged, [hole - 1, hole + 1], 1), ReferenceQueries(subdivide_reference(clean)), GateConfig())
    filled = [frozenset(e) for t, lp, _ in loops if t is not None for e in zip(lp, lp[1:] + lp[:1])]
    assert len(filled) == len(set(filled)) == 3
