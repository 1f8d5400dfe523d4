import numpy as np
import pytest

from polymesh import MeshError, PolyMesh, Similarity, load, save
from polymesh import graph
from polymesh.io import ply_bytes
from polymesh.sampling import sample_surface
from polymesh.collapse import collapse_flat
from polymesh.graph import boundary_edges, nonmanifold_edges, triangle_outlines
from polymesh.triangulate import face_areas, triangle_normals, triangulate

from conftest import SAMPLES, box_grid, grid_plane, remove_faces


def mixed_mesh():
    """Two quads and a triangle, sharing edges, plus a pentagon."""
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0], [1, 2, 0],
                  [3, 0, 0], [3.5, 1, 0], [3, 2, 0]], dtype=float) + 0.1234567890123
    f = [[0, 1, 4, 3], [1, 2, 5, 4], [3, 4, 6], [2, 7, 8, 9, 5]]
    out = np.full((4, 5), -1)
    for i, r in enumerate(f):
        out[i, : len(r)] = r
    return PolyMesh(v, out)


@pytest.mark.parametrize("ext", [".obj", ".ply"])
def test_roundtrip_keeps_quads_order_and_exact_coordinates(tmp_path, ext):
    m = mixed_mesh()
    m.vertices[0] = [np.pi, -1 / 3, 1e-17]
    save(m, tmp_path / f"m{ext}")
    back = load(tmp_path / f"m{ext}")
    assert np.array_equal(back.vertices, m.vertices)  # bit-exact
    assert np.array_equal(back.faces, m.faces)        # same order, quads and n-gons kept
    assert list(back.face_sizes) == [4, 4, 3, 5]


def test_ascii_ply_with_extra_properties(tmp_path):
    text = """ply
format ascii 1.0
element vertex 4
property float x
property float y
property float z
property uchar red
element face 2
property list uchar int vertex_indices
property uchar flags
end_header
0 0 0 255
1 0 0 255
1 1 0 255
0 1 0 255
4 0 1 2 3 7
3 0 2 3 1
"""
    (tmp_path / "a.ply").write_text(text)
    m = load(tmp_path / "a.ply")
    assert m.faces.tolist() == [[0, 1, 2, 3], [0, 2, 3, -1]]
    assert np.array_equal(m.vertices[2], [1, 1, 0])


def test_binary_ply_mixed_sizes(tmp_path):
    m = mixed_mesh()
    (tmp_path / "b.ply").write_bytes(ply_bytes(m))
    assert np.array_equal(load(tmp_path / "b.ply").faces, m.faces)


def test_obj_negative_indices_and_slashes(tmp_path):
    (tmp_path / "n.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nf -4/1 -3/1 -2/1 -1/1\n")
    assert load(tmp_path / "n.obj").faces.tolist() == [[0, 1, 2, 3]]


def test_stl_and_glb_read_via_trimesh(tmp_path):
    import trimesh

    box = trimesh.creation.box()
    for ext in ("stl", "glb"):
        box.export(tmp_path / f"box.{ext}")
        m = load(tmp_path / f"box.{ext}")
        assert m.n_faces == 12 and m.n_vertices == 8  # welded back to the box's 8 corners
        assert len(graph.boundary_edges(m)) == 0


