"""Sealing the cracks a generated patch leaves (ours; the pipeline's MeshFIM + Liepa hybrid).

A MeshFIM patch may use every boundary vertex and still not close the rim exactly: a rim edge
or a seam between two of its own faces stays open, and the gate rightly refuses the new open
edges.  `seal` closes each such crack, a loop of edges open in the merged mesh that the input
did not have open, with Liepa's minimum-area triangulation (repair/liepa.py, over the loops
of repair/holes.py) and no new
vertex, and returns the patch plus those triangles.  The gate still judges the result like any
other candidate; a crack that is not a simple loop is left, and the gate refuses it.
"""
from __future__ import annotations

import numpy as np

from polymesh import PolyMesh

from .gate import Patch, apply
from .holes import fill_new_openings


def seal(mesh: PolyMesh, target: np.ndarray, patch: Patch) -> Patch | None:
    """`patch` (for `target` of `mesh`) with its cracks triangulated; None when it leaves no
    crack (nothing to add) or none could be closed."""
    if len(patch.faces) == 0:
        return None
    tris, loops = fill_new_openings(mesh, apply(mesh, [(target, patch)]))
    if not tris:
        return None
    fill = np.concatenate(tris)
    k = max(patch.faces.shape[1], 3)
    faces = np.concatenate([np.pad(patch.faces, ((0, 0), (0, k - patch.faces.shape[1])), constant_values=-1),
                            np.pad(fill, ((0, 0), (0, k - 3)), constant_values=-1)])
    info = {**patch.info, "sealed_loops": len(loops), "seal_faces": int(len(fill))}
    return Patch(patch.vertices, faces, patch.repairer, info)
