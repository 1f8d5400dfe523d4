"""Fitting a patch's new vertices to the reference (repair/fit.py) and the triangle locator."""
import numpy as np
import trimesh

from polymesh import PolyMesh
from polymesh.graph import boundary_edges, nonmanifold_edges
from polymesh.proximity import TriangleLocator, closest_on_triangles, distance_near, distance_to_triangles
from repair.fit import fit_patch, patch_locator, reference_locator
from repair.reference import ReferenceQueries


def _sphere():
    s = trimesh.creation.icosphere(3)
    return np.asarray(s.vertices, float), np.asarray(s.faces, np.int64)


def _cap(center_z):
    """A fan of 8 triangles: a ring on the unit sphere at polar angle 0.5 (fixed) and one new
    vertex in the middle at height `center_z`, wound outwards."""
    ang = np.linspace(0, 2 * np.pi, 9)[:-1]
    ring = np.stack([np.sin(0.5) * np.cos(ang), np.sin(0.5) * np.sin(ang), np.full(8, np.cos(0.5))], 1)
    faces = np.array([[i, (i + 1) % 8, 8] for i in range(8)])
    return ring, np.array([[0.03, -0.02, center_z]]), faces


def _loc(fixed, new, faces, rv, rt):
    return patch_locator(np.concatenate([fixed, new]), faces, rv, rt)


def _exact_mean(V, faces, rv, rt, n=2000):
    rng = np.random.default_rng(0)
    t = faces[rng.integers(len(faces), size=n)]
    u = rng.dirichlet(np.ones(3), size=n)
    p = (u[:, :, None] * V[t]).sum(1)
    return closest_on_triangles(p, rv, rt)[0].mean()


def test_triangle_locator_is_exact_near_the_surface():
    rv, rt = _sphere()
    rng = np.random.default_rng(1)
    p = rng.normal(size=(3000, 3))
    p = p / np.linalg.norm(p, axis=1, keepdims=True) * rng.uniform(0.97, 1.03, (3000, 1))
    d, q = TriangleLocator(rv, rt, spacing=0.02).closest(p)
    d0, q0 = closest_on_triangles(p, rv, rt)
    np.testing.assert_allclose(d, d0, atol=1e-12)
    np.testing.assert_allclose(q, q0, atol=1e-12)


def test_distance_near_a_box_is_exact_inside_and_outside_it():
    rv, rt = _sphere()
    rng = np.random.default_rng(2)
    loc = reference_locator(rv, rt, np.array([0.2, -0.3, 0.5]), np.array([0.7, 0.3, 1.0]), spacing=0.05)
    assert 0 < len(loc.tv) < len(rt)
    p = rng.uniform(-1.2, 1.2, (3000, 3))
    np.testing.assert_allclose(distance_near(p, loc, rv, rt), distance_to_triangles(p, rv, rt), atol=1e-12)


def test_fit_brings_a_chord_patch_onto_a_curved_reference():
    rv, rt = _sphere()
    ring, new, faces = _cap(np.cos(0.5))          # the new vertex on the ring's chord plane
    nv, before, after = fit_patch(ring, new, faces, _loc(ring, new, faces, rv, rt))
    assert after < before / 3
    V0, V1 = np.concatenate([ring, new]), np.concatenate([ring, nv])
    assert _exact_mean(V1, faces, rv, rt) < _exact_mean(V0, faces, rv, rt) / 3
    n = lambda V: np.cross(V[faces[:, 1]] - V[faces[:, 0]], V[faces[:, 2]] - V[faces[:, 0]])
    assert (np.einsum("ij,ij->i", n(V1), n(V0)) > 0).all()     # nothing turned over


def test_fit_leaves_a_patch_on_a_flat_reference_where_it_is():
    rv = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], float)
    rt = np.array([[0, 1, 2], [0, 2, 3]])
    ring = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    new = np.array([[0.2, 0.1, 0.0]])
    faces = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    nv, before, after = fit_patch(ring, new, faces, _loc(ring, new, faces, rv, rt))
    assert before < 1e-12 and after < 1e-12
    np.testing.assert_allclose(nv, new, atol=1e-9)