@pytest.mark.parametrize("content, message", [
    ("", "empty mesh"),
    ("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "NaN"),
    ("v 0 0 0\nv 1 0 0\nf 1 2 9\n", "line 3 has vertex index 9, past the end (2 vertices)"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\n# c\nf 1 2 3 -4\n", "line 5 has relative vertex index -4, before the first"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 -4 2 3\n", "line 4 has relative vertex index -4"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "line 4 has vertex index 0"),
    ("v 0 0 x\n", "bad vertex"),
    ("v 0 0 0\nv 1e300 0 0\nv 0 1 0\nf 1 2 3\n", "coordinates too large"),
    ("v 0 0 0\nv 1e-300 0 0\nv 0 1e-300 0\nf 1 2 3\n", "too small to normalize"),
    ("v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n", "too small to normalize"),
])
def test_bad_files_give_one_line_errors(tmp_path, content, message):
    p = tmp_path / "bad.obj"
    p.write_text(content)
    with pytest.raises(MeshError) as e:
        load(p)
    assert message in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("scale", [1e-120, 1e-6, 1e6, 1e120])
def test_any_scale_the_normalization_keeps_exact_is_read(tmp_path, scale):
    m = mixed_mesh()
    save(PolyMesh(m.vertices * scale, m.faces), tmp_path / "m.obj")
    got = load(tmp_path / "m.obj")
    assert np.array_equal(got.vertices, m.vertices * scale)
    u = Similarity.unit_sphere(got.vertices).apply(got.vertices)
    assert np.isclose(np.linalg.norm(u, axis=1).max(), 1.0)


@pytest.mark.parametrize("ext", [".obj", ".ply", ".stl", ".off", ".glb", ".gltf"])
def test_every_format_read_is_written_in_that_format(tmp_path, ext):
    """A repaired mesh goes back in its input's format: the same vertices, the same faces
    (STL/OFF/GLB/GLTF hold triangles: the faces' fan triangulation)."""
    from polymesh.io import load_bytes, mesh_bytes
    from polymesh.triangulate import triangulate

    m = mixed_mesh()
    got = load_bytes(mesh_bytes(m, ext), ext)
    if ext in (".obj", ".ply"):
        assert np.array_equal(got.vertices, m.vertices) and np.array_equal(got.faces, m.faces)
    else:
        tris, _ = triangulate(m)
        want = {tuple(sorted(map(tuple, m.vertices[t].round(6).tolist()))) for t in tris}
        have = {tuple(sorted(map(tuple, got.vertices[t].round(6).tolist()))) for t in got.faces}
        assert have == want and got.n_faces == len(tris)


def test_unreadable_binary_and_unknown_format(tmp_path):
    (tmp_path / "x.ply").write_bytes(b"\x00\x01garbage")
    with pytest.raises(MeshError, match="not a PLY"):
        load(tmp_path / "x.ply")
    (tmp_path / "x.fbx").write_text("?")
    with pytest.raises(MeshError, match="unsupported"):
        load(tmp_path / "x.fbx")
    with pytest.raises(MeshError, match="no such file"):
        load(tmp_path / "missing.obj")


def test_atomic_write_leaves_no_temporary(tmp_path):
    save(mixed_mesh(), tmp_path / "out.obj")
    assert [p.name for p in tmp_path.iterdir()] == ["out.obj"]


def test_quad_sphere_adjacency_and_closedness(sphere):
    adj = graph.face_adjacency(sphere)
    assert sphere.n_faces == 6 * 36
    assert np.all(np.asarray(adj.sum(axis=1)).ravel() == 4)  # every quad has 4 edge neighbors
    assert (adj != adj.T).nnz == 0
    assert len(graph.boundary_edges(sphere)) == 0
    assert len(graph.connected_components(sphere)) == 1


def test_bfs_rings_on_grid(plane):
    center = 3 * 8 + 3  # face (3, 3) of the 8 x 8 sheet
    rings = graph.bfs_rings(plane, [center], 2)
    # rings on a quad grid with edge adjacency are L1 diamonds: 1, 4, 8 faces
    assert [len(r) for r in rings] == [1, 4, 8]
    i, j = np.divmod(rings[2], 8)
    assert np.all(np.abs(i - 3) + np.abs(j - 3) == 2)


def test_boundary_loops_of_sheet_and_hole(plane):
    loops = graph.boundary_loops(plane)
    assert len(loops) == 1 and len(loops[0]) == 32
    holed = remove_faces(plane, [3 * 8 + 3])
    loops = sorted(graph.boundary_loops(holed), key=len)
    assert [len(l) for l in loops] == [4, 32]
    assert set(loops[0]) == set(plane.faces[27].tolist())


def test_components_and_shortest_path(plane):
    # cut the sheet into two halves by removing column 4
    cut = remove_faces(plane, np.arange(4 * 8, 5 * 8))
    comps = graph.connected_components(cut)
    assert [len(c) for c in comps] == [32, 24]
    assert graph.shortest_path(cut, comps[0][:1], comps[1][:1]) is None
    path = graph.shortest_path(plane, [0], [63])
    assert len(path) == 15 and path[0] == 0 and path[-1] == 63
    adj = graph.face_adjacency(plane)
    assert all(adj[a, b] for a, b in zip(path[:-1], path[1:]))


def test_region_boundary_vertices(plane):
    region = graph.grow(plane, [27], 1)
    bv = graph.region_boundary_vertices(plane, region)
    holed = remove_faces(plane, region)
    hole_loop = min(graph.boundary_loops(holed), key=len)
    assert set(bv.tolist()) == set(hole_loop.tolist())


def test_normalization_round_trip():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(100, 3)) * 7 + 3
    t = Similarity.unit_sphere(pts)
    u = t.apply(pts)
    assert np.isclose(np.linalg.norm(u, axis=1).max(), 1.0)
    assert np.allclose(t.invert(u), pts)


def test_triangulation_map_and_areas():
    m = mixed_mesh()
    tris, face_of = triangulate(m)
    assert face_of.tolist() == [0, 0, 1, 1, 2, 3, 3, 3]
    assert np.allclose(face_areas(m), [1, 1, 0.5, 2.0])


def test_sampling_is_area_weighted_and_on_the_surface():
    m = mixed_mesh()
    pts, face = sample_surface(m, 40000, rng=0)
    assert np.allclose(pts[:, 2], m.vertices[0, 2])
    frac = np.bincount(face, minlength=4) / len(face)
    assert np.allclose(frac, face_areas(m) / face_areas(m).sum(), atol=0.01)


def test_samples_load_with_quads():
    m = load(SAMPLES / "meshes" / "terrace_hole.obj")
    assert (m.face_sizes == 4).sum() > 100


def test_face_widths_are_the_narrowest_triangle_heights():
    from polymesh.triangulate import face_widths

    v = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0], [1, 0.01, 0]], float)
    m = PolyMesh(v, np.array([[0, 1, 2, 3], [0, 1, 4, -1]]))
    # the 2 x 1 quad's fan triangles have height 2 / sqrt(5) over their diagonal; the sliver 0.01
    assert np.allclose(face_widths(m), [2 / np.sqrt(5), 0.01])


