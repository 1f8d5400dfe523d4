"""Area-weighted surface sampling."""
from __future__ import annotations

import numpy as np

from .mesh import PolyMesh
from .triangulate import triangle_areas, triangulate


def sample_surface(mesh: PolyMesh, n: int, rng: np.random.Generator | int | None = None,
                   faces=None) -> tuple[np.ndarray, np.ndarray]:
    """`n` points uniformly distributed by area over the mesh (or over `faces` only).

    Returns (points (n, 3), face id of each point)."""
    rng = np.random.default_rng(rng)
    tris, face_of = triangulate(mesh)
    if faces is not None:
        keep = np.isin(face_of, np.asarray(faces))
        tris, face_of = tris[keep], face_of[keep]
    area = triangle_areas(mesh.vertices, tris)
    total = area.sum()
    if len(tris) == 0 or total <= 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    pick = rng.choice(len(tris), size=n, p=area / total)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    a, b, c = (mesh.vertices[tris[pick, i]] for i in range(3))
    pts = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    return pts, face_of[pick]


def barycentric_lattice(m: int) -> np.ndarray:
    """Barycentric weights (P, 3) of the points i/m, j/m (i + j <= m) of a triangle:
    (m + 1)(m + 2) / 2 of them, corners and edges included."""
    i, j = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
    keep = i + j <= m
    a, b = i[keep] / m, j[keep] / m
    return np.stack([1 - a - b, a, b], 1)


def sample_segments(a: np.ndarray, b: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points along each segment a[i]-b[i], both ends included, at most `spacing` apart, and
    the segment of each point."""
    n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / spacing)).astype(int)
    seg = np.repeat(np.arange(len(a)), n + 1)
    t = (np.arange(len(seg)) - np.repeat(np.cumsum(n + 1) - (n + 1), n + 1)) / n[seg]  # 0, 1/n, ..., 1
    return a[seg] + (b[seg] - a[seg]) * t[:, None], seg
