"""Hole loops (repair/holes.py): the open loops of a target, each with its fill."""
from __future__ import annotations

import numpy as np

from configs import GateConfig
from polymesh.graph import open_half_edges
from repair.holes import circular_runs, target_loops
from repair.reference import ReferenceQueries

from conftest import cube_sphere, remove_faces


def test_target_loops_leave_an_opening_the_reference_has_and_fill_a_hole():
    """An opening in both the mesh and its reference, and a hole in the mesh only: the opening
    is a loop with no triangles, the hole one with Liepa's n - 2 triangles using each of its
    rim edges once, wound against the mesh face across it."""
    opened = remove_faces(cube_sphere(6), [40, 41, 46])
    far = int(np.argmin(opened.face_normals() @ opened.face_normals()[40]))   # the far side
    damaged = remove_faces(opened, [far])
    loops = target_loops(damaged, np.arange(damaged.n_faces), ReferenceQueries(opened), GateConfig())
    assert sorted(h.opening for h in loops) == [False, True]
    hole = next(h for h in loops if not h.opening)
    opening = next(h for h in loops if h.opening)
    assert len(opening.loop) == 8 and len(hole.loop) == 4 and len(hole.rim_points) == 0
    assert hole.triangles.shape == (2, 3)
    rim = {(a, b) for a, b in zip(hole.loop, hole.loop[1:] + hole.loop[:1])}
    used = {(int(t[i]), int(t[(i + 1) % 3])) for t in hole.triangles for i in range(3)}
    assert rim <= used                                     # each rim edge, in fill orientation
    he = {tuple(e) for e in open_half_edges(damaged)[0].tolist()}
    assert all((b, a) in he for a, b in rim)               # opposite to the mesh face across it


def test_circular_runs_wrap_round_the_end():
    runs = circular_runs(np.array([True, False, False, True, True, False, True]))
    assert [r.tolist() for r in runs] == [[3, 4], [6, 0]]
