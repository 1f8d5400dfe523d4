"""Vertex clustering (Rossignac and Borrel's grid clustering, with Lindstrom's quadric
placement): a coarse copy of a dense triangle mesh for drawing, its triangles no smaller than
a grid cell, in time linear in the mesh and with no loop over vertices.

The vertices in one cell of a regular grid and with the same dominant normal direction (one
of six: the axis and sign of the largest component of the area-weighted vertex normal) become
one vertex, placed where the squared distances to the planes of their triangles (weighted by
area) are least, drawn toward their mean where those planes do not pin a point down (a flat
or a ridge).  The normal directions keep the two sides of a thin shell apart: without them
the sides of a sheet a marching-cubes reference wraps in a shell a cell thick would merge and
fold.  A triangle whose corners fall into fewer than three clusters is dropped, and so is one
folded over by the moves (wound against the triangles it stands for); triangles on the same
three clusters are kept once."""
from __future__ import annotations

import numpy as np


def cluster_vertices(vertices: np.ndarray, tris: np.ndarray, cell: float):
    """(vertices (k, 3), triangles (m, 3), of_input (T,)): the clustered copy of the triangle
    mesh (`vertices`, `tris` (T, 3)) on a grid of side `cell`, and for each input triangle the
    copy's triangle it became, or one beside it (on its first corner's cluster) where it
    collapsed; -1 where no triangle of the copy touches that cluster."""
    V = np.asarray(vertices, dtype=np.float64)
    T = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    if len(T) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64)
    p0, p1, p2 = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    fn = np.cross(p1 - p0, p2 - p0)                  # twice the area along the normal
    corners = T.reshape(-1)
    vn = np.stack([np.bincount(corners, np.repeat(fn[:, k], 3), minlength=len(V)) for k in range(3)], axis=1)
    axis = np.argmax(np.abs(vn), axis=1)
    side = np.take_along_axis(vn, axis[:, None], axis=1)[:, 0] > 0
    g = np.floor((V - V.min(axis=0)) / cell).astype(np.int64)
    span = g.max(axis=0) + 1
    key = ((g[:, 0] * span[1] + g[:, 1]) * span[2] + g[:, 2]) * 6 + axis * 2 + side
    _, cl = np.unique(key, return_inverse=True)
    cl = cl.reshape(-1)
    n = int(cl.max()) + 1

    # quadrics: sum over the triangles at each cluster of area * (n n^T, d n), d = -n . p0
    area2 = np.linalg.norm(fn, axis=1)
    unit = fn / np.where(area2 > 0, area2, 1.0)[:, None]
    d = -np.einsum("ij,ij->i", unit, p0)
    w = 0.5 * area2
    tri_cl = cl[T]                                   # (T, 3)
    at = tri_cl.reshape(-1)
    Q = np.empty((n, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            Q[:, i, j] = Q[:, j, i] = np.bincount(at, np.repeat(w * unit[:, i] * unit[:, j], 3), minlength=n)
    b = np.stack([np.bincount(at, np.repeat(w * d * unit[:, k], 3), minlength=n) for k in range(3)], axis=1)
    count = np.bincount(cl, minlength=n).astype(np.float64)
    mean = np.stack([np.bincount(cl, V[:, k], minlength=n) for k in range(3)], axis=1) / np.maximum(count, 1)[:, None]
    # (Q + lam I) x = -b + lam mean: the quadric's minimum where it has one, the mean's
    # projection onto the plane of a flat cluster, the mean itself where no triangle weighs
    lam = (1e-3 * np.trace(Q, axis1=1, axis2=2) / 3 + 1e-12)[:, None]
    x = np.linalg.solve(Q + lam[:, :, None] * np.eye(3), (-b + lam * mean)[:, :, None])[:, :, 0]
    far = ~np.isfinite(x).all(axis=1) | (np.linalg.norm(x - mean, axis=1) > cell)
    x[far] = mean[far]

    keep = (tri_cl[:, 0] != tri_cl[:, 1]) & (tri_cl[:, 1] != tri_cl[:, 2]) & (tri_cl[:, 0] != tri_cl[:, 2])
    kept = np.flatnonzero(keep)
    s = np.sort(tri_cl[kept], axis=1)
    tkey = (s[:, 0] * n + s[:, 1]) * n + s[:, 2]
    _, first, inv = np.unique(tkey, return_index=True, return_inverse=True)
    order = np.argsort(first)                        # the copy's triangles in input order
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    out_tris = tri_cl[kept[first[order]]]
    of_input = np.full(len(T), -1, dtype=np.int64)
    of_input[kept] = rank[inv.reshape(-1)]
    # a triangle across clusters whose vertices moved past one another folds over: wound
    # against the input triangles it stands for, it is dropped (a gap of a cell at most)
    stands = np.stack([np.bincount(of_input[kept], fn[kept, k], minlength=len(out_tris)) for k in range(3)], axis=1)
    q = x[out_tris]
    folded = np.einsum("ij,ij->i", np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]), stands) <= 0
    if folded.any():
        remap = np.cumsum(~folded) - 1
        remap[folded] = -1
        out_tris = out_tris[~folded]
        hit = of_input >= 0
        of_input[hit] = remap[of_input[hit]]
        keep[np.flatnonzero(hit)[of_input[hit] < 0]] = False
    beside = np.full(n, -1, dtype=np.int64)
    for k in (2, 1, 0):                              # any triangle of the copy on each cluster
        beside[out_tris[:, k]] = np.arange(len(out_tris))
    lost = np.flatnonzero(~keep)
    of_input[lost] = beside[tri_cl[lost, 0]]
    # the copy's vertices: only the clusters its triangles use, in order
    used = np.zeros(n, dtype=bool)
    used[out_tris.reshape(-1)] = True
    new = np.cumsum(used) - 1
    return x[used], new[out_tris], of_input
