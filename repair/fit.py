"""Fitting a patch's new vertices to the reference (ours; the paper's model does without).

The model chooses a patch's faces and places each new vertex in a quantization cell on the
reference surface; a face spanning two such vertices can still cut a chord through a curved or
creased reference.  `fit_patch` moves only the new vertices (the exposed boundary and every
other vertex stay exactly where they are) to reduce the patch's area-weighted one-way distance
to the reference, the quantity that the paper's O-CDIR and CD-PR measure:

- every patch triangle carries a fixed lattice of barycentric points (weighted by area);
- each iteration finds their closest points on the reference and solves the linear least
  squares problem for the new vertices' positions (point-to-point, like one ICP step, with a
  small tether to the current positions so a vertex that no point pulls stays put);
- a step that would turn a triangle over (its normal against the unfitted one) is halved, up
  to three times, and otherwise not taken;
- the result is kept only when the patch's mean distance went down.
"""
from __future__ import annotations

import numpy as np

from polymesh import PolyMesh
from polymesh.proximity import TriangleLocator
from polymesh.sampling import barycentric_lattice
from polymesh.triangulate import triangulate


def _normals(V: np.ndarray, tris: np.ndarray) -> np.ndarray:
    a, b, c = V[tris[:, 0]], V[tris[:, 1]], V[tris[:, 2]]
    return np.cross(b - a, c - a)


def reference_locator(ref_vertices: np.ndarray, ref_tris: np.ndarray, lo, hi, spacing: float) -> TriangleLocator:
    """The reference triangles that reach into the box [lo, hi], ready for closest-point
    queries (build it once per region; every candidate's fit uses it)."""
    rv = ref_vertices[ref_tris]
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    near = (rv.min(1) <= hi).all(1) & (rv.max(1) >= lo).all(1)
    return TriangleLocator(ref_vertices, ref_tris[near], spacing, box=(lo, hi))


def locator_spacing(vertices: np.ndarray, faces: np.ndarray) -> float:
    """A quarter of the faces' median (triangulated) edge: the locator's sample spacing."""
    tris, _ = triangulate(PolyMesh(vertices, np.asarray(faces)))
    edge = np.linalg.norm(vertices[tris] - vertices[np.roll(tris, 1, axis=1)], axis=2)
    return max(float(np.median(edge)) / 4, 1e-6)


def patch_locator(vertices: np.ndarray, faces: np.ndarray, ref_vertices: np.ndarray,
                  ref_tris: np.ndarray) -> TriangleLocator:
    """`reference_locator` for one patch: its box grown by its diagonal, samples a quarter
    of its median edge apart."""
    f = np.asarray(faces)
    p = vertices[np.unique(f[f >= 0])]
    grow = float(np.linalg.norm(p.max(0) - p.min(0)))
    return reference_locator(ref_vertices, ref_tris, p.min(0) - grow, p.max(0) + grow,
                             locator_spacing(vertices, f))


def fit_patch(vertices: np.ndarray, new_vertices: np.ndarray, faces: np.ndarray, locator: TriangleLocator,
              iterations: int = 4, density: int = 4, tether: float = 1e-3,
              reach: float | None = None) -> tuple[np.ndarray, float, float]:
    """New vertex positions fitted to the reference, and the patch's mean distance to the
    reference before and after (lattice points, weighted by area).

    `vertices` are the mesh's (fixed), `new_vertices` the patch's own (faces index
    `vertices` then `new_vertices`); `locator`: the reference near the patch
    (`reference_locator`, `patch_locator`).  `reach`: how far a lattice point looks for the
    reference (default: the patch's bounding-box diagonal); points that find none do not pull."""
    new_vertices = np.asarray(new_vertices, dtype=np.float64).reshape(-1, 3)
    n0, nn = len(vertices), len(new_vertices)
    allv = np.concatenate([vertices, new_vertices])
    tris, _ = triangulate(PolyMesh(allv, np.asarray(faces)))
    if nn == 0 or len(tris) == 0 or len(locator.owner) == 0:
        return new_vertices, np.nan, np.nan
    pv = allv[np.unique(tris)]
    if reach is None:
        reach = float(np.linalg.norm(pv.max(0) - pv.min(0))) + 1e-9

    L = barycentric_lattice(density)                                # (P, 3)
    T, P = len(tris), len(L)
    corner = np.repeat(tris[:, None, :], P, 1).reshape(-1, 3)       # (T * P, 3) vertex ids
    bary = np.tile(L, (T, 1))                                       # (T * P, 3) weights
    free = corner >= n0
    n_ref = _normals(allv, tris)                                    # the unfitted orientation

    def points(V):
        return (bary[:, :, None] * V[corner]).sum(1)

    def weights(V):
        area = 0.5 * np.linalg.norm(_normals(V, tris), axis=1)
        return np.repeat(area / P, P)

    pn = np.repeat(n_ref, P, 0)

    def distance(V):
        # only reference faces wound the patch's way (the gate's facing rule): a thin part's
        # other side never pulls
        d, q = locator.closest(points(V), normals=pn)
        far = d > reach
        d[far], q[far] = np.inf, np.nan
        return d, q

    # B: the new vertices' share of each lattice point; the fixed vertices' share is constant
    B = np.zeros((T * P, nn))
    rows = np.repeat(np.arange(T * P), 3).reshape(-1, 3)
    np.add.at(B, (rows[free], corner[free] - n0), bary[free])
    fixed = (np.where(free, 0.0, bary)[:, :, None] * allv[corner]).sum(1)

    def mean_distance(V):
        """(area-weighted mean distance, closest points, weights) of the patch at V."""
        d, q = distance(V)
        w = weights(V)
        ok = np.isfinite(d)
        return float((w[ok] * d[ok]).sum() / max(w[ok].sum(), 1e-300)), q, w

    V = allv.copy()
    before, q, w = mean_distance(V)
    best_v, best = V[n0:].copy(), before
    for _ in range(iterations):
        ok = np.isfinite(q).all(1)
        if not ok.any():
            break
        Wb = B[ok] * w[ok, None]
        scale = float(w[ok].mean())
        A = B[ok].T @ Wb + tether * scale * np.eye(nn)
        rhs = Wb.T @ (q[ok] - fixed[ok]) + tether * scale * V[n0:]
        step = np.linalg.solve(A, rhs) - V[n0:]
        for _half in range(4):
            trial = V.copy()
            trial[n0:] += step
            if (np.einsum("ij,ij->i", _normals(trial, tris), n_ref) > 0).all():
                break
            step = step / 2
        else:
            break
        V = trial
        now, q, w = mean_distance(V)
        if now < best:
            best_v, best = V[n0:].copy(), now
    return best_v, before, best
