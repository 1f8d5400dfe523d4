import functools

import numpy as np

from bench.inject import jitter, subdivide_reference
from configs import DetectConfig
from detection.confirm import ReferenceSurface
from detection.detect import detect
from detection.open_rims import open_rim_clusters, sharp_tips
from detection.regions import extract_regions
from polymesh import PolyMesh, Similarity, graph

from conftest import grid_plane, narrow_column_plane, remove_faces


def rims_of(mesh: PolyMesh, ref: PolyMesh, cfg=DetectConfig()):
    """The open-rim stage alone, in the unit-sphere frame of mesh and reference."""
    t = Similarity.unit_sphere(np.concatenate([ref.vertices, mesh.vertices]))
    mu, ru = t.apply_mesh(mesh), t.apply_mesh(ref)
    return mu, ru, open_rim_clusters(mu, ReferenceSurface(ru), functools.cache(lambda: ReferenceSurface(mu)), cfg)


def test_a_hole_too_narrow_for_the_raster_is_found_on_its_rim():
    clean = narrow_column_plane(0.007)
    hole = 3 * 8 + 4                      # a face of the narrow column, inside the sheet
    holed = remove_faces(clean, [hole])
    ref = subdivide_reference(clean)
    assert detect(holed, ref, DetectConfig(open_rims=False)).clusters == []  # the pixels miss it
    det = detect(holed, ref)
    (c,) = det.clusters
    assert c.source == "rim" and c.hole.all()
    # its points lie on the hole's rim, and Alg. 2's region is the hole's neighbourhood
    rim_new = graph.neighbors(clean, [hole])
    rim_new = rim_new - (rim_new > hole)
    rim_pts = det.transform.invert(c.points)
    lo, hi = clean.vertices[clean.faces[hole]].min(0), clean.vertices[clean.faces[hole]].max(0)
    assert np.all((rim_pts >= lo - 1e-6) & (rim_pts <= hi + 1e-6))
    (g,) = extract_regions(det.mesh_unit, det.clusters)
    assert set(rim_new) <= set(g.target)


def test_the_rims_of_a_jittered_clean_sheet_are_not_holes():
    clean = grid_plane(8)
    noisy = jitter(clean, 1e-3, np.random.default_rng(0))
    assert rims_of(noisy, subdivide_reference(clean))[2] == []


def test_an_unwelded_seam_is_not_a_hole():
    """Two sheets meeting along a line with their own vertices there: the mesh has open edges
    where the (welded) reference goes on, but the mesh covers what lies beyond them."""
    clean = grid_plane(8)
    v, f = clean.vertices.copy(), clean.faces.copy()
    right = v[f].mean(1)[:, 0] > 0
    seam = np.flatnonzero(np.isclose(v[:, 0], 0.0))
    dup = np.arange(len(v))
    dup[seam] = len(v) + np.arange(len(seam))
    f[right] = dup[f[right]]
    split = PolyMesh(np.concatenate([v, v[seam]]), f)
    assert len(graph.boundary_edges(split)) == len(graph.boundary_edges(clean)) + 2 * 8
    mu, ru, rims = rims_of(split, subdivide_reference(clean))
    assert rims == []
    # what saves it is the mesh check: the reference alone would call the seam a hole
    cut = remove_faces(split, np.flatnonzero(right))
    assert len(rims_of(cut, subdivide_reference(clean))[2]) == 1


def test_a_hole_at_a_right_angle_bend_is_found_on_every_rim_edge():
    """An open-topped box: the missing lid leaves the walls at 90 degrees, so the surface the
    reference has beyond each rim edge is not in the wall's plane."""
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    quads = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
    box = PolyMesh(v, quads)                       # outward: -x, +x, -y, +y, -z, +z (lid)
    assert np.allclose(box.face_centroids()[5], [0, 0, 1])
    mu, ru, rims = rims_of(remove_faces(box, [5]), subdivide_reference(box))
    (c,) = rims
    assert np.allclose(c.points[:, 2], mu.vertices[:, 2].max())       # all on the rim
    for axis in (0, 1):
        for side in (-1, 1):   # every one of the 4 rim edges has points
            assert np.any(np.isclose(c.points[:, axis], side * mu.vertices[:, axis].max()))


