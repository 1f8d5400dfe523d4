"""Alg. 3: the quality gate and the merge (repair/gate.py)."""
from __future__ import annotations

import numpy as np
import pytest

from configs import GateConfig
from polymesh import PolyMesh
from polymesh.graph import bfs_rings, grow
from repair.fill import fill_candidates
from repair.gate import Patch, apply, check
from repair.reference import ReferenceQueries

from conftest import flip_faces, grid_plane, region, remove_faces


def test_the_unchanged_target_passes(ref, normals):
    t, c = region(ref)
    res, _ = check(ref, t, c, Patch(np.zeros((0, 3)), ref.faces[t]), normals, GateConfig())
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
    res, _ = check(ref, t, c, Patch(moved[None], f), normals, GateConfig())
    assert not res.ok and res.unmatched == 1 and "boundary" in res.reason


def test_weld_snaps_vertices_within_tau_weld(ref, normals):
    t, c = region(ref)
    from polymesh.graph import region_boundary_vertices
    bd = region_boundary_vertices(ref, t)
    f = ref.faces[t].copy()
    f[f == bd[0]] = ref.n_vertices
    near = ref.vertices[bd[0]] + 1e-7
    res, welded = check(ref, t, c, Patch(near[None], f), normals, GateConfig())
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
        res, _ = check(ref, t, c, Patch(m[None], np.concatenate([quads, [sliver]])), normals, GateConfig())
        assert res.ok == ok, (width, res.reason)
        if not ok:
            assert res.inverted == 1 and "turned away" in res.reason


def test_gate_rejects_a_face_wound_against_its_neighbours_where_the_reference_cannot_tell(ref):
    """A two-sided reference (both windings present) cannot say a reversed face is wrong;
    its windings disagreeing with its untouched neighbours can.  Flipping back a face that
    was reversed removes such edges and passes."""
    two_sided = ReferenceQueries(PolyMesh(ref.vertices, np.concatenate([ref.faces, ref.faces[:, ::-1]])))
    t, c = region(ref)
    f = ref.faces[t].copy()
    f[3] = f[3][::-1]
    res, _ = check(ref, t, c, Patch(np.zeros((0, 3)), f), two_sided, GateConfig())
    assert not res.ok and res.new_misoriented == 4 and res.inverted == 0, res.reason
    bad = flip_faces(ref, [t[3]])
    res, _ = check(bad, t, c, Patch(np.zeros((0, 3)), ref.faces[t]), two_sided, GateConfig())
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
    assert reference_layers(ReferenceQueries(two), p, n, 0.008).tolist() == [2, 0, 2]
    assert reference_layers(ReferenceQueries(a), p, n, 0.008).tolist() == [1, 0, 1]
    assert reference_layers(ReferenceQueries(a), p[:0], n[:0], 0.008).tolist() == []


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
    res, w = check(mesh, target, np.zeros(0, np.int64), p, ReferenceQueries(sheet), GateConfig())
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
                   ReferenceQueries(sheet), GateConfig())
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
    res, _ = check(mesh, target, np.zeros(0, np.int64), p, ReferenceQueries(sheet), GateConfig())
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
    rn = ReferenceQueries(ref)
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
    ref_n = ReferenceQueries(clean)
    assert not ref_n.along_rim(noisy.vertices, he[on], 1e-2, noisy.face_normals()[fo[on]]).any()
    assert ref_n.open_along_rim(noisy, he[on], fo[on], 1e-2).all()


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
    ref_n = ReferenceQueries(subdivide_reference(clean))
    t = grow(holed, [26], 1)
    t = t[t < 63]                                                # the top card's faces only
    c = np.concatenate(bfs_rings(holed, t, 1)[1:])
    c = c[c < 63]
    p = fill_candidates(holed, t, ref_n, GateConfig())[0]
    absolute = GateConfig(relative_overflow=False)               # not even the no-edit allowance
    res = check(holed, t, c, p, ref_n, absolute)[0]
    assert res.ok and res.overflow == 0, res.reason
    res = check(holed, t, c, p, ref_n, absolute.override(layered_overflow=False))[0]
    assert not res.ok and res.reason.startswith("overflow") and res.overflow > 0.9
    single = ReferenceQueries(subdivide_reference(remove_faces(clean, np.arange(63))))   # the lower card only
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
    ref_n = ReferenceQueries(subdivide_reference(clean))
    t = grow(holed, [26], 1)
    t = t[t < 63]
    c = np.concatenate(bfs_rings(holed, t, 1)[1:])
    c = c[c < 63]
    p = fill_candidates(holed, t, ref_n, GateConfig())[0]
    on_fill = holed.vertices[holed.faces[26]].mean(0) + [0.2, 0, 0]   # in the hole, on b
    assert reference_layers(ref_n, on_fill[None], np.array([[0, 0, 1.0]]), 2 / 256).tolist() == [1]
    assert ref_n.parts_within(on_fill[None], 2 / 256).tolist() == [2]
    absolute = GateConfig(relative_overflow=False)
    res = check(holed, t, c, p, ref_n, absolute)[0]
    assert res.ok and res.overflow == 0, res.reason
    res = check(holed, t, c, p, ref_n, absolute.override(layered_overflow=False))[0]
    assert not res.ok and res.reason.startswith("overflow")
    single = ReferenceQueries(subdivide_reference(remove_faces(clean, np.arange(64))))   # b alone
    res = check(holed, t, c, p, single, absolute)[0]
    assert not res.ok and res.reason.startswith("overflow")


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
    cands = fill_candidates(mesh, t, normals, GateConfig())
    assert cands
    res, w = check(mesh, t, c, cands[-1], normals, GateConfig())                      # the plain fill
    assert res.ok and res.inverted == 0, res.reason
    assert any((f[:4] == mesh.faces[bad]).all() for f in w.faces)     # kept inside out
    good = next(i for i in t if i != bad)
    f = cands[-1].faces.copy()
    row = next(r for r in range(len(f)) if (f[r, :4] == mesh.faces[good]).all())
    f[row, :4] = f[row, :4][::-1]
    res, _ = check(mesh, t, c, Patch(cands[-1].vertices, f), normals, GateConfig(forbid_new_misoriented=False))
    assert not res.ok and res.inverted == 1