def test_within_distance_is_the_exact_distance_test():
    """Against brute force, on points around a sphere and triangles of every size (a big one
    across it too), for several eps, and in chunks of a few triangles."""
    import trimesh

    from polymesh.proximity import distance_to_triangles, within_distance

    s = trimesh.creation.icosphere(2)
    v = np.concatenate([np.asarray(s.vertices), [[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.5, 0.0]]])
    t = np.concatenate([np.asarray(s.faces), [[len(v) - 3, len(v) - 2, len(v) - 1]]])
    rng = np.random.default_rng(3)
    p = rng.normal(size=(4000, 3))
    p = p / np.linalg.norm(p, axis=1, keepdims=True) * rng.uniform(0.9, 1.1, (4000, 1))
    d = distance_to_triangles(p, v, t)
    for eps in (1 / 256, 0.02, 0.1):
        exact = d <= eps
        assert 0 < exact.sum() < len(p)
        np.testing.assert_array_equal(within_distance(p, v, t, eps), exact)
        np.testing.assert_array_equal(within_distance(p, v, t, eps, chunk=20000), exact)
    # facing: only the triangles facing the point's way count (the brute force's own rule)
    from polymesh.proximity import closest_on_triangles

    pn = np.where(rng.random((len(p), 1)) < 0.5, 1.0, -1.0) * p / np.linalg.norm(p, axis=1, keepdims=True)
    tn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    df = closest_on_triangles(p, v, t, facing=(pn, tn))[0]
    for eps in (1 / 256, 0.02, 0.1):
        exact = df <= eps
        assert 0 < exact.sum() < (d <= eps).sum()
        np.testing.assert_array_equal(within_distance(p, v, t, eps, facing=(pn, tn)), exact)


def test_triangle_index_answers_as_brute_force():
    """The index built once gives the brute force's distances, closest points and (lowest id
    on ties) triangles, with and without max_dist and the facing rule, on a sphere with a big
    triangle across it and a fan of slivers (pieces of very different sizes); within and
    labels_within agree with the exact distances."""
    import trimesh

    from polymesh.proximity import TriangleIndex, closest_on_triangles, labels_within

    s = trimesh.creation.icosphere(3)
    n = 300
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    fan_v = np.concatenate([[[0.0, 0, 1.3]], np.stack([np.cos(a), np.sin(a), 1.3 + 0 * a], 1)])
    fan_t = np.stack([np.zeros(n, int), 1 + np.arange(n), 1 + (np.arange(n) + 1) % n], 1)
    v = np.concatenate([np.asarray(s.vertices), [[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.5, 0.0]], fan_v])
    k = len(s.vertices)
    t = np.concatenate([np.asarray(s.faces), [[k, k + 1, k + 2]], fan_t + k + 3])
    tn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    index = TriangleIndex(v, t, tn)
    rng = np.random.default_rng(7)
    p = rng.normal(size=(3000, 3))
    p = p / np.linalg.norm(p, axis=1, keepdims=True) * rng.uniform(0.5, 1.6, (3000, 1))
    p = np.concatenate([p, v[t[:50]].mean(1), v[:50]])       # centroids and corners: ties between triangles
    pn = rng.normal(size=p.shape)
    for facing in (None, pn):
        brute_d, brute_q = closest_on_triangles(p, v, t, facing=None if facing is None else (facing, tn))
        d, q, tri = index.closest(p, facing=facing)
        np.testing.assert_array_equal(d, brute_d)
        np.testing.assert_array_equal(q, brute_q)
        assert (tri >= 0).all()
        for max_dist in (0.01, 0.1):
            dm, qm, tm = index.closest(p, max_dist, facing=facing)
            near = brute_d <= max_dist
            assert 0 < near.sum() < len(p)
            np.testing.assert_array_equal(dm[near], brute_d[near])
            np.testing.assert_array_equal(qm[near], brute_q[near])
            assert np.isinf(dm[~near]).all() and (tm[~near] == -1).all()
    brute_d = closest_on_triangles(p, v, t)[0]
    labels = np.r_[np.zeros(len(s.faces), int), 1, np.full(n, 2)]
    for eps in (1e-3, 0.05, 0.4):
        np.testing.assert_array_equal(index.within(p, eps), brute_d <= eps)
        np.testing.assert_array_equal(index.labels_within(p, eps, labels), labels_within(p, v, t, labels, eps))
    assert index.R < 0.2                          # the big triangle and the long slivers were cut
    # no triangle faces the points' way anywhere: every one is looked at, and none is the answer
    sq = TriangleIndex(v[:3], np.array([[0, 1, 2]]), np.array([[0.0, 0, 1]]))
    d, q, tri = sq.closest(p[:20], facing=np.array([0.0, 0, -1]))
    assert np.isinf(d).all() and np.isnan(q).all() and (tri == -1).all()


