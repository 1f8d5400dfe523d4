"""Normalization to the unit sphere, and back to the input's coordinates."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh import PolyMesh


@dataclass(frozen=True)
class Similarity:
    """x_unit = (x - center) * scale; the inverse maps unit-sphere results back."""

    center: np.ndarray
    scale: float

    @classmethod
    def unit_sphere(cls, points: np.ndarray) -> "Similarity":
        """Center on the bounding-box center, scale so the farthest point is at radius 1."""
        points = np.asarray(points, dtype=np.float64)
        center = (points.min(0) + points.max(0)) / 2
        radius = float(np.linalg.norm(points - center, axis=1).max())
        return cls(center, 1.0 / radius if radius > 0 else 1.0)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - self.center) * self.scale

    def invert(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) / self.scale + self.center

    def apply_mesh(self, mesh: PolyMesh) -> PolyMesh:
        return PolyMesh(self.apply(mesh.vertices), mesh.faces)


def used_vertices(mesh: PolyMesh) -> np.ndarray:
    # a mask, not np.unique: the same sorted vertices without sorting a dense mesh's corners
    used = np.zeros(len(mesh.vertices), dtype=bool)
    used[mesh.faces[mesh.faces >= 0]] = True
    return mesh.vertices[used]