def test_a_fin_on_another_faces_edge_is_not_a_hole():
    """A fin standing on a sheet with its own vertices on the sheet's edges (a face hinged on
    another part): the fin's hinge is an open edge of the mesh, and a welded reference that
    goes on through the sheet below it disagrees with the mesh beyond it, yet the surface
    goes on there through the sheet's faces."""
    sheet = grid_plane(8)                                   # x = 0 is a line of its edges
    hinge = np.array([[0.0, -0.2, 0.0], [0.0, 0.2, 0.0]])
    top = hinge[::-1] + [0.0, 0.0, 0.4]
    fin = PolyMesh(np.concatenate([sheet.vertices, hinge, top]),
                   np.concatenate([sheet.faces, [[81, 82, 83, 84]]]))
    through = PolyMesh(np.concatenate([sheet.vertices, hinge - [0, 0, 0.4], top]),
                       np.concatenate([sheet.faces, [[81, 82, 83, 84]]]))
    mu, ru, rims = rims_of(fin, subdivide_reference(through))
    assert rims == []
    # the seam rule is what keeps it: without it the hinge is one rim cluster, on the hinge
    mu, ru, rims = rims_of(fin, subdivide_reference(through), DetectConfig(open_rim_seam=0))
    (c,) = rims
    assert np.allclose(c.points[:, [0, 2]], mu.vertices[81, [0, 2]])
    # a hole beside the fin is still found: its rim runs along no other face's edge
    holed = remove_faces(fin, [0])
    assert len(rims_of(holed, subdivide_reference(through))[2]) == 1


def test_a_sharp_tip_the_reference_rounds_is_not_a_hole():
    """A thin leaf whose tip the reference cuts short, between two other leaves of the
    reference: near the tip the mesh's rim is farther than open_rim_gap from the reference's
    and the reference has surface beside it, but a dense reference rounds sharp tips off."""
    tip = PolyMesh(np.array([[-0.8, -0.1, 0.0], [0.8, 0.0, 0.0], [-0.8, 0.1, 0.0]]), np.array([[0, 1, 2]]))
    c = 0.008                                               # the reference's tip cut 0.008 short
    y = 0.1 * c / 1.6
    leaves = []
    for s in (1, -1):
        leaves.append([[0.78, s * 0.009, 0.0], [0.85, s * 0.009, 0.0], [0.85, s * 0.05, 0.0], [0.78, s * 0.05, 0.0]])
    v = np.concatenate([[[-0.8, -0.1, 0.0], [0.8 - c, -y, 0.0], [0.8 - c, y, 0.0], [-0.8, 0.1, 0.0]],
                        np.reshape(leaves, (-1, 3))])
    ref = subdivide_reference(PolyMesh(v, np.array([[0, 1, 2, 3], [4, 5, 6, 7], [11, 10, 9, 8]])))
    mu = rims_of(tip, ref)[0]
    assert len(sharp_tips(mu, graph.open_half_edges(mu)[0])) == 1
    assert rims_of(tip, ref)[2] == []
    # the tip rule is what drops it: with open_rim_tip at open_rim_gap the tip is a cluster
    (one,) = rims_of(tip, ref, DetectConfig(open_rim_tip=DetectConfig().open_rim_gap))[2]
    assert np.linalg.norm(one.points - mu.vertices[1], axis=1).max() < DetectConfig().open_rim_tip
    # a tip the reference lacks by more than open_rim_tip is still a hole's rim
    c = 0.05
    v[1:3] = [[0.8 - c, -0.1 * c / 1.6, 0.0], [0.8 - c, 0.1 * c / 1.6, 0.0]]
    short = subdivide_reference(PolyMesh(v, np.array([[0, 1, 2, 3], [4, 5, 6, 7], [11, 10, 9, 8]])))
    (lost,) = rims_of(tip, short)[2]                       # on the tip the reference lacks
    assert np.linalg.norm(lost.points - mu.vertices[1], axis=1).max() < c


def test_a_hole_in_one_side_of_a_two_sided_sheet_is_found():
    """Every rim edge of the hole runs along an edge of the sheet's other side, which faces
    the other way: that is no seam, and the hole stays a hole."""
    sheet = grid_plane(8)
    n = sheet.n_vertices
    two = PolyMesh(np.concatenate([sheet.vertices, sheet.vertices]),
                   np.concatenate([sheet.faces, sheet.faces[:, ::-1] + n]))
    holed = jitter(remove_faces(two, [27]), 1e-3, np.random.default_rng(0))
    ref = subdivide_reference(two)
    (c,) = rims_of(holed, ref)[2]
    lo, hi = two.vertices[two.faces[27]].min(0), two.vertices[two.faces[27]].max(0)
    pts = Similarity.unit_sphere(np.concatenate([ref.vertices, holed.vertices])).invert(c.points)
    assert np.all((pts[:, :2] >= lo[:2] - 0.01) & (pts[:, :2] <= hi[:2] + 0.01))
