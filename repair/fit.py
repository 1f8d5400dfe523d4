"""Fitting patches to the reference (ours; the paper's model does without).  Two kinds:

- `fit_patch`: a MeshFIM or infill patch's new vertices, by least squares (below);
- `fit_fill`, `fit_strip`, `project_onto`, `project_along`: the classical fills' and the
  graft's new vertices, refined (red-green) and moved onto the reference.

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
from polymesh.proximity import TriangleLocator, segments_along
from polymesh.sampling import barycentric_lattice
from polymesh.collapse import decimate
from polymesh.split import split_edges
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


# ---- Fills moved onto the reference (the Liepa fills and the graft's strips) ----------------

# every interior edge of a fill whose midpoint lies farther than this from the reference is
# split, its midpoint moved onto it (up to 3 times): a fill the detector cannot tell from the
# reference (a chord across a curved shell reads as a hole at grazing views); also the step
# in which Liepa's programme measures a chord's distance from the reference
FIT_TOLERANCE = 0.0025


def project_onto(reference, points: np.ndarray, normal: np.ndarray, max_dist: float) -> np.ndarray:
    """Move each point to its closest point on the reference triangles that face the fill's
    side (normal . n > 0; `normal` one for all (3,) or one per point (n, 3)), within
    max_dist; points with none that near stay.  Facing triangles only: a thin shell's far
    side is never chosen over its near one."""
    d, near, _ = reference.index.closest(points, max_dist, facing=normal)
    ok = d <= max_dist
    out = points.copy()
    out[ok] = near[ok]
    return out


def project_along(reference, points: np.ndarray, normal: np.ndarray, max_dist: float) -> np.ndarray:
    """Move each point to the nearer reference hit along +-normal (Embree; `normal` (3,) or
    (n, 3)), within max_dist; points with no hit that near stay."""
    n = len(points)
    normal = np.broadcast_to(normal, (n, 3))
    both = np.concatenate([points, points])
    hit, loc, _ = reference.first_hits(both, np.concatenate([normal, -normal]))
    d = np.where(hit, np.linalg.norm(loc - both, axis=1), np.inf).reshape(2, n)
    side = np.argmin(d, axis=0)
    ok = d[side, np.arange(n)] <= max_dist
    out = points.copy()
    out[ok] = loc.reshape(2, n, 3)[side[ok], np.flatnonzero(ok)]
    return out


PROJECTIONS = ("closest", "normal", "none")


def fit_fill(V: np.ndarray, tris: np.ndarray, loop: np.ndarray, reference, projection: str, factor: float,
             turned=None, tol: float | None = None):
    """One loop's fill refined to the rim's edge length and moved onto the reference (one
    umbrella-smoothing pass in between).  `turned(new vertices, triangles)`, when given, says
    which triangles face away from the reference (moving vertices onto a curved reference
    can fold a small one over): their new vertices get up to 3 more smoothing passes.
    Returns (new vertices, triangles, whether a triangle still faces away: None when not
    judged, no `turned` given or no vertex added)."""
    rim = np.stack([loop, np.roll(loop, -1)], 1)
    edge = np.linalg.norm(V[rim[:, 0]] - V[rim[:, 1]], axis=1).mean()
    a, b, c = V[tris[:, 0]], V[tris[:, 1]], V[tris[:, 2]]
    nrm = np.cross(b - a, c - a).sum(0)             # the fill's area-weighted normal
    new_v, fill = split_edges(V, tris, max_edge=factor * edge)
    if not len(new_v) or np.linalg.norm(nrm) == 0:
        return new_v, fill, None
    nrm = nrm / np.linalg.norm(nrm)
    reach = 3 * edge
    project = project_onto if projection == "closest" else project_along

    def normals_of(allv, fill, first):
        """The fill's area-weighted normal at each of its vertices from `first` on (the
        whole fill's where a vertex has none): a fill wrapped round a neck faces a different
        way at each vertex, and each looks for the reference facing its own way."""
        a, b, c = allv[fill[:, 0]], allv[fill[:, 1]], allv[fill[:, 2]]
        fn = np.cross(b - a, c - a)
        acc = np.zeros((len(allv) - first, 3))
        for j in range(3):
            sel = fill[:, j] >= first
            np.add.at(acc, fill[sel, j] - first, fn[sel])
        ln = np.linalg.norm(acc, axis=1, keepdims=True)
        return np.where(ln > 0, acc / np.where(ln > 0, ln, 1), nrm)

    vn = normals_of(np.concatenate([V, new_v]), fill, len(V))

    def umbrella(fill, n_new):
        """The fill's directed edges out of new vertices, and each new vertex's degree."""
        e = np.stack([fill, np.roll(fill, -1, axis=1)], 2).reshape(-1, 2)
        e = e[e[:, 0] >= len(V)]
        return e, np.bincount(e[:, 0] - len(V), minlength=n_new)[:, None]

    e, deg = umbrella(fill, len(new_v))

    def smooth(P, which):
        """Each new vertex of `which` to the mean of its neighbours, then onto the reference."""
        allv = np.concatenate([V, P])
        acc = np.zeros_like(P)
        np.add.at(acc, e[:, 0] - len(V), allv[e[:, 1]])
        Q = P.copy()
        Q[which] = np.where(deg > 0, acc / np.maximum(deg, 1), P)[which]
        return project(reference, Q, vn, reach)

    new_v = project(reference, new_v, vn, reach)
    new_v = smooth(new_v, np.arange(len(new_v)))
    if tol is not None:
        # where an interior edge still runs off the curved reference (its midpoint farther
        # than tol), split it and move the midpoint onto the reference; up to 3 times
        def off(P, e):
            return ~reference.within(P[e].mean(1), tol)

        for _ in range(3):
            extra, fill2 = split_edges(np.concatenate([V, new_v]), fill, 0.0, levels=1, split_if=off)
            if not len(extra):
                break
            vx = normals_of(np.concatenate([V, new_v, extra]), fill2, len(V) + len(new_v))
            new_v = np.concatenate([new_v, project(reference, extra, vx, reach)])
            vn = np.concatenate([vn, vx])
            fill = fill2
        e, deg = umbrella(fill, len(new_v))
    if turned is None:
        return new_v, fill, None
    for _ in range(3):
        bad = turned(new_v, fill)
        vb = np.unique(fill[bad])
        vb = vb[vb >= len(V)] - len(V)
        if not len(vb):
            return new_v, fill, bool(bad.any())
        new_v = smooth(new_v, vb)
    return new_v, fill, bool(turned(new_v, fill).any())


def fit_strip(V: np.ndarray, tris: np.ndarray, reference, reach: float = 0.05):
    """Every interior edge whose midpoint lies more than FIT_TOLERANCE off the reference
    split (red-green, `polymesh.split.split_edges`: the loop is never split) and the midpoint
    moved onto the reference facing the fill's way there, up to 3 times: a strip across a
    hole wider than the reference's triangles spans it as Liepa's fill would, on the surface."""
    for _ in range(3):
        extra, tris2 = split_edges(V, tris, 0.0, levels=1,
                                   split_if=lambda P, e: ~reference.within(P[e].mean(1), FIT_TOLERANCE))
        if not len(extra):
            break
        allv = np.concatenate([V, extra])
        fn = np.cross(allv[tris2[:, 1]] - allv[tris2[:, 0]], allv[tris2[:, 2]] - allv[tris2[:, 0]])
        vn = np.zeros((len(allv), 3))
        for j in range(3):
            np.add.at(vn, tris2[:, j], fn)
        vn = vn[len(V):]
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)
        V, tris = np.concatenate([V, project_onto(reference, extra, vn, reach)]), tris2
    return V, tris


def _probes(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Where a triangle is held to the reference: its centre, then its three edge midpoints."""
    return np.concatenate([(a + b + c) / 3, (a + b) / 2, (b + c) / 2, (c + a) / 2])