def test_a_patch_over_the_face_budget_is_refused_whatever_else_it_does(ref, normals):
    """The target's quads each split into 4 triangles round its centre (4 x the faces): over
    max(2 x, + 8) of the target, refused for that alone; with no budget, judged on the rest."""
    from repair.gate import face_budget

    t, c = region(ref)
    q = ref.faces[t]
    centres = ref.vertices[q].mean(1)
    new = ref.n_vertices + np.arange(len(q))
    fan = np.concatenate([np.stack([q[:, i], q[:, (i + 1) % 4], new], 1) for i in range(4)])
    patch = Patch(centres, np.pad(fan, ((0, 0), (0, 1)), constant_values=-1))
    cfg = GateConfig()
    assert face_budget(len(t), cfg) == max(2 * len(t), len(t) + 8) < len(fan)
    res, _ = check(ref, t, c, patch, normals, cfg)
    assert not res.ok and res.reason == f"{len(fan)} faces for a {len(t)}-face region (budget {2 * len(t)})"
    res, _ = check(ref, t, c, patch, normals, cfg.override(face_budget=0))
    assert "faces for a" not in res.reason
    assert face_budget(3, cfg) == 11


def test_a_targets_own_area_counts_as_its_faces_in_the_face_budget():
    """faces_equivalent measures area in the target's mean face: the target itself is worth
    exactly its faces, however unequal they are, and a hole of the area of its two largest
    faces adds what their area is worth, not what the smallest faces would make of it."""
    from repair.gate import face_areas, faces_equivalent

    sheet = grid_plane(5)
    v = sheet.vertices.copy()
    v[:, 0] = np.sign(v[:, 0]) * v[:, 0] ** 2                # columns of unequal width
    mesh = PolyMesh(v, sheet.faces)
    t = np.arange(mesh.n_faces)
    a = face_areas(mesh)
    assert faces_equivalent(mesh, t, a.sum()) == pytest.approx(len(t))
    big = np.argsort(a)[-2:]
    assert faces_equivalent(mesh, t, a.sum() + a[big].sum()) == pytest.approx(len(t) + a[big].sum() / a.mean())
    assert a[big].sum() / a.mean() < a[big].sum() / np.median(a)


def test_a_fill_is_sized_by_its_loops_outline_where_its_area_counts_more_faces():
    """fill_room with outline_faces: a hole whose area is worth many of the target's faces but
    whose loops close with few triangles (it lost a few large faces) gets the budget of the
    target plus those few, never more room than its area alone would give."""
    from repair.gate import face_areas, face_budget, fill_room

    mesh = grid_plane(6)
    t = np.arange(mesh.n_faces)
    cfg = GateConfig()
    hole = 30 * face_areas(mesh).mean()                  # 30 faces' worth of lost surface
    wide = fill_room(mesh, t, hole, True, cfg)
    assert wide == face_budget(len(t), cfg, len(t) + 30) - len(t)
    assert fill_room(mesh, t, hole, True, cfg, 4) == face_budget(len(t), cfg, len(t) + 4) - len(t) < wide
    assert fill_room(mesh, t, hole, True, cfg, 100) == wide            # the area caps it
    assert fill_room(mesh, t, hole, False, cfg, 4) == face_budget(len(t), cfg)   # a rebuild: the target's own
