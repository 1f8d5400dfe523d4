"""The drop (ours, a classical repairer after refill): a region that is a loose fragment
over surface the mesh already has is removed, with nothing put in its place.

A fill that closes a hole around an island of faces (a face left hanging in the hole, every
edge open) covers the island's place too, and the island is left floating on the fill: the
detector sees its open rims where the reference goes on.  Its patch is empty; the gate
accepts the removal only if no face outside the target loses an edge partner and the rest
of the mesh covers the target's surface (`gate.check`).
"""
from __future__ import annotations

import numpy as np

from polymesh import PolyMesh
from polymesh.graph import edge_island

from .gate import Patch


def drop_candidates(mesh: PolyMesh, target: np.ndarray) -> list[Patch]:
    """[the empty patch] when no edge of the target is shared with a face outside it (the
    target is loose fragments), else []."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    if not len(target) or not edge_island(mesh, target):
        return []
    return [Patch(np.zeros((0, 3)), np.zeros((0, max(mesh.faces.shape[1], 3)), np.int64), "drop",
                  {"removed_faces": int(len(target))})]

