"""Shared fixtures: small meshes whose answers are known."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from polymesh import PolyMesh

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"
SHARED_DATA = ROOT.parent / "shared" / "data"


def _indexer(verts: list):
    """vid(p): the index of point p in `verts` (appended the first time; 1e-9 rounding)."""
    index = {}

    def vid(p):
        key = tuple(np.round(p, 9))
        if key not in index:
            index[key] = len(verts)
            verts.append(p)
        return index[key]

    return vid


def merged_watertight(mesh: PolyMesh, target, context, patch, reference) -> PolyMesh:
    """The patch gated (it must pass) and merged: no open or non-manifold edge, and every face
    outside the target untouched and in its order."""
    from configs import GateConfig
    from polymesh.graph import boundary_edges, nonmanifold_edges
    from repair.gate import apply, check

    res, welded = check(mesh, target, context, patch, reference, GateConfig())
    assert res.ok, res.reason
    out = apply(mesh, [(target, welded)])
    assert len(boundary_edges(out)) == 0 and len(nonmanifold_edges(out)) == 0
    keep = np.setdiff1d(np.arange(mesh.n_faces), target)
    assert np.array_equal(out.faces[:len(keep)], mesh.faces[keep])
    return out


def cube_sphere(n: int = 6, radius: float = 1.0) -> PolyMesh:
    """A closed, outward-oriented all-quad sphere: a cube with n x n quads per side, projected."""
    verts, faces = [], []
    vid = _indexer(verts)
    t = np.linspace(-1, 1, n + 1)
    for axis in range(3):
        for sign in (-1, 1):
            u_ax, v_ax = [a for a in range(3) if a != axis]
            for i in range(n):
                for j in range(n):
                    quad = []
                    for di, dj in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        p = np.zeros(3)
                        p[axis] = sign
                        p[u_ax] = t[i + di]
                        p[v_ax] = t[j + dj]
                        quad.append(vid(p))
                    a, b, c = (np.array(verts[k]) for k in quad[:3])
                    if np.dot(np.cross(b - a, c - a), a) < 0:
                        quad = quad[::-1]
                    faces.append(quad)
    v = np.array(verts, dtype=np.float64)
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * radius
    return PolyMesh(v, np.array(faces))


def box_grid(size=(1.0, 1.0, 1.0), divisions=(1, 1, 1)) -> PolyMesh:
    """A closed, outward-oriented all-quad box centred on the origin, `size` its edge
    lengths and `divisions` the quads along each axis."""
    verts, faces = [], []
    vid = _indexer(verts)
    half = np.asarray(size, dtype=np.float64) / 2
    ticks = [np.linspace(-h, h, d + 1) for h, d in zip(half, divisions)]
    for axis in range(3):
        u_ax, v_ax = [a for a in range(3) if a != axis]
        for sign in (-1, 1):
            for i in range(divisions[u_ax]):
                for j in range(divisions[v_ax]):
                    quad = []
                    for di, dj in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        p = np.zeros(3)
                        p[axis] = sign * half[axis]
                        p[u_ax] = ticks[u_ax][i + di]
                        p[v_ax] = ticks[v_ax][j + dj]
                        quad.append(vid(p))
                    a, b, c = (np.array(verts[k]) for k in quad[:3])
                    if np.cross(b - a, c - a)[axis] * sign < 0:
                        quad = quad[::-1]
                    faces.append(quad)
    return PolyMesh(np.array(verts, dtype=np.float64), np.array(faces))


def grid_plane(n: int = 8) -> PolyMesh:
    """An open n x n quad sheet in the z = 0 plane, facing +z."""
    xs = np.linspace(-0.8, 0.8, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    f = np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], axis=1)
    return PolyMesh(v, f)


def narrow_column_plane(width: float) -> PolyMesh:
    """An open 8 x 8 quad sheet facing +z whose fourth column is only `width` wide."""
    xs = np.r_[np.linspace(-0.8, 0.0, 4), np.linspace(width, 0.8, 5)]
    ys = np.linspace(-0.8, 0.8, 9)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    idx = np.arange(v.shape[0]).reshape(len(xs), len(ys))
    f = np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], axis=1)
    return PolyMesh(v, f)


@pytest.fixture
def sphere():
    return cube_sphere(6)


@pytest.fixture
def plane():
    return grid_plane(8)


def remove_faces(mesh: PolyMesh, faces) -> PolyMesh:
    keep = np.ones(mesh.n_faces, dtype=bool)
    keep[np.asarray(faces)] = False
    return PolyMesh(mesh.vertices, mesh.faces[keep])


def flip_faces(mesh: PolyMesh, faces) -> PolyMesh:
    f = mesh.faces.copy()
    for i in np.atleast_1d(faces):
        k = int((f[i] >= 0).sum())
        f[i, :k] = f[i, :k][::-1]
    return PolyMesh(mesh.vertices, f)


def synthetic_corpus(tmp_path, n=6):
    """A folder of small, varied quad/triangle meshes (OBJ)."""
    from polymesh import save

    folder = tmp_path / "meshes"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        m = cube_sphere(4 + i % 3) if i % 2 == 0 else grid_plane(6 + i % 4)
        v = m.vertices * rng.uniform(0.5, 1.5, 3) + rng.normal(0, 0.01, m.vertices.shape)
        save(PolyMesh(v, m.faces), folder / f"m{i}.obj")
    return folder


@pytest.fixture(scope="session")
def small_ckpt(tmp_path_factory):
    """A small MeshFIM trained for a few steps on synthetic meshes (enough to run, not to be good)."""
    import json

    from repair.fim.train import train
    tmp = tmp_path_factory.mktemp("ck")
    spec = tmp / "small.json"
    spec.write_text(json.dumps({"base": "tiny", "model": {"d": 64, "d_tok": 32, "d_enc": 32, "n_head": 2,
                                                          "n_face_layers": 2, "n_token_layers": 1, "n_queries": 16},
                                "data": {"n_points": 128, "max_faces": 10},
                                "train": {"batch": 4, "workers": 0, "eval_every": 0, "ckpt_every": 0}}))
    train(str(spec), synthetic_corpus(tmp), steps=3, out=tmp / "small.pt", progress=False)
    return tmp / "small.pt"


@pytest.fixture(scope="module")
def ref():
    """The 6 x 6 cube sphere, as a mesh and as its own reference."""
    return cube_sphere(6)


@pytest.fixture(scope="module")
def normals(ref):
    """The cube sphere's reference surface."""
    from repair.reference import ReferenceQueries

    return ReferenceQueries(ref)


def region(mesh, seed=20, rings=2):
    """A target grown `rings` rings round face `seed`, and its 1-ring context."""
    from polymesh.graph import bfs_rings, grow

    t = grow(mesh, [seed], rings)
    c = np.concatenate(bfs_rings(mesh, t, 1)[1:])
    return t, c
