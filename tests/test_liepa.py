"""Liepa's programme (repair/liepa.py): the loop's triangulation, with and without a reference."""
from __future__ import annotations

import numpy as np
import pytest

from configs import GateConfig
from polymesh import PolyMesh
from repair.liepa import triangulate_loop
from repair.reference import ReferenceQueries

RADIUS = GateConfig().facing_radius      # the gate's facing test, as the fills run it


def test_triangulate_loop_of_a_planar_polygon_covers_it():
    ang = np.linspace(0, 2 * np.pi, 9)[:-1]
    P = np.stack([np.cos(ang), np.sin(ang), np.zeros(8)], 1)
    tri = triangulate_loop(P, np.tile([0, 0, 1.0], (8, 1)))
    area = 0.5 * np.linalg.norm(np.cross(P[tri[:, 1]] - P[tri[:, 0]], P[tri[:, 2]] - P[tri[:, 0]]), axis=1).sum()
    assert len(tri) == 6 and np.isclose(area, 0.5 * 8 * np.sin(2 * np.pi / 8))
    n = np.cross(P[tri[:, 1]] - P[tri[:, 0]], P[tri[:, 2]] - P[tri[:, 0]])
    assert (n[:, 2] > 0).all()                                 # loop orientation kept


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
    ref_n = ReferenceQueries(PolyMesh(V, np.array([[0, 1, 2], [0, 2, 3], [0, 3, 5], [0, 5, 4]])))
    on, off = triangulate_loop(P, reference=ref_n, facing_radius=RADIUS), triangulate_loop(P)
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
    ref_n = ReferenceQueries(PolyMesh(V, np.array([[0, 1, 2], [0, 2, 3], [1, 5, 4], [1, 2, 5]])))
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False) + 0.3
    P = np.stack([0.7 * np.cos(a), 0.7 * np.sin(a), np.zeros(8)], 1)        # counter-clockwise: faces +z
    turned = lambda t: int(inverted_faces(PolyMesh(P, np.asarray(t)), ref_n, 0.01).sum())
    fewest = min(turned(t) for t in _triangulations(0, len(P) - 1))
    assert turned(triangulate_loop(P, reference=ref_n, facing_radius=RADIUS)) == fewest
    saved, liepa.TURN_LOOP = liepa.TURN_LOOP, 0
    try:
        assert turned(triangulate_loop(P, reference=ref_n, facing_radius=RADIUS)) > fewest
    finally:
        liepa.TURN_LOOP = saved


def test_a_fill_on_a_reference_avoids_a_taken_chord_even_where_it_lies_on_the_reference():
    """A quad folded along its diagonal 0-2 on the reference, but a mesh edge already joins
    0 and 2 (a face sticking into the hole): the fill takes the other diagonal, off the
    reference, rather than make that edge non-manifold."""
    P = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.8], [0, 1, 0.0]])
    ref = ReferenceQueries(PolyMesh(P, np.array([[0, 1, 2], [0, 2, 3]])))
    assert {tuple(sorted(e)) for tri in triangulate_loop(P, reference=ref, facing_radius=RADIUS).tolist()
            for e in zip(tri, tri[1:] + tri[:1])} >= {(0, 2)}                 # free, it folds there
    t = triangulate_loop(P, taken=np.array([[0, 2]]), reference=ref, facing_radius=RADIUS)
    chords = {tuple(sorted(e)) for tri in t.tolist() for e in zip(tri, tri[1:] + tri[:1])}
    assert len(t) == 2 and (0, 2) not in chords and (1, 3) in chords
