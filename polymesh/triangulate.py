"""Triangulation for rendering, ray casting and sampling, with a map back to polygon faces."""
from __future__ import annotations

import numpy as np

from .mesh import PolyMesh


def triangulate(mesh: PolyMesh) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate every polygon, keeping winding.

    Returns (triangles (T, 3) vertex ids, face_of (T,) polygon face of each triangle); the
    triangles of face i are contiguous and in face order.
    """

    def build():
        f = mesh.faces
        sizes = mesh.face_sizes
        k = f.shape[1]
        tris, owners = [], []
        for j in range(1, k - 1):  # fan (0, j, j+1) exists where the face has > j+1 corners
            has = sizes > j + 1
            ids = np.flatnonzero(has)
            tris.append(np.stack([f[ids, 0], f[ids, j], f[ids, j + 1]], axis=1))
            owners.append(ids)
        tris = np.concatenate(tris)
        owners = np.concatenate(owners)
        order = np.argsort(owners, kind="stable")
        return tris[order], owners[order]

    return mesh.cached("triangulate", build)


def triangle_areas(vertices: np.ndarray, tris: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[tris[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def triangle_normals(mesh: PolyMesh) -> np.ndarray:
    """Unit normals (T, 3) of the triangles of `triangulate(mesh)`, from their winding; zero
    for degenerate triangles.  Cached on the mesh."""

    def build():
        tris, _ = triangulate(mesh)
        v = mesh.vertices
        n = np.cross(v[tris[:, 1]] - v[tris[:, 0]], v[tris[:, 2]] - v[tris[:, 0]])
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(ln > 0, ln, 1.0)

    return mesh.cached("triangle_normals", build)


def face_areas(mesh: PolyMesh) -> np.ndarray:
    tris, face_of = triangulate(mesh)
    return np.bincount(face_of, weights=triangle_areas(mesh.vertices, tris), minlength=mesh.n_faces)


def face_widths(mesh: PolyMesh) -> np.ndarray:
    """Each face's narrowest extent: the least height, over its triangles, of a triangle over
    its longest edge.  Small for a sliver, whose normal a tiny vertex offset can turn over."""
    tris, face_of = triangulate(mesh)
    v = mesh.vertices[tris]
    longest = np.linalg.norm(v - np.roll(v, -1, axis=1), axis=2).max(axis=1)
    height = 2 * triangle_areas(mesh.vertices, tris) / np.maximum(longest, 1e-300)
    out = np.full(mesh.n_faces, np.inf)
    np.minimum.at(out, face_of, height)
    return out
