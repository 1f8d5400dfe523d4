"""Flip-back: the cheap repair for a region that is simply inverted against the reference.

The patch is the target itself with every face that is turned away from the reference
reversed (winding), nothing else changed; None when no face of the target is inverted.
`also`: more faces (mesh ids) to reverse, those the detector saw from behind where the facing
test cannot tell (`detection.regions.seen_inverted`)."""
from __future__ import annotations

import numpy as np

from polymesh import PolyMesh
from polymesh.facing import inverted_faces

from .gate import Patch, ReferenceNormals


def flip_back(mesh: PolyMesh, target: np.ndarray, ref: ReferenceNormals, radius: float,
              also=None) -> Patch | None:
    target = np.unique(np.asarray(target, dtype=np.int64))
    sub = PolyMesh(mesh.vertices, mesh.faces[target])
    bad = inverted_faces(sub, ref, radius)
    if also is not None:
        # the detector's faces, except those the facing test says would then be turned away
        extra = np.flatnonzero(np.isin(target, also) & ~bad)
        if len(extra):
            rev = sub.faces[extra].copy()
            for i in range(len(rev)):
                k = int((rev[i] >= 0).sum())
                rev[i, :k] = rev[i, :k][::-1]
            extra = extra[~inverted_faces(PolyMesh(mesh.vertices, rev), ref, radius)]
            bad[extra] = True
    if not bad.any():
        return None
    f = sub.faces.copy()
    for i in np.flatnonzero(bad):
        k = int((f[i] >= 0).sum())
        f[i, :k] = f[i, :k][::-1]
    return Patch(np.zeros((0, 3)), f, "flip", {"flipped": int(bad.sum())})
