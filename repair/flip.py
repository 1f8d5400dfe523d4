"""Flip-back: the cheap repair for a region that is simply inverted against the reference.

The patch is the target itself with every face that is turned away from the reference
reversed (winding), nothing else changed; None when no face of the target is inverted.
`also`: more faces (mesh ids) to reverse, those the detector saw from behind where the facing
test cannot tell (`detection.regions.seen_inverted`), except any that the facing test says
would then be turned away."""
from __future__ import annotations

import numpy as np

from polymesh import PolyMesh
from polymesh.facing import inverted_faces

from .gate import Patch, ReferenceNormals


def reversed_faces(faces: np.ndarray) -> np.ndarray:
    """Each face (rows padded with -1) with its corners in the opposite order."""
    k = (faces >= 0).sum(1, keepdims=True)
    j = np.arange(faces.shape[1])[None, :]
    return np.take_along_axis(faces, np.where(j < k, k - 1 - j, j), axis=1)


def flip_candidates(mesh: PolyMesh, target: np.ndarray, ref: ReferenceNormals, radius: float,
                    also=None) -> list[Patch]:
    """The flip-back patches, best first: with the detector's faces `also` (when it adds
    any), then without them; the facing test runs once for both."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    faces = mesh.faces[target]
    bad = inverted_faces(PolyMesh(mesh.vertices, faces), ref, radius)
    masks = []
    if also is not None:
        extra = np.flatnonzero(np.isin(target, also) & ~bad)
        if len(extra):
            extra = extra[~inverted_faces(PolyMesh(mesh.vertices, reversed_faces(faces[extra])), ref, radius)]
        if len(extra):
            with_also = bad.copy()
            with_also[extra] = True
            masks.append(with_also)
    masks.append(bad)
    out = []
    for m in masks:
        if m.any():
            f = faces.copy()
            f[m] = reversed_faces(faces[m])
            out.append(Patch(np.zeros((0, 3)), f, "flip", {"flipped": int(m.sum())}))
    return out


def flip_back(mesh: PolyMesh, target: np.ndarray, ref: ReferenceNormals, radius: float,
              also=None) -> Patch | None:
    """The first flip-back patch (`flip_candidates`), or None when no face is to reverse."""
    cands = flip_candidates(mesh, target, ref, radius, also)
    return cands[0] if cands else None
