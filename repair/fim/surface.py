"""Holding new vertices to the reference surface (ours, on top of the paper's decoding).

MeshFIM names a new vertex by three quantized coordinates (y, x, z).  The model sees the
reference only through a coarse point cloud, so on its own it may put a vertex in a cell that
the reference surface never passes through.  `SurfaceCells` is the set of quantization cells
(token triples) that the reference surface crosses near the region (the cells of a lattice on
it a third of a cell apart: every one crossed, and all of them but slivers); the sampler masks every
coordinate of a new vertex to those cells, one coordinate at a time (the y values whose slab
holds a cell, then the x values of that row, then the z values of that column), so the model's
own distribution decides among on-surface cells only.  `onto_surface` then dequantizes each new
vertex to the closest reference point instead of its cell center, when that point is within one
cell (the part of the error the quantization made).  Pointer copies of context vertices are
untouched, so the weld to the boundary stays exact.
"""
from __future__ import annotations

import numpy as np

from polymesh import PolyMesh
from polymesh.proximity import closest_on_triangles
from polymesh.sampling import barycentric_lattice
from polymesh.triangulate import triangulate

from .tokenizer import Frame, _lex_key

MAX_LATTICE = 256      # lattice divisions per triangle edge at most (a huge triangle is sampled coarser)
SPACING = 3           # lattice points per cell edge: the cells a lattice point falls in (>= 99.5% of the area)


def _surface_point_groups(vertices: np.ndarray, tris: np.ndarray, spacing: float, chunk: int = 2_000_000):
    """Points on the triangles, no two lattice neighbours farther apart than `spacing`, in
    groups of at most about `chunk` points (so a dense reference never needs them all at once)."""
    if len(tris) == 0:
        return
    corners = vertices[tris]                                        # (T, 3, 3)
    edge = np.linalg.norm(corners - corners[:, [1, 2, 0]], axis=2).max(1)
    m = np.clip(np.ceil(edge / spacing).astype(np.int64), 1, MAX_LATTICE)
    for mi in np.unique(m):
        w = barycentric_lattice(int(mi))
        group = corners[m == mi]
        step = max(1, chunk // len(w))
        for s in range(0, len(group), step):
            yield np.matmul(w[None], group[s:s + step]).reshape(-1, 3)


class SurfaceCells:
    """Sorted lexicographic keys of token cells the reference surface crosses."""

    def __init__(self, keys: np.ndarray, levels: int, vertices: np.ndarray, tris: np.ndarray):
        k = np.sort(np.asarray(keys, dtype=np.int64).reshape(-1))   # (np.unique hashes: slower here)
        self.keys = k[np.r_[True, k[1:] != k[:-1]]] if len(k) else k
        self.L = levels
        self._first = np.zeros(levels, bool)
        self._first[self.keys // (levels * levels)] = True
        self.vertices, self.tris = vertices, tris        # the reference triangles near the region

    @classmethod
    def of(cls, reference: PolyMesh, frame: Frame, lo: np.ndarray, hi: np.ndarray,
           extra_tokens: np.ndarray | None = None, tris: np.ndarray | None = None) -> "SurfaceCells":
        """The cells of `reference` (same frame as the mesh) inside the box [lo, hi], plus the
        cells of `extra_tokens` (token triples that must stay nameable, e.g. context vertices
        of a model without the pointer); `tris`: the reference triangulated, if the caller
        has it."""
        if tris is None:
            tris, _ = triangulate(reference)
        V = reference.vertices
        c = V[tris] if len(tris) else np.zeros((0, 3, 3))
        near = tris[(c.max(1) >= lo).all(1) & (c.min(1) <= hi).all(1)]
        seen = np.zeros(frame.levels ** 3, bool)           # one flag per cell (16 MiB at 8 bits)
        for pts in _surface_point_groups(V, near, frame.step() / SPACING):
            pts = pts[((pts >= lo) & (pts <= hi)).all(1)]
            seen[_lex_key(frame.quantize(pts), frame.levels)] = True
        keys = [np.flatnonzero(seen)]
        if extra_tokens is not None and len(extra_tokens):
            keys.append(_lex_key(np.asarray(extra_tokens).reshape(-1, 3), frame.levels))
        return cls(np.concatenate(keys), frame.levels, V, near)

    def onto(self, points: np.ndarray, max_move: float) -> np.ndarray:
        """`onto_surface` on the reference triangles near the region."""
        return _onto(points, self.vertices, self.tris, max_move)

    def face_share(self, corners: np.ndarray, m: int = 4) -> float:
        """Share of the lattice points (m per edge) of triangles given in token coordinates
        (T, 3, 3) whose cell, or a cell next to it, the reference crosses."""
        pts = np.matmul(barycentric_lattice(m)[None], corners).reshape(-1, 3)
        cell = np.rint(pts).astype(np.int64)
        off = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
        nb = np.clip(cell[:, None] + off[None], 0, self.L - 1)
        key = _lex_key(nb, self.L)
        i = np.minimum(np.searchsorted(self.keys, key), max(len(self.keys) - 1, 0))
        hit = (self.keys[i] == key).any(1) if len(self.keys) else np.zeros(len(pts), bool)
        return float(hit.mean())

    def allowed(self, part) -> np.ndarray:
        """Boolean mask over the L values of the next coordinate, given the vertex's
        coordinates so far (`part`: 0, 1 or 2 tokens)."""
        L = self.L
        if len(part) == 0:
            return self._first
        if len(part) == 1:
            lo, width, div = int(part[0]) * L * L, L * L, L
        else:
            lo, width, div = (int(part[0]) * L + int(part[1])) * L, L, 1
        a, b = np.searchsorted(self.keys, [lo, lo + width])
        m = np.zeros(L, bool)
        m[(self.keys[a:b] // div) % L] = True
        return m


def onto_surface(points: np.ndarray, reference: PolyMesh, max_move: float) -> np.ndarray:
    """Each point moved to its closest point on the reference when that is within `max_move`
    (one quantization cell); the others unchanged."""
    return _onto(points, reference.vertices, triangulate(reference)[0], max_move)


def _onto(points: np.ndarray, vertices: np.ndarray, tris: np.ndarray, max_move: float) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return points
    d, q = closest_on_triangles(points, vertices, tris, max_dist=max_move)
    near = np.isfinite(d) & (d <= max_move)
    out = points.copy()
    out[near] = q[near]
    return out
