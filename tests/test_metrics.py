"""The paper's metrics (repair/metrics.py) on hand-built cases whose answers are known."""
from __future__ import annotations

import numpy as np
import pytest

from polymesh import PolyMesh
from polymesh.graph import bfs_rings, region_boundary_vertices
from repair.metrics import SampleScore, aggregate, score_sample

from conftest import grid_plane

N = dict(n_gt=20000, n_patch=4000)


@pytest.fixture(scope="module")
def case():
    """A flat 8 x 8 sheet (the ground truth) whose central 2 x 2 quads were lifted: the input."""
    gt = grid_plane(8)
    target = np.array([27, 28, 35, 36])                  # the 2 x 2 block in the middle
    interior = np.setdiff1d(np.unique(gt.faces[target]), region_boundary_vertices(gt, target))
    v = gt.vertices.copy()
    v[interior, 2] += 0.1                                 # one interior vertex, lifted
    mesh = PolyMesh(v, gt.faces)
    context = np.concatenate(bfs_rings(mesh, target, 3)[1:])
    return gt, mesh, target, context, interior


def test_the_flat_patch_matches_everything_and_improves_chamfer(case):
    gt, mesh, target, context, interior = case
    # the generated patch: the same faces with the lifted vertex replaced by a flat new one
    nv = gt.vertices[interior]
    f = gt.faces[target].copy()
    f[f == interior[0]] = mesh.n_vertices
    s = score_sample(gt, mesh, target, context, nv, f, **N)
    assert s.matched == s.boundary == 8 and s.r == 1.0
    assert s.cd_target > 0.01 and s.cd_generated < 0.2 * s.cd_target
    assert s.faces_generated == s.faces_target == 4
    assert s.overflow == 0.0 and s.overflow_noedit == 0.0       # the context isolates the patch
    row = aggregate([s])
    assert row["PMR"] == 100 and row["A-VMR"] == 100 and row["CD-PR"] == 100
    assert row["O-CDIR"] > 80 and row["#F-Inc"] == 0 and row["OvR"] == 0


def test_a_missed_boundary_vertex_and_doubled_faces(case):
    gt, mesh, target, context, interior = case
    bd = region_boundary_vertices(mesh, target)
    f = gt.faces[target].copy()
    moved = mesh.vertices[bd[0]] + np.array([0, 0, 1e-3])  # beyond tau: not matched
    f[f == bd[0]] = mesh.n_vertices
    s = score_sample(gt, mesh, target, context, moved[None], f, **N)
    assert s.matched == 7 and s.boundary == 8 and np.isclose(s.r, 7 / 8)
    # every quad split into two triangles: #F-Inc = +100%
    tri = np.concatenate([gt.faces[target][:, [0, 1, 2]], gt.faces[target][:, [0, 2, 3]]])
    t = score_sample(gt, mesh, target, context, np.zeros((0, 3)), tri, **N)
    row = aggregate([s, t])
    assert row["PMR"] == 50 and np.isclose(row["A-VMR"], 100 * (7 / 8 + 1) / 2)
    assert np.isclose(row["#F-Inc"], 100.0)                    # over the perfect-match subset only


def test_overflow_of_a_patch_that_covers_residual_faces(case):
    gt, mesh, target, context, _ = case
    residual = np.setdiff1d(np.arange(mesh.n_faces), np.concatenate([target, context]))
    f = np.concatenate([mesh.faces[target], mesh.faces[residual[:4]]])   # 4 of 8 quads on K
    s = score_sample(gt, mesh, target, context, np.zeros((0, 3)), f, **N)
    # half the patch area (4 flat quads of 8; the lifted target ones are slightly larger)
    # lies exactly on K
    assert 0.40 < s.overflow < 0.52
    row = aggregate([s])
    assert row["OvR"] == 100 and np.isclose(row["A-Overflow"], 100 * s.overflow)
    assert row["OvR no-edit"] == 0


def test_aggregate_follows_the_definitions():
    mk = lambda m, b, ct, cg, ft, fg, o, o0: SampleScore(m, b, ct, cg, ft, fg, o, o0)
    scores = [mk(4, 4, 0.02, 0.01, 10, 12, 0.0, 0.0),     # perfect, CD halved, +20% faces
              mk(4, 4, 0.02, 0.03, 10, 10, 0.05, 0.02),   # perfect, CD worse, overflowing
              mk(3, 4, 0.02, 0.01, 10, 30, 0.02, 0.0)]    # imperfect: not in O-CDIR / #F-Inc
    row = aggregate(scores)
    assert np.isclose(row["PMR"], 100 * 2 / 3)
    assert np.isclose(row["A-VMR"], 100 * (1 + 1 + 0.75) / 3)
    assert np.isclose(row["O-CDIR"], 100 * (0.5 + -0.5) / 2)
    assert np.isclose(row["CD-PR"], 100 * 2 / 3)
    assert np.isclose(row["#F-Inc"], 100 * (0.2 + 0.0) / 2)
    assert np.isclose(row["OvR"], 100 * 2 / 3) and np.isclose(row["A-Overflow"], 100 * (0.05 + 0.02) / 2)
    assert np.isclose(row["OvR no-edit"], 100 / 3) and np.isclose(row["A-Overflow no-edit"], 2.0)
