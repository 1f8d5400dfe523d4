"""The Modified Butterfly baseline (repair/butterfly.py)."""
from __future__ import annotations

import numpy as np

from polymesh.graph import grow
from polymesh.triangulate import triangulate
from repair.butterfly import _weights, butterfly_patch, subdivide

from conftest import cube_sphere, grid_plane


def test_weights_are_affine():
    for k in range(3, 12):
        assert np.isclose(0.75 + sum(_weights(k)), 1.0)


def test_interpolatory_planar_and_translation_invariant():
    m = grid_plane(6)
    tris, fo = triangulate(m)
    V, T, F = subdivide(m.vertices, tris, fo)
    assert np.array_equal(V[:m.n_vertices], m.vertices)               # old vertices stay
    assert np.allclose(V[:, 2], 0) and len(T) == 4 * len(tris)        # a plane stays a plane
    V2, T2, _ = subdivide(m.vertices + [1.0, -2.0, 3.0], tris, fo)
    assert np.array_equal(T, T2) and np.allclose(V2, V + [1.0, -2.0, 3.0])
    assert np.array_equal(np.bincount(F), 4 * np.bincount(fo))       # children keep their face id


def test_new_points_follow_a_smooth_surface_better_than_midpoints():
    m = cube_sphere(6)
    tris, fo = triangulate(m)
    V, T, _ = subdivide(m.vertices, tris, fo)
    new = V[m.n_vertices:]
    e = np.unique(np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), 1), axis=0)
    mid = m.vertices[e].mean(1)
    err_b = np.abs(np.linalg.norm(new, axis=1) - 1).mean()
    err_m = np.abs(np.linalg.norm(mid, axis=1) - 1).mean()
    assert err_b < 0.5 * err_m


def test_patch_is_the_targets_children():
    m = cube_sphere(5)
    t = grow(m, [12], 1)
    p = butterfly_patch(m, t)
    assert len(p.faces) == 4 * 2 * len(t)                              # quads -> 2 triangles -> 8
    used_old = np.unique(p.faces[p.faces < m.n_vertices])
    assert set(used_old.tolist()) == set(np.unique(m.faces[t]).tolist())