def decimate_on(reference, V: np.ndarray, tris: np.ndarray, fixed: np.ndarray, budget: int,
                tol: float, slide: np.ndarray | None = None, rim: tuple | None = None) -> np.ndarray:
    """A patch's triangles decimated to at most `budget` (`polymesh.collapse.decimate`: quadric
    half-edge collapses, the rim and `fixed` vertices never moved), each collapse kept only
    where the triangles it moves still lie on the reference: their centres and edge midpoints
    (90% of them) within `tol` of reference triangles facing their way, and all within 2 tol:
    the statistic `decimation_tolerance` measures the mesh's own faces by, so that the noise of
    a dense reference (a probe now and then beyond tol) does not stop every collapse.  Against a dense reference the fills
    and the graft take its density; this brings the patch back to the size of what it
    replaces.  `slide` (bool per vertex of V) marks outline vertices that may go along the
    outline where it is left open along the reference's rim, `rim` (starts, ends: its
    segments): the outline edge left must lie within `tol` of them at its ends and at its
    quarter points."""
    def on_reference(P: np.ndarray, moved: np.ndarray) -> bool:
        a, b, c = P[moved[:, 0]], P[moved[:, 1]], P[moved[:, 2]]
        d = reference.index.closest(_probes(a, b, c), 2 * tol, facing=np.tile(np.cross(b - a, c - a), (4, 1)))[0]
        return bool(np.isfinite(d).all() and np.quantile(d, 0.9) <= tol)

    def along_rim(P: np.ndarray, Q: np.ndarray) -> bool:
        M = (P + Q) / 2
        return bool(segments_along(np.r_[P, M], np.r_[M, Q], rim[0], rim[1], tol).all())

    return decimate(V, tris, fixed, budget, on_reference, slide=slide, along=along_rim if rim is not None else None)


def decimation_tolerance(reference, mesh: PolyMesh, target: np.ndarray, gap: float) -> float:
    """How far from the reference a decimated patch may lie: as far as the mesh's own faces at
    the target do (the 90th percentile of their centres' and edge midpoints' distances), at
    least FIT_TOLERANCE and at most half the gate's gap.  A low-poly mesh is coarser than its
    dense reference everywhere; a patch held nearer than the mesh around it would need more
    faces than the mesh has there."""
    tris, face_of = triangulate(mesh)
    t = tris[np.isin(face_of, np.asarray(target, dtype=np.int64))]
    if not len(t):
        return FIT_TOLERANCE
    V = mesh.vertices
    d = reference.distance(_probes(V[t[:, 0]], V[t[:, 1]], V[t[:, 2]]), gap)
    return float(np.clip(np.quantile(np.minimum(d, gap), 0.9), FIT_TOLERANCE, gap / 2))
