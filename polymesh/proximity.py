"""Exact point-to-surface distances (closest points on triangles), vectorized."""
from __future__ import annotations

import numpy as np


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest point of each triangle (a, b, c) to p, all arrays (n, 3) (Ericson, 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        res = a + ab * v[:, None] + ac * w[:, None]          # interior
        # edges
        t_ab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        t_ac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        t_bc = np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
    e_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    res = np.where(e_bc[:, None], b + (c - b) * t_bc[:, None], res)
    e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    res = np.where(e_ac[:, None], a + ac * t_ac[:, None], res)
    e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    res = np.where(e_ab[:, None], a + ab * t_ab[:, None], res)
    # vertices
    res = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, res)
    res = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, res)
    res = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, res)
    return res


def _closest_in_chunks(points: np.ndarray, tv: np.ndarray, chunk: int):
    """For chunks of points: (slice, closest points (n, T, 3) on each of the T triangles tv)."""
    step = max(1, chunk // len(tv))
    for s in range(0, len(points), step):
        p = points[s:s + step]
        n, t = len(p), len(tv)
        rep = np.repeat(p, t, axis=0)
        a, b, c = (np.tile(tv[:, i], (n, 1)) for i in range(3))
        yield slice(s, s + n), closest_points_on_triangles(rep, a, b, c).reshape(n, t, 3)


def closest_on_triangles(points: np.ndarray, vertices: np.ndarray, tris: np.ndarray,
                         max_dist: float = np.inf, chunk: int = 2_000_000,
                         facing: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(distance (n,), closest point (n, 3)) from each point to the nearest of the triangles
    (exact).  Triangles whose bounding box is farther than `max_dist` from every point's
    bounding box are skipped, so beyond `max_dist` a point may get inf and NaN (use it when only
    "within d" matters).  With `facing` = (point normals (n, 3), triangle normals (T, 3)), a
    point only looks at the triangles facing its way (positive dot product)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    dist = np.full(len(points), np.inf)
    near = np.full((len(points), 3), np.nan)
    if len(points) == 0 or len(tris) == 0:
        return dist, near
    tv = vertices[tris]                                   # (T, 3, 3)
    if np.isfinite(max_dist):
        lo, hi = points.min(0) - max_dist, points.max(0) + max_dist
        keep = (tv.min(1) <= hi).all(1) & (tv.max(1) >= lo).all(1)
        tv = tv[keep]
        if facing is not None:
            facing = (facing[0], facing[1][keep])
        if len(tv) == 0:
            return dist, near
    for sl, cp in _closest_in_chunks(points, tv, chunk):
        d = np.linalg.norm(cp - points[sl, None], axis=2)
        if facing is not None:
            d = np.where(facing[0][sl] @ facing[1].T > 0, d, np.inf)
        j = d.argmin(1)
        dist[sl] = d[np.arange(len(j)), j]
        near[sl] = cp[np.arange(len(j)), j]
    return dist, near


def distance_to_triangles(points: np.ndarray, vertices: np.ndarray, tris: np.ndarray,
                          max_dist: float = np.inf, chunk: int = 2_000_000) -> np.ndarray:
    """Distance from each point to the nearest of the triangles (exact); see
    `closest_on_triangles` for `max_dist`."""
    return closest_on_triangles(points, vertices, tris, max_dist, chunk)[0]
