"""Sealing a generated patch's cracks (repair/seal.py)."""
from __future__ import annotations

import numpy as np

from configs import GateConfig
from polymesh.graph import bfs_rings, boundary_edges, grow, nonmanifold_edges, region_boundary_vertices
from repair.gate import Patch, apply, check
from repair.reference import ReferenceQueries
from repair.seal import seal

from conftest import cube_sphere


def test_seal_closes_a_patchs_cracks_and_the_gate_then_accepts_it():
    mesh = cube_sphere(6)
    t = grow(mesh, [20], 2)
    c = np.concatenate(bfs_rings(mesh, t, 1)[1:])
    bd = set(region_boundary_vertices(mesh, t).tolist())
    on_rim = [i for i, f in enumerate(mesh.faces[t]) if set(f.tolist()) & bd]
    inner = [i for i, f in enumerate(mesh.faces[t]) if not set(f.tolist()) & bd]
    # two faces missing, apart from each other: one with rim edges, one inside
    far = [i for i in on_rim if not set(mesh.faces[t][i].tolist()) & set(mesh.faces[t][inner[0]].tolist())]
    drop = [far[0], inner[0]]
    cracked = Patch(np.zeros((0, 3)), np.delete(mesh.faces[t], drop, axis=0), "meshfim")
    normals = ReferenceQueries(mesh)
    res, _ = check(mesh, t, c, cracked, normals, GateConfig())
    assert not res.ok                                   # as generated, the gate refuses it
    sealed = seal(mesh, t, cracked)
    assert sealed.info["sealed_loops"] == 2 and sealed.info["seal_faces"] == 4
    merged = apply(mesh, [(t, sealed)])
    assert len(boundary_edges(merged)) == 0 and len(nonmanifold_edges(merged)) == 0
    keep = np.setdiff1d(np.arange(mesh.n_faces), t)
    assert np.array_equal(merged.faces[:len(keep)], mesh.faces[keep])
    res, _ = check(mesh, t, c, sealed, normals, GateConfig())
    assert res.ok, res.reason
    assert seal(mesh, t, Patch(np.zeros((0, 3)), mesh.faces[t])) is None   # no crack, nothing added
