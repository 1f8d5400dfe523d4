"""Flip-back: the cheap repair for a region that is simply inverted against the reference.

The patch is the target itself with every face that is turned away from the reference
reversed (winding), nothing else changed; None when no face of the target is inverted.
`also`: more faces (mesh ids) to reverse, those the detector saw from behind where the facing
test cannot tell (`detection.regions.seen_inverted`), except any that the facing test says
would then be turned away."""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from polymesh import PolyMesh
from polymesh.graph import directed_edges, edge_groups
from polymesh.facing import inverted_faces

from .gate import Patch
from .reference import ReferenceQueries


def reversed_faces(faces: np.ndarray) -> np.ndarray:
    """Each face (rows padded with -1) with its corners in the opposite order."""
    k = (faces >= 0).sum(1, keepdims=True)
    j = np.arange(faces.shape[1])[None, :]
    return np.take_along_axis(faces, np.where(j < k, k - 1 - j, j), axis=1)


def wound_against(mesh: PolyMesh, target: np.ndarray) -> np.ndarray:
    """Per target face (sorted ids): does it lie in a patch of the target that its
    neighbours' windings disagree with more than agree?  The target's faces are joined
    across the edges where two of them agree; each such patch is counted against every face
    outside it across a shared two-face edge: run the same way (disagree) or opposite."""
    n = len(target)
    if n == 0:
        return np.zeros(0, bool)
    he, fo = directed_edges(mesh)
    _, inv, counts = edge_groups(mesh)
    order = np.argsort(inv, kind="stable")
    pairs = order[counts[inv[order]] == 2].reshape(-1, 2)          # the two half-edges of each edge
    fa, fb = fo[pairs[:, 0]], fo[pairs[:, 1]]
    same = (he[pairs[:, 0]] == he[pairs[:, 1]]).all(1)
    pos = np.full(mesh.n_faces, -1, np.int64)
    pos[target] = np.arange(len(target))
    ia, ib = pos[fa], pos[fb]
    inner = (ia >= 0) & (ib >= 0) & ~same
    adj = coo_matrix((np.ones(int(inner.sum())), (ia[inner], ib[inner])), shape=(n, n))
    _, lab = connected_components(adj, directed=False)
    la = np.where(ia >= 0, lab[np.maximum(ia, 0)], -1)
    lb = np.where(ib >= 0, lab[np.maximum(ib, 0)], -1)
    border = (la != lb) & ((la >= 0) | (lb >= 0))
    la, lb, same = la[border], lb[border], same[border]
    flipped = np.zeros(lab.max() + 2, bool)           # (index -1: the faces outside the target)
    # smallest patches first (damage is the exception), each reversed where that leaves fewer
    # of its edges disagreeing, given those already reversed
    for p in np.argsort(np.bincount(lab), kind="stable"):
        mine = (la == p) | (lb == p)
        now = same[mine] ^ flipped[la[mine]] ^ flipped[lb[mine]]
        if now.sum() > (~now).sum():
            flipped[p] = True
    return flipped[lab]


def flip_candidates(mesh: PolyMesh, target: np.ndarray, reference: ReferenceQueries, radius: float,
                    also=None) -> list[Patch]:
    """The flip-back patches, best first: with the detector's faces `also` (when it adds
    any), then without them; the facing test runs once for both.  Last (ours), the target's
    faces wound against their neighbours (`wound_against`), less any the facing test says
    would then be turned away, where no earlier candidate reverses the same faces."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    faces = mesh.faces[target]
    bad = inverted_faces(PolyMesh(mesh.vertices, faces), reference, radius)
    masks = []
    if also is not None:
        extra = np.flatnonzero(np.isin(target, also) & ~bad)
        if len(extra):
            extra = extra[~inverted_faces(PolyMesh(mesh.vertices, reversed_faces(faces[extra])), reference, radius)]
        if len(extra):
            with_also = bad.copy()
            with_also[extra] = True
            masks.append(with_also)
    masks.append(bad)
    against = wound_against(mesh, target)
    if against.any():
        keep = np.flatnonzero(against)
        against[keep[inverted_faces(PolyMesh(mesh.vertices, reversed_faces(faces[keep])), reference, radius)]] = False
        if against.any() and not any((m == against).all() for m in masks):
            masks.append(against)
    out = []
    for m in masks:
        if m.any():
            f = faces.copy()
            f[m] = reversed_faces(faces[m])
            out.append(Patch(np.zeros((0, 3)), f, "flip", {"flipped": int(m.sum())}))
    return out


def flip_back(mesh: PolyMesh, target: np.ndarray, reference: ReferenceQueries, radius: float,
              also=None) -> Patch | None:
    """The first flip-back patch (`flip_candidates`), or None when no face is to reverse."""
    cands = flip_candidates(mesh, target, reference, radius, also)
    return cands[0] if cands else None
