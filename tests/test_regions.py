import numpy as np

from configs import RegionConfig
from detection.regions import extract_regions, link_seeds, nearest_faces
from polymesh.proximity import closest_points_on_triangles
from polymesh import graph

from conftest import grid_plane, remove_faces


def assert_valid(mesh, groups, cfg=RegionConfig()):
    seen = np.zeros(mesh.n_faces, dtype=bool)
    for g in groups:
        assert graph.is_connected(mesh, g.target)
        assert len(np.intersect1d(g.target, g.context)) == 0
        # the context is exactly the w_ctx rings around the target
        assert np.array_equal(g.context, np.setdiff1d(graph.grow(mesh, g.target, cfg.w_ctx), g.target))
        faces = np.concatenate([g.target, g.context])
        assert not seen[faces].any()  # groups are disjoint, context included
        seen[faces] = True


def test_closest_point_on_triangle_regions():
    a, b, c = np.array([[0, 0, 0.0]]), np.array([[1, 0, 0.0]]), np.array([[0, 1, 0.0]])
    pts = np.array([[0.2, 0.2, 1], [-1, -1, 0], [2, -0.5, 0], [0.5, -1, 0], [1, 1, 0], [-1, 0.5, 0]])
    want = np.array([[0.2, 0.2, 0], [0, 0, 0], [1, 0, 0], [0.5, 0, 0], [0.5, 0.5, 0], [0, 0.5, 0]])
    n = len(pts)
    got = closest_points_on_triangles(pts, np.repeat(a, n, 0), np.repeat(b, n, 0), np.repeat(c, n, 0))
    assert np.allclose(got, want)


def test_nearest_faces_on_sphere(sphere):
    cent = sphere.face_centroids()
    normals = sphere.face_normals()
    pts = cent + 0.01 * normals
    assert np.array_equal(nearest_faces(sphere, pts), np.arange(sphere.n_faces))


def test_two_far_clusters_give_two_disjoint_connected_groups(sphere):
    c = sphere.face_centroids()
    far = int(np.argmin(c @ c[0]))
    groups = extract_regions(sphere, [c[[0]], c[[far]]])
    assert len(groups) == 2
    assert_valid(sphere, groups)
    assert {0, far} <= set(np.concatenate([g.target for g in groups]))


def test_overlapping_groups_merge_into_one_connected_group(plane):
    c = plane.face_centroids()
    # faces 3 columns apart: 3-ring targets overlap, so one group
    groups = extract_regions(plane, [c[[2 * 8 + 2]], c[[2 * 8 + 6]]])
    assert len(groups) == 1
    assert_valid(plane, groups)


def test_near_groups_whose_contexts_touch_are_merged_and_linked():
    plane = grid_plane(20)
    c = plane.face_centroids()
    # targets (3-ring diamonds) 8 apart in L1 touch only through their contexts
    groups = extract_regions(plane, [c[[10 * 20 + 2]], c[[10 * 20 + 10]]])
    assert len(groups) == 1
    assert_valid(plane, groups)


def test_disconnected_seeds_of_one_cluster_are_linked_by_a_shortest_path():
    plane = grid_plane(20)
    c = plane.face_centroids()
    groups = extract_regions(plane, [c[[0, 19 * 20 + 19]]], RegionConfig(w_B=0, w_ctx=1))
    (g,) = groups
    assert graph.is_connected(plane, g.target)
    assert len(g.target) == 39  # the path between opposite corners: 19 + 19 steps + 1
    assert_valid(plane, groups, RegionConfig(w_B=0))


def test_seeds_in_separate_mesh_components_stay_separate():
    plane = grid_plane(8)
    cut = remove_faces(plane, np.arange(4 * 8, 5 * 8))
    comps = graph.connected_components(cut)
    linked = link_seeds(cut, np.array([comps[0][0], comps[1][0]]))
    assert len(linked) == 2
    c = cut.face_centroids()
    groups = extract_regions(cut, [c[[comps[0][0], comps[1][0]]]])
    assert len(groups) == 2
    assert_valid(cut, groups)


def test_a_face_whose_edges_all_border_the_target_joins_it(plane):
    """Removing a ring of faces would leave the face inside it hanging by its corners."""
    from detection.regions import enclose
    from polymesh import graph

    ring = graph.neighbors(plane, [27])                      # the 4 edge neighbours of quad (3, 3)
    assert 27 not in ring and len(ring) == 4
    assert np.array_equal(enclose(plane, ring), np.union1d(ring, [27]))
    edge = graph.neighbors(plane, [3])                       # quad (0, 3) has an open edge: stays out
    assert np.array_equal(enclose(plane, edge), np.sort(edge))


def test_a_fragment_hemmed_in_by_the_target_and_its_crack_joins_it(plane):
    """Quad (3, 3) beside a lost quad (3, 4): its other edges border the target, its open
    edge runs round a crack whose every other face is the target's.  Removing the target
    would leave it hanging by its corners; with a face outside the target on the crack, or
    for a face at the outline (see above), it stays out."""
    from detection.regions import enclose

    holed = remove_faces(plane, [28])
    new = lambda ids: [i - (i > 28) for i in ids]                # noqa: E731  (ids after removing 28)
    ring = new([19, 35, 26, 20, 36, 29])        # round (3, 3) and round the hole, but (3, 3) itself
    assert np.array_equal(enclose(holed, ring), np.sort(new([19, 35, 26, 20, 36, 29, 27])))
    part = new([19, 35, 26, 20, 36])            # (3, 5) on the crack is not the target's
    assert np.array_equal(np.sort(enclose(holed, part)), np.sort(part))
