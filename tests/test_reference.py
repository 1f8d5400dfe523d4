"""The reference surface's queries (repair/reference.py) and the facing test against it."""
from __future__ import annotations

import numpy as np
import pytest

from configs import GateConfig
from repair.reference import ReferenceQueries

from conftest import flip_faces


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
    two_sided = ReferenceQueries(PolyMesh(np.concatenate([sheet.vertices, sheet.vertices + lift]),
                                          np.concatenate([sheet.faces, back])))
    flipped = flip_faces(sheet, np.arange(sheet.n_faces))
    for mesh in (sheet, flipped):
        assert not inverted_faces(mesh, two_sided, GateConfig().facing_radius).any()
    # against the one-sided sheet, the flipped copy is inside out everywhere
    assert inverted_faces(flipped, ReferenceQueries(sheet), GateConfig().facing_radius).all()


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
    assert ReferenceQueries(soup).parts_within(p, 0.02).tolist() == [1, 0, 0, 0]
    assert ReferenceQueries(two).parts_within(p, 0.02).tolist() == [1, 0, 1, 0]
    assert ReferenceQueries(two).parts_within(p, 0.3).tolist() == [1, 2, 1, 0]
    assert ReferenceQueries(two).parts_within(p, 0.6).tolist() == [2, 2, 2, 0]


@pytest.mark.parametrize("tilt, judged", [(30.0, True), (70.0, False)])
def test_a_reference_surface_across_a_face_is_no_verdict_on_its_winding(tilt, judged):
    """A face turned away from a reference plane through it: inside out when the plane is
    within 60 degrees of parallel to it; with the plane tilted further (a rounded crease
    beside a face narrower than the reference's resolution), no verdict with min_dot 0.5,
    though any hit at the face's depth was one with min_dot 0."""
    from polymesh import PolyMesh
    from polymesh.facing import inverted_faces

    s = 1e-3                       # small enough that every sample sees the tilted plane at its depth
    face = PolyMesh(np.array([[-s, -s, 0.0], [-s, s, 0.0], [s, 0.0, 0.0]]), np.array([[0, 1, 2]]))  # normal -z
    assert np.cross(*(face.vertices[1:] - face.vertices[0]))[2] < 0
    t = np.radians(tilt)
    u, v = np.array([1.0, 0.0, 0.0]), np.array([0.0, np.cos(t), np.sin(t)])   # the plane's normal: (0, -sin, cos)
    corners = np.array([-u - v, u - v, u + v, -u + v])
    plane = ReferenceQueries(PolyMesh(corners, np.array([[0, 1, 2], [0, 2, 3]])))
    r = GateConfig().facing_radius
    assert inverted_faces(face, plane, r, min_dot=0.5)[0] == judged
    assert inverted_faces(face, plane, r, min_dot=0.0)[0]
