"""The reference surface as the repairers and the gate query it (ours): rays and exact
distances, each structure built once per reference mesh."""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from polymesh.proximity import TriangleIndex, mesh_index
from polymesh.rays import RayScene


class ReferenceQueries(RayScene):
    """The reference surface (unit-sphere frame) as every repair stage queries it: an Embree
    BVH for rays (the facing test, projections along a normal, its open rim) and a
    `TriangleIndex` for exact distances and closest points, each built once per mesh."""

    @property
    def index(self) -> TriangleIndex:
        return mesh_index(self.mesh)

    def distance(self, points: np.ndarray, max_dist: float) -> np.ndarray:
        return self.index.distance(points, max_dist)

    def within(self, points: np.ndarray, eps: float) -> np.ndarray:
        """Whether each point lies within eps of the reference (exact)."""
        return self.index.within(points, eps)

    def parts_within(self, points: np.ndarray, eps: float) -> np.ndarray:
        """How many of the reference's parts have a triangle within eps of each point (exact).
        A part: triangles connected through shared corners, corners at the same position
        counted as one (a triangle soup is still one part where it is closed)."""
        def parts():
            _, pos = np.unique(self.mesh.vertices, axis=0, return_inverse=True)
            t = pos.reshape(-1)[self.tris]
            e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]]])
            m = int(pos.max()) + 1 if len(pos) else 0
            adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))
            return connected_components(adj, directed=False)[1][t[:, 0]]

        labels = self.mesh.cached("triangle_parts", parts)
        return self.index.labels_within(points, eps, labels)