@pytest.mark.parametrize("corners", [3, 4])
def test_dense_obj_is_read_with_numpy_as_line_by_line(tmp_path, monkeypatch, corners):
    """A dense mesh's OBJ (one corner count, plain indices) goes through the numpy reader and
    reads exactly as the line-by-line reader does; anything else falls back to it, errors and
    their line numbers included."""
    import polymesh.io as io

    rng = np.random.default_rng(0)
    v = rng.normal(size=(1500, 3)) * 10.0 ** rng.integers(-5, 5, (1500, 1))
    f = rng.integers(0, len(v), (1200, corners))
    text = "# dense\nmtllib x.mtl\n" + "".join(f"v {a!r} {b!r} {c!r}\n" for a, b, c in v.tolist()) + \
        "vn 0 0 1\n" + "".join("f " + " ".join(str(i + 1) for i in row) + "\n" for row in f)
    path = tmp_path / "dense.obj"
    path.write_text(text)
    assert io._read_obj_fast(path.read_bytes()) is not None
    fast = load(path)
    monkeypatch.setattr(io, "_read_obj_fast", lambda data: None)
    slow = load(path)
    np.testing.assert_array_equal(fast.vertices, slow.vertices)
    np.testing.assert_array_equal(fast.faces, slow.faces)
    monkeypatch.undo()
    for other in (text + "f 1 2 3 4 5\n", text + " v 1 2 3\n", text.replace("f 1", "f 1/1", 1),
                  text + f"f 1 2 {len(v) + 7}\n", text + "v 1 2 nan3\n"):
        assert io._read_obj_fast(other.encode()) is None
    path.write_text(text + f"f 1 2 {len(v) + 7}\n")
    with pytest.raises(MeshError, match=f"line {text.count(chr(10)) + 1} has vertex index {len(v) + 7}"):
        load(path)


def test_bisection_covers_each_triangle_exactly_with_small_pieces():
    from polymesh.proximity import bisect_triangles

    rng = np.random.default_rng(0)
    tv = rng.normal(size=(50, 3, 3))
    tv[0] = [[0, 0, 0], [10, 0, 0], [10, 0.001, 0]]                    # a sliver
    pieces, owner = bisect_triangles(tv, 0.1)
    radius = np.linalg.norm(pieces - pieces.mean(1, keepdims=True), axis=2).max(1)
    assert radius.max() <= 0.1
    area = lambda t: np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1) / 2
    np.testing.assert_allclose(np.bincount(owner, area(pieces), len(tv)), area(tv), rtol=1e-9)
    # every piece lies in its triangle's plane and inside it (barycentric coordinates >= 0)
    for p, o in zip(pieces[::97], owner[::97]):
        a, b, c = tv[o]
        m = np.stack([b - a, c - a], 1)
        for q in p:
            uv, res, *_ = np.linalg.lstsq(m, q - a, rcond=None)
            assert np.allclose(m @ uv, q - a, atol=1e-9) and uv.min() >= -1e-9 and uv.sum() <= 1 + 1e-9
    few, _ = bisect_triangles(tv, 1e-6, max_pieces=5000)                # the cap holds
    assert len(few) <= 5000


def test_within_distance_on_a_fan_of_slivers_is_exact():
    """A 600-gon fanned from its centre: every triangle's ball holds every point, yet the
    answer is the brute force's (the pieces are what is measured)."""
    from polymesh.proximity import distance_to_triangles, within_distance

    n = 600
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    v = np.concatenate([[[0.0, 0, 0]], np.stack([np.cos(a), np.sin(a), 0 * a], 1)])
    t = np.stack([np.zeros(n, int), 1 + np.arange(n), 1 + (np.arange(n) + 1) % n], 1)
    rng = np.random.default_rng(1)
    p = rng.uniform(-1.1, 1.1, (3000, 3)) * [1, 1, 0.01]
    exact = distance_to_triangles(p, v, t) <= 0.003
    assert 0 < exact.sum() < len(p)
    np.testing.assert_array_equal(within_distance(p, v, t, 0.003), exact)


