"""Coherent winding of a patch against the mesh it is welded into.

A polygon's winding is its orientation: two faces that share an edge are wound coherently when
they traverse it in opposite directions.  `orient_coherently` turns over the faces of a patch
(new faces that share vertices with a fixed mesh) so that the patch is wound coherently with
itself and with the fixed faces around it, without moving a vertex:

- every edge shared by exactly two patch faces ties their orientations (keep both or turn
  both over when they traverse it oppositely, turn one over when they traverse it the same
  way); a patch component is one choice, solved on the double cover of that graph (one node
  per face and orientation), so no loop over faces;
- each patch edge that is also an edge of a fixed face votes: traversed the way the fixed face
  traverses it says "turn over", the other way says "keep";
- each component takes the orientation with the larger vote; a tie (a component that touches
  no fixed face, or whose votes cancel) and a component that cannot be wound coherently (its
  ties contradict each other) stay as they were.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from .graph import half_edges


def reversed_faces(faces: np.ndarray, which: np.ndarray | None = None) -> np.ndarray:
    """The faces (the rows `which` picks, all by default) turned over: the same first corner,
    the others in reverse order (v0 v1 v2 v3 -> v0 v3 v2 v1), padding kept."""
    f = np.asarray(faces, dtype=np.int64)
    sizes = (f >= 0).sum(1)
    j = np.arange(f.shape[1])[None, :]
    idx = np.where(j < sizes[:, None], (-j) % np.maximum(sizes, 1)[:, None], j)
    rev = np.take_along_axis(f, idx, axis=1)
    if which is None:
        return rev
    out = f.copy()
    out[which] = rev[which]
    return out


def orient_coherently(faces: np.ndarray, fixed_faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the patch `faces` with some turned over, the mask of those turned over).  Vertex ids
    are shared between `faces` and `fixed_faces`; neither array's vertices move."""
    f = np.asarray(faces, dtype=np.int64)
    G = len(f)
    if G == 0:
        return f.copy(), np.zeros(0, bool)
    he, fo = half_edges(f)
    fixed = half_edges(fixed_faces)[0] if len(fixed_faces) else np.zeros((0, 2), np.int64)
    m = int(max(he.max(), fixed.max() if len(fixed) else 0)) + 1

    def key(e):
        return e[:, 0] * m + e[:, 1]

    fixed_keys = np.unique(key(fixed))
    same = np.isin(key(he), fixed_keys)
    against = np.isin(key(he[:, ::-1]), fixed_keys)
    vote = np.bincount(fo, weights=against.astype(float) - same, minlength=G)   # > 0: keep

    # patch edges with exactly two patch half-edges on two different faces
    und = key(np.sort(he, 1))
    order = np.argsort(und, kind="stable")
    u = und[order]
    first = np.r_[True, u[1:] != u[:-1]]
    starts = np.flatnonzero(first)
    sizes = np.diff(np.r_[starts, len(u)])
    a, b = order[starts[sizes == 2]], order[starts[sizes == 2] + 1]
    fa, fb = fo[a], fo[b]
    ok = fa != fb
    a, b, fa, fb = a[ok], b[ok], fa[ok], fb[ok]
    keep_both = he[a, 0] != he[b, 0]              # traversed oppositely: coherent as they are
    # double cover: node i is face i as generated, node G + i face i turned over; a tie joins
    # (i, j) and (G + i, G + j) when both keep or both turn, (i, G + j) and (G + i, j) otherwise
    rows = np.r_[fa, G + fa]
    cols = np.r_[np.where(keep_both, fb, G + fb), np.where(keep_both, G + fb, fb)]
    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(2 * G, 2 * G))
    _, lab = csgraph.connected_components(graph, directed=False)
    score = np.bincount(lab[:G], weights=vote, minlength=lab.max() + 1) \
        - np.bincount(lab[G:], weights=vote, minlength=lab.max() + 1)
    flip = (lab[:G] != lab[G:]) & (score[lab[G:]] > score[lab[:G]])
    return reversed_faces(f, flip), flip


def inside_out_parts(mesh) -> list[np.ndarray]:
    """The closed parts of `mesh` (connected by edges, no open edge) wound inside out: their
    signed volume is negative, so their faces' normals point inwards.  A defect of the mesh
    itself that no edge test shows (every edge is coherent); the faces of each such part."""
    from .graph import connected_components, open_half_edges
    from .triangulate import triangulate

    open_face = np.zeros(mesh.n_faces, bool)
    open_face[open_half_edges(mesh)[1]] = True
    tris, face_of = triangulate(mesh)
    v = mesh.vertices
    vol = np.einsum("ij,ij->i", v[tris[:, 0]], np.cross(v[tris[:, 1]], v[tris[:, 2]])) / 6.0
    per_face = np.bincount(face_of, vol, minlength=mesh.n_faces)
    return [c for c in connected_components(mesh) if not open_face[c].any() and per_face[c].sum() < 0]