def test_fit_is_pulled_only_by_reference_faces_wound_its_way():
    """A two-sided plate: the top layer faces +z, the bottom layer (0.01 below) faces -z.  The
    patch faces +z with its new vertex nearer the bottom layer; it must go up to the top."""
    sq = np.array([[-2, -2], [2, -2], [2, 2], [-2, 2]], float)
    top = np.c_[sq, np.zeros(4)]
    bottom = np.c_[sq, np.full(4, -0.01)]
    rv = np.concatenate([top, bottom])
    rt = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]])
    ring = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    faces = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    new = np.array([[0.0, 0.0, -0.008]])
    nv, before, after = fit_patch(ring, new, faces, _loc(ring, new, faces, rv, rt))
    assert after < before
    assert nv[0, 2] > -0.001


def test_a_fit_never_makes_a_patch_farther_or_turns_a_triangle_over():
    rv, rt = _sphere()
    rng = np.random.default_rng(3)
    for trial in range(10):
        ring, new, faces = _cap(np.cos(0.5))
        new = new + rng.normal(0, 0.05, new.shape)
        nv, before, after = fit_patch(ring, new, faces, _loc(ring, new, faces, rv, rt),
                                      iterations=int(rng.integers(1, 6)))
        assert after <= before
        if after == before:
            np.testing.assert_array_equal(nv, new)
        V0, V1 = np.concatenate([ring, new]), np.concatenate([ring, nv])
        n = lambda V: np.cross(V[faces[:, 1]] - V[faces[:, 0]], V[faces[:, 2]] - V[faces[:, 0]])
        assert (np.einsum("ij,ij->i", n(V1), n(V0)) > 0).all()


def test_project_onto_with_a_normal_per_point_looks_for_the_reference_facing_its_way():
    """A thin slab's two sides (top facing +z at z = 0.004, bottom facing -z at z = 0): a
    point just above the bottom moves to the top when its normal is +z, to the bottom when
    it is -z, whichever is nearer."""
    from repair.fit import project_onto

    sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1.0]])
    V = np.concatenate([np.c_[sq, np.full(4, 0.004)], np.c_[sq, np.zeros(4)]])
    ref_n = ReferenceQueries(PolyMesh(V, np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]])))
    pts = np.array([[0.1, 0.2, 0.001], [0.3, -0.2, 0.001]])
    out = project_onto(ref_n, pts, np.array([[0, 0, 1.0], [0, 0, -1.0]]), 0.1)
    assert np.allclose(out, [[0.1, 0.2, 0.004], [0.3, -0.2, 0.0]])
    assert np.allclose(project_onto(ref_n, pts, np.array([0, 0, 1.0]), 0.1)[:, 2], 0.004)


def test_fit_strip_brings_a_chord_across_a_curved_reference_onto_it():
    """Two triangles across a patch of a sphere (their diagonal sagging 0.02 below it): after
    the fit every edge between new vertices has its midpoint within FIT_TOLERANCE of the
    sphere, the outline is never split, and the triangles still make one manifold sheet with
    that outline."""
    from conftest import cube_sphere
    from repair.fit import FIT_TOLERANCE, fit_strip

    ref = ReferenceQueries(cube_sphere(16))
    corners = np.array([[0.15, 0.15], [-0.15, 0.15], [-0.15, -0.15], [0.15, -0.15]])
    V = np.c_[corners, np.sqrt(1 - (corners ** 2).sum(1))]
    V = V / np.linalg.norm(V, axis=1, keepdims=True) * 0.999      # on the polygonal sphere's side
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    assert not ref.within(V[[0, 2]].mean(0)[None], 0.01)[0]           # the diagonal sags
    V2, t2 = fit_strip(V, tris, ref)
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