def test_segments_along_agrees_with_point_segment_distances():
    """A segment lies along others when its ends and midpoint each lie within tol of one."""
    from polymesh.proximity import segment_distance, segments_along

    rng = np.random.default_rng(5)
    A = rng.uniform(-1, 1, (300, 3))
    B = A + rng.normal(0, 0.1, (300, 3))
    P = A[:100] + (B[:100] - A[:100]) * 0.1 + rng.normal(0, 0.004, (100, 3))   # along, up to noise
    Q = A[:100] + (B[:100] - A[:100]) * 0.9 + rng.normal(0, 0.004, (100, 3))
    P = np.concatenate([P, rng.uniform(-1, 1, (100, 3))])                          # and random ones
    Q = np.concatenate([Q, rng.uniform(-1, 1, (100, 3))])
    for tol in (0.005, 0.02):
        brute = np.array([max(np.min([np.linalg.norm(x - (a + np.clip((x - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
                                                          * (b - a))) for a, b in zip(A, B)]) for x in (p, q, (p + q) / 2))
                          for p, q in zip(P, Q)]) <= tol
        assert 0 < brute.sum() < len(P)
        np.testing.assert_array_equal(segments_along(P, Q, A, B, tol), brute)
    np.testing.assert_allclose(segment_distance(P[:5], A, B),
                               [min(np.linalg.norm(x - (a + np.clip((x - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1) * (b - a)))
                                    for a, b in zip(A, B)) for x in P[:5]])


# --- coherent winding -------------------------------------------------------------------------
def _coherent(faces) -> bool:
    """Every edge traversed at most once in each direction (no two faces wound against each other)."""
    from polymesh.graph import half_edges
    he, _ = half_edges(faces)
    return len(np.unique(he, axis=0)) == len(he)


def test_reversed_faces_keep_the_first_corner_and_the_padding():
    from polymesh.orient import reversed_faces
    f = np.array([[0, 1, 2, -1], [0, 1, 2, 3], [4, 5, 6, 7]])
    assert reversed_faces(f, np.array([True, True, False])).tolist() == [[0, 2, 1, -1], [0, 3, 2, 1], [4, 5, 6, 7]]
    assert np.array_equal(reversed_faces(reversed_faces(f)), f)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_orient_coherently_undoes_any_turned_over_faces_of_a_patch(sphere, seed):
    """A patch of the sphere (quads and triangles) with random faces turned over comes back as
    it was: coherent with itself and with the faces around it."""
    from polymesh.orient import orient_coherently, reversed_faces
    rng = np.random.default_rng(seed)
    region = graph.grow(sphere, [int(rng.integers(sphere.n_faces))], 2)
    quads = sphere.faces[region]
    tris = np.concatenate([np.c_[quads[:, [0, 1, 2]], -np.ones(len(quads), int)],
                           np.c_[quads[:, [0, 2, 3]], -np.ones(len(quads), int)]])
    patch = np.concatenate([quads[::2], tris[1:len(quads):2], tris[len(quads) + 1::2]])   # a mixed patch
    rest = remove_faces(sphere, region).faces
    assert _coherent(np.concatenate([rest, patch]))
    for turn in (rng.random(len(patch)) < 0.5, np.ones(len(patch), bool)):
        wrong = reversed_faces(patch, turn)
        assert not _coherent(np.concatenate([rest, wrong]))
        fixed, flipped = orient_coherently(wrong, rest)
        assert np.array_equal(fixed, patch) and np.array_equal(flipped, turn)


def test_orient_coherently_leaves_what_it_cannot_decide(plane):
    """A patch component that touches no fixed face, and a Moebius strip (no coherent winding
    exists), stay as generated; so does an empty patch."""
    from polymesh.orient import orient_coherently, reversed_faces
    region = graph.grow(plane, [27], 1)
    rest = remove_faces(plane, region).faces
    far = plane.faces[region] + plane.n_vertices          # the same faces on vertices of their own
    turned = reversed_faces(far, np.arange(len(far)) % 2 == 0)
    fixed, flipped = orient_coherently(turned, rest)
    assert not flipped.any() and np.array_equal(fixed, turned)
    n = 6                                                  # top i, bottom n + i; the last quad twisted
    strip = np.array([[i, n + i, n + i + 1, i + 1] for i in range(n - 1)] + [[n - 1, 2 * n - 1, 0, n]])
    fixed, flipped = orient_coherently(strip, np.zeros((0, 4), np.int64))
    assert not flipped.any() and np.array_equal(fixed, strip)
    fixed, flipped = orient_coherently(np.zeros((0, 4), np.int64), rest)
    assert fixed.shape == (0, 4) and flipped.shape == (0,)


def test_split_edges_splits_interior_chords_only_and_keeps_the_loop():
    from polymesh.split import split_edges

    ang = np.linspace(0, 2 * np.pi, 13)[:-1]
    P = np.stack([np.cos(ang), np.sin(ang), np.zeros(12)], 1)
    tri = np.stack([np.zeros(10, np.int64), np.arange(1, 11), np.arange(2, 12)], 1)   # a fan
    new_v, out = split_edges(P, tri, max_edge=0.6, levels=6)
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


def test_collapse_flat_leaves_a_flat_patch_with_no_interior_vertex():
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
    out = collapse_flat(V, tris, fixed, 2.0)
    assert not np.isin(out, np.flatnonzero(~fixed)).any()
    assert len(out) == fixed.sum() - 2                                     # a polygon's triangulation
    m = PolyMesh(V, out)
    nrm = triangle_normals(m)
    assert (nrm[:, 2] > 0.999).all()
    area = 0.5 * np.linalg.norm(np.cross(V[out[:, 1]] - V[out[:, 0]], V[out[:, 2]] - V[out[:, 0]]), axis=1)
    assert np.isclose(area.sum(), 1.0)
    assert len(nonmanifold_edges(m)) == 0 and len(boundary_edges(m)) == 4 * n


def test_collapse_flat_keeps_a_corner():
    """On a box's reference triangles with nothing fixed, collapses run along faces and
    creases but never move a corner: the box keeps its eight corners and its volume."""
    box = box_grid((1.0, 1.0, 1.0), (3, 3, 3))
    tris, _ = triangulate(box)
    out = collapse_flat(box.vertices, tris, np.zeros(box.n_vertices, bool), 2.0)
    used = np.unique(out)
    corners = np.flatnonzero((np.abs(box.vertices) == 0.5).all(1))
    assert set(corners) <= set(used.tolist()) and len(out) < len(tris)
    V = box.vertices
    vol = np.einsum("ij,ij->i", V[out[:, 0]], np.cross(V[out[:, 1]], V[out[:, 2]])).sum() / 6
    assert np.isclose(vol, 1.0)
    m = PolyMesh(V, out)
    assert len(nonmanifold_edges(m)) == 0 and len(boundary_edges(m)) == 0


def test_triangle_outlines_refuse_a_pinch():
    """Two triangles touching at one vertex: their outline passes it twice."""
    tris = np.array([[0, 1, 2], [0, 3, 4]])
    assert triangle_outlines(tris) is None
    assert [len(c) for c in triangle_outlines(tris[:1])] == [3]


def _dense_square(n: int = 12, bump: float = 0.0):
    """An n x n grid of the unit square in 2 n^2 triangles facing +z (z = bump x y (1-x) (1-y))."""
    xs = np.linspace(0, 1, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), bump * (X * Y * (1 - X) * (1 - Y)).ravel()], 1)
    idx = np.arange(X.size).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return V, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def test_decimate_brings_a_dense_flat_patch_to_its_budget_and_keeps_its_outline():
    """A flat square of 288 triangles, nothing fixed but its outline: decimated to 60, it
    stays one manifold sheet over the same area, wound the same way, its outline untouched."""
    from polymesh.collapse import decimate

    V, T = _dense_square()
    out = decimate(V, T, np.zeros(len(V), bool), 60)
    assert len(out) <= 60
    key = lambda t: set(map(tuple, np.sort(boundary_edges(PolyMesh(V, t)), 1).tolist()))
    assert key(out) == key(T)                                   # the outline, exactly
    assert len(nonmanifold_edges(PolyMesh(V, out))) == 0
    n = np.cross(V[out[:, 1]] - V[out[:, 0]], V[out[:, 2]] - V[out[:, 0]])
    assert (n[:, 2] > 0).all()                                  # none flipped
    assert np.isclose(0.5 * n[:, 2].sum(), 1.0)                 # the square covered exactly once


def test_decimate_slides_an_outline_along_where_it_should_lie_and_keeps_its_corners():
    """The flat square with its outline free to slide along the square's sides (`slide`,
    `along`): decimated as far as it goes, it is the square's two triangles, its four corners
    (a corner cut would leave an edge off the sides); a test that refuses every outline edge
    leaves the outline as it was."""
    from polymesh.collapse import decimate

    V, T = _dense_square()
    free = np.ones(len(V), bool)
    on_sides = lambda P, Q: bool(np.all((np.isclose(P[:, :2], Q[:, :2]) & np.isclose(P[:, :2] % 1, 0)).any(1)))
    out = decimate(V, T, np.zeros(len(V), bool), 1, slide=free, along=on_sides)
    assert len(out) == 2
    assert set(np.unique(out).tolist()) == {0, 12, 156, 168}                # the corners
    n = np.cross(V[out[:, 1]] - V[out[:, 0]], V[out[:, 2]] - V[out[:, 0]])
    assert (n[:, 2] > 0).all() and np.isclose(0.5 * n[:, 2].sum(), 1.0)
    kept = decimate(V, T, np.zeros(len(V), bool), 1, slide=free, along=lambda P, Q: False)
    key = lambda t: set(map(tuple, np.sort(boundary_edges(PolyMesh(V, t)), 1).tolist()))
    assert key(kept) == key(T)


def test_decimate_keeps_every_collapse_its_test_refuses():
    from polymesh.collapse import decimate

    V, T = _dense_square(4)
    assert np.array_equal(decimate(V, T, np.zeros(len(V), bool), 10, accept=lambda P, t: False), T)
    assert np.array_equal(decimate(V, T, np.ones(len(V), bool), 10), T)


def test_decimate_on_a_reference_keeps_the_patch_on_it():
    """A curved dense patch decimated against itself as the reference: the triangles left
    lie within the tolerance of it (90% of their probes, all within twice that), and a
    tighter tolerance leaves more triangles."""
    from repair.fit import decimate_on
    from repair.reference import ReferenceQueries

    V, T = _dense_square(16, bump=3.0)
    ref = ReferenceQueries(PolyMesh(V, T))
    loose = decimate_on(ref, V, T, np.zeros(len(V), bool), 40, 0.01)
    tight = decimate_on(ref, V, T, np.zeros(len(V), bool), 40, 0.001)
    assert len(loose) < len(tight) < len(T)
    for out, tol in ((loose, 0.01), (tight, 0.001)):
        a, b, c = V[out[:, 0]], V[out[:, 1]], V[out[:, 2]]
        pts = np.concatenate([(a + b + c) / 3, (a + b) / 2])
        d = ref.distance(pts, 1.0)
        assert d.max() <= 2 * tol + 1e-12 and np.quantile(d, 0.9) <= tol + 1e-12


def test_facing_a_sheet_inside_a_thin_shell_agrees_and_a_flip_on_a_thin_solid_does_not():
    """A single-sided sheet (a jittered grid) facing up, 0.0006 below the middle of a closed
    slab 0.007 thick (a dense reference's shell round it is rarely centred): the wall facing
    the other way lies within the facing test's depth tolerance, so without the shell rule most
    of its faces read inside out, with it none.  The slab as the mesh, its top faces flipped:
    the mesh has a second layer there (its bottom), so they are inside out either way."""
    from conftest import box_grid
    from polymesh.facing import inverted_faces
    from polymesh.rays import RayScene

    slab = box_grid((1.6, 1.6, 0.007), (8, 8, 1))
    scene = RayScene(slab)
    rng = np.random.default_rng(0)
    grid = _dense_square(10)
    V = (grid[0] - [0.5, 0.5, 0]) * [1.4, 1.4, 0] + np.c_[np.zeros((len(grid[0]), 2)),
                                                      rng.uniform(-4e-4, 4e-4, len(grid[0])) - 6e-4]
    sheet = PolyMesh(V, grid[1])
    assert inverted_faces(sheet, scene, 0.01).mean() > 0.5
    assert not inverted_faces(sheet, scene, 0.01, shell=(0.03, 0.0002, RayScene(sheet))).any()
    top = slab.face_centroids()[:, 2] > 0
    flipped = PolyMesh(slab.vertices, np.where(top[:, None], slab.faces[:, ::-1], slab.faces))
    for shell in (None, (0.03, 0.0002, RayScene(flipped))):        # its bottom is a second layer
        assert np.array_equal(inverted_faces(flipped, scene, 0.01, shell=shell), top)


@pytest.mark.parametrize("k", [0, 1, 7, 5000])
def test_unique_pairs_is_numpys_row_unique(k):
    """The one-key unique gives numpy's row-wise unique exactly: rows, inverse and counts, in
    the same order (the face graph and every edge table rely on it)."""
    p = np.random.default_rng(k).integers(0, 40, (k, 2))
    uniq, inv, cnt = graph.unique_pairs(p, return_inverse=True, return_counts=True)
    if k:
        want = np.unique(p, axis=0, return_inverse=True, return_counts=True)
        assert np.array_equal(uniq, want[0]) and np.array_equal(inv.reshape(-1), want[1].reshape(-1))
        assert np.array_equal(cnt, want[2])
        assert np.array_equal(graph.unique_pairs(p), want[0])
    assert np.array_equal(uniq[inv.reshape(-1)], p.reshape(-1, 2)) and cnt.sum() == k


def test_region_rim_is_the_regions_half_edges_whose_other_side_is_outside():
    from polymesh.graph import half_edges, region_rim
    mesh = grid_plane(5)
    target = np.array([6, 7, 11, 12, 0])         # a 2 x 2 block inside, and a corner face on the border
    rim = {tuple(e) for e in region_rim(mesh, target).tolist()}
    inside = {tuple(e) for e in half_edges(mesh.faces[target])[0].tolist()}
    outside = {tuple(e) for e in half_edges(np.delete(mesh.faces, target, 0))[0].tolist()}
    assert rim == {e for e in inside if (e[1], e[0]) in outside}
    assert len(rim) == 8 + 2                      # the block's loop, and the corner face's two inner edges


def test_inside_out_parts_are_the_closed_parts_with_negative_volume():
    from polymesh.orient import inside_out_parts

    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    quads = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
    box = PolyMesh(v, quads)                                 # wound outward
    assert inside_out_parts(box) == []
    # two boxes, the second turned inside out: only its faces
    two = PolyMesh(np.concatenate([v, v + [5, 0, 0]]), np.concatenate([quads, quads[:, ::-1] + 8]))
    (bad,) = inside_out_parts(two)
    assert sorted(bad.tolist()) == list(range(6, 12))
    # an open box turned inside out has no volume to judge: not counted
    assert inside_out_parts(PolyMesh(v, quads[:5, ::-1])) == []


def test_open_half_edges_by_one_sort_match_the_edge_groups():
    """The dense-reference path of open_half_edges (one sort of the edge keys, no edge_groups)
    gives the same half-edges, in the same order, with the same faces, as counting through
    edge_groups: on triangles with open, doubled and three-face edges, and on polygons."""
    rng = np.random.default_rng(3)
    tris = rng.integers(0, 40, size=(300, 3))
    tris = tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])]
    quads = np.concatenate([tris[:50], np.full((50, 1), -1)], axis=1)
    quads[:25, 3] = (quads[:25, 0] + 1) % 40 + 40      # half of them quads with a vertex of their own
    for faces, n in ((tris, 40), (quads, 80)):
        V = rng.normal(size=(n, 3))
        fast = graph.open_half_edges(PolyMesh(V, faces))
        counted = PolyMesh(V, faces)
        _, inv, counts = graph.edge_groups(counted)
        he, face_of = graph.directed_edges(counted)
        single = counts[inv] == 1
        assert 0 < single.sum() < len(he) and (counts > 2).any()
        assert np.array_equal(fast[0], he[single]) and np.array_equal(fast[1], face_of[single])
        assert np.array_equal(graph.open_half_edges(counted)[0], he[single])


