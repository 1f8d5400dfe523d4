"""The brush editor's selection rules (the paper's brush appendix), on the face graph.

- 2D brush: the faces within `rings` BFS rings of the face under the cursor;
- 3D brush: the faces whose centroids lie in a world-space sphere;
- optional back-face test: keep faces that face the camera;
- a committed stroke is reduced to its largest connected component; a stroke that neither
  touches nor overlaps the current selection is an orphan and is not added; erasing keeps the
  largest connected part, so the target is always one connected patch;
- the context preview: the rings BFS-expanded from the target, `width` wide.
"""
from __future__ import annotations

import numpy as np

from polymesh import PolyMesh
from polymesh.graph import bfs_rings, connected_components, grow, neighbors


def brush_2d(mesh: PolyMesh, faces, rings: int) -> np.ndarray:
    """The faces within `rings` BFS rings of the hit face (or of each of the hit faces)."""
    return grow(mesh, np.atleast_1d(np.asarray(faces, dtype=np.int64)), int(rings))


def brush_3d(mesh: PolyMesh, center, radius: float) -> np.ndarray:
    c = mesh.cached("centroids", mesh.face_centroids)
    return np.flatnonzero(np.linalg.norm(c - np.asarray(center, dtype=np.float64), axis=1) <= radius)


def facing_camera(mesh: PolyMesh, faces: np.ndarray, eye) -> np.ndarray:
    """The faces of `faces` whose front side faces a camera at `eye`."""
    faces = np.asarray(faces, dtype=np.int64)
    n = mesh.cached("normals", mesh.face_normals)[faces]
    c = mesh.cached("centroids", mesh.face_centroids)[faces]
    return faces[np.einsum("ij,ij->i", n, np.asarray(eye, dtype=np.float64) - c) > 0]


def largest_component(mesh: PolyMesh, faces: np.ndarray) -> np.ndarray:
    comps = connected_components(mesh, np.unique(np.asarray(faces, dtype=np.int64)))
    return np.sort(comps[0]) if comps else np.zeros(0, np.int64)


def commit_stroke(mesh: PolyMesh, selection: np.ndarray, stroke: np.ndarray, erase: bool = False):
    """(new selection, status): status is 'added', 'orphan', 'erased' or 'empty'."""
    selection = np.unique(np.asarray(selection, dtype=np.int64))
    stroke = np.unique(np.asarray(stroke, dtype=np.int64))
    if len(stroke) == 0:
        return selection, "empty"
    if erase:
        left = np.setdiff1d(selection, stroke)
        return largest_component(mesh, left), "erased"
    part = largest_component(mesh, stroke)
    if len(selection) == 0:
        return part, "added"
    touches = np.intersect1d(part, selection).size > 0 or np.intersect1d(neighbors(mesh, selection), part).size > 0
    if not touches:
        return selection, "orphan"
    return np.union1d(selection, part), "added"


def context_ring(mesh: PolyMesh, target: np.ndarray, width: int) -> np.ndarray:
    rings = bfs_rings(mesh, np.asarray(target, dtype=np.int64), int(width))[1:]
    return np.sort(np.concatenate(rings)) if rings else np.zeros(0, np.int64)