def test_used_vertices_are_the_sorted_vertices_of_some_face():
    from polymesh.transform import used_vertices
    V = np.arange(30, dtype=float).reshape(10, 3)
    m = PolyMesh(V, np.array([[7, 2, 5, -1], [2, 9, 0, 5]]))
    assert np.array_equal(used_vertices(m), V[[0, 2, 5, 7, 9]])


def _closest_distance(points, V, T):
    """Exact distance from each point to a triangle mesh (through the reference's index)."""
    from polymesh.proximity import TriangleIndex
    return TriangleIndex(V, T).closest(points)[0]


def test_vertex_clustering_keeps_a_dense_shell_near_itself_and_both_sides_apart():
    """A dense sphere and, inside it, a thin shell (two sides 0.08 cells apart, as a
    marching-cubes reference wraps a sheet): the clustered copy has far fewer triangles, every
    vertex of it within a tenth of a cell of the input surface, no triangle wound against the
    input triangles it stands for, and each input triangle maps to a copy triangle of its own
    side (the sides do not merge)."""
    from polymesh.clustering import cluster_vertices
    from conftest import cube_sphere
    outer = cube_sphere(40, 1.0)
    T0, _ = triangulate(outer)
    plate = grid_plane(60)
    Tp, _ = triangulate(plate)
    cell = 0.1
    top = plate.vertices * [0.6, 0.6, 0] + [0, 0, 0.004]
    bottom = plate.vertices * [0.6, 0.6, 0] - [0, 0, 0.004]
    V = np.concatenate([outer.vertices, top, bottom])
    n0, n1 = len(outer.vertices), len(plate.vertices)
    T = np.concatenate([T0, Tp + n0, Tp[:, ::-1] + n0 + n1])      # the shell's sides face outwards
    Vc, Tc, of = cluster_vertices(V, T, cell)
    assert len(Tc) < 0.5 * len(T)
    assert _closest_distance(Vc, V, T).max() < 0.1 * cell
    nin = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    nout = np.cross(Vc[Tc[:, 1]] - Vc[Tc[:, 0]], Vc[Tc[:, 2]] - Vc[Tc[:, 0]])
    assert (of >= 0).all() and of.max() < len(Tc)
    agree = np.einsum("ij,ij->i", nin / np.linalg.norm(nin, axis=1, keepdims=True),
                      nout[of] / np.linalg.norm(nout[of], axis=1, keepdims=True))
    assert np.percentile(agree, 1) > 0.5 and agree.min() > -0.2
    shell = np.arange(len(T0), len(T))
    side = np.sign(Vc[Tc[of[shell]]].mean(axis=1)[:, 2])
    assert np.array_equal(side, np.where(shell < len(T0) + len(Tp), 1.0, -1.0))
