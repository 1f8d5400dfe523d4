"""Open rims (ours): a hole's own open edges are defects, even where too few pixels show it.

A hole one small face wide shows in few pixels from few views, often fewer than DBSCAN's
tau_bp, but it always leaves open edges where the reference surface goes on.  A point of an
open edge of the mesh is on a hole's rim when

- no open edge of the reference passes within `open_rim_gap` of it (the reference does not
  end there: the mesh's own rims, which the reference shares, are not holes), nor within
  `open_rim_tip` where the point is that near a sharp tip of the mesh's rim (a leaf's point,
  which a dense reference rounds off by about its resolution), and
- at one of the probes 1 and 3 times `open_rim_probe` beyond the edge, on arcs about it from
  -90 to 90 degrees off its face's plane, the reference has surface and the mesh has none (an
  unwelded seam, whose other side covers the probe, is not a hole), and
- its edge does not run along an edge of another face of the mesh (`open_rim_seam`): an
  unwelded seam or a fin (a face hinged on another part's edge at any angle), where the
  surface goes on through the other faces; a welded dense reference goes on there too.

Points are sampled along the open edges; each connected group of qualifying edges (sharing a
vertex) with at least `open_rim_min` points is one hole cluster, on the rim itself, where
Alg. 2's nearest faces are the hole's neighbours.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from polymesh import PolyMesh, graph
from polymesh.proximity import segment_distance
from polymesh.rays import RayScene
from polymesh.sampling import sample_segments

from .cluster import Cluster


def _covered(scene: RayScene, points: np.ndarray, normals: np.ndarray, half: float) -> np.ndarray:
    """Does `scene` have surface within `half` (per point) of each point along its normal
    (either side)?"""
    o = points + normals * half[:, None]
    hit, loc, _ = scene.first_hits(o, -normals)
    out = np.zeros(len(points), dtype=bool)
    out[hit] = np.linalg.norm(loc[hit] - o[hit], axis=1) <= 2 * half[hit]
    return out


PROBE_ANGLES = np.radians([-90.0, -60.0, -30.0, 0.0, 30.0, 60.0, 90.0])  # about the edge, 0 = in the face's plane
PROBE_STEPS = (1.0, 3.0)                                     # times open_rim_probe beyond the edge
BACK_TO_BACK = -0.9                  # cos between face normals: the other side of a two-sided sheet
TIP_DEG = 45.0                       # a rim's corner sharper than this is a tip a dense reference rounds


def _rim_probes(pts: np.ndarray, e: np.ndarray, w: np.ndarray, probe: float):
    """Probe points beyond each edge point (outward w, edge direction e) on arcs about the
    edge, and the normal of each probe's plane (the plane through the edge and the probe), so
    that a surface leaving the edge at any bend up to 90 degrees from the face's plane passes
    within half a probe step of one of them."""
    n = np.cross(e, w)
    out, normals, owner = [], [], []
    for step in PROBE_STEPS:
        for phi in PROBE_ANGLES:
            u = w * np.cos(phi) + n * np.sin(phi)
            out.append(pts + u * probe * step)
            normals.append(np.cross(e, u))
            owner.append(np.arange(len(pts)))
    return np.concatenate(out), np.concatenate(normals), np.concatenate(owner), \
        np.repeat(np.asarray(PROBE_STEPS) * probe / 2, len(PROBE_ANGLES) * len(pts))


def sharp_tips(mesh_u: PolyMesh, he: np.ndarray) -> np.ndarray:
    """The vertices where the open half-edges `he` make a sharp tip: one leaves and one
    enters the vertex, at less than TIP_DEG between them (a leaf's point, a blade's)."""
    v = mesh_u.vertices
    n = mesh_u.n_vertices
    out_of, into = np.bincount(he[:, 0], minlength=n), np.bincount(he[:, 1], minlength=n)
    one = (out_of == 1) & (into == 1)
    nxt, prv = np.full(n, -1), np.full(n, -1)
    nxt[he[:, 0]], prv[he[:, 1]] = he[:, 1], he[:, 0]
    k = np.flatnonzero(one)
    u1, u2 = v[nxt[k]] - v[k], v[prv[k]] - v[k]
    cos = np.einsum("ij,ij->i", u1, u2) / np.maximum(np.linalg.norm(u1, axis=1) * np.linalg.norm(u2, axis=1), 1e-30)
    return k[cos > np.cos(np.radians(TIP_DEG))]


def along_other_faces(mesh_u: PolyMesh, he: np.ndarray, fo: np.ndarray, tol: float,
                      min_cos: float = 0.985) -> np.ndarray:
    """For each half-edge he[i] of face fo[i]: does it run along an edge of another face
    (its points at 1/4, 1/2 and 3/4 within `tol` of one edge of a face other than fo[i],
    within acos(min_cos) of parallel, not behind the edge on fo[i]'s side, not turned back
    to back with fo[i])?  An unwelded seam, a T-junction or a fin: the surface goes on
    beyond the edge through the other faces, and the edge is no end of it.  The faces of a
    two-sided sheet's other side run along every edge of it, and a hole in one side is
    still a hole: a face facing within BACK_TO_BACK of the opposite way does not count, nor
    one whose centroid lies more than `tol` behind the edge (it overlaps fo[i])."""
    out = np.zeros(len(he), dtype=bool)
    if len(he) == 0:
        return out
    v = mesh_u.vertices
    all_he, all_fo = graph.directed_edges(mesh_u)
    A, B = v[all_he[:, 0]], v[all_he[:, 1]]
    D = B - A
    DL = np.maximum(np.linalg.norm(D, axis=1), 1e-12)
    fn, cen = mesh_u.face_normals(), mesh_u.face_centroids()
    a, b = v[he[:, 0]], v[he[:, 1]]
    d = b - a
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    for i in range(len(he)):
        mid = (a[i] + b[i]) / 2
        w = mid - cen[fo[i]]
        w -= (w @ d[i]) * d[i]                         # outward from fo[i], across the edge
        w /= max(np.linalg.norm(w), 1e-12)
        cand = np.nonzero((np.abs(D @ d[i]) >= min_cos * DL) & (all_fo != fo[i])
                          & (fn[all_fo] @ fn[fo[i]] > BACK_TO_BACK) & ((cen[all_fo] - mid) @ w >= -tol))[0]
        if len(cand):
            p = a[i] + np.array([0.25, 0.5, 0.75])[:, None] * (b[i] - a[i])
            out[i] = bool((segment_distance(p, A[cand], B[cand]) <= tol).all())
    return out


def edges_in_shell(mesh_u: PolyMesh, ref_surface, mesh_scene, cfg) -> np.ndarray:
    """Points along the open edges of `mesh_u` (every open_rim_probe) that lie inside a thin
    shell of the reference (`RayScene.shell_walls` along their face's normal, a little inside
    the face) where the mesh has nothing ahead of the face (`RayScene.sheet_in_shell`;
    `mesh_scene()` its scene): a sheet's border, which a dense
    reference wraps in a closed shell.  Computed once per mesh and reference."""
    def build():
        he, fo = graph.open_half_edges(mesh_u)
        if len(he) == 0:
            return np.zeros((0, 3))
        v = mesh_u.vertices
        a, b = v[he[:, 0]], v[he[:, 1]]
        pts, seg = sample_segments(a, b, cfg.open_rim_probe)
        inward = mesh_u.face_centroids()[fo[seg]] - pts
        inward /= np.maximum(np.linalg.norm(inward, axis=1, keepdims=True), 1e-12)
        inside = ref_surface.sheet_in_shell(mesh_scene(), pts + 1e-3 * inward, mesh_u.face_normals()[fo[seg]],
                                            cfg.shell_gap, cfg.shell_clear)
        return pts[inside]

    return mesh_u.cached(("edges_in_shell", id(ref_surface), cfg.shell_gap, cfg.shell_clear, cfg.open_rim_probe),
                         build)


def open_rim_clusters(mesh_u: PolyMesh, ref_surface, mesh_scene, cfg) -> list[Cluster]:
    """Hole clusters on the open edges of `mesh_u` (unit-sphere frame) that the reference does
    not share.  `mesh_scene()` returns a RayScene of the mesh (built only if an open edge
    qualifies).  They are kept beside any raster cluster of the same hole: a raster cluster
    of a hole lies where the surface is missing, and its nearest faces can be another part
    seen through it; the rim cluster's are the hole's own neighbours (Alg. 2 merges the two
    groups where they overlap)."""
    he, fo = graph.open_half_edges(mesh_u)
    if len(he) == 0:
        return []
    v = mesh_u.vertices
    a, b = v[he[:, 0]], v[he[:, 1]]
    pts, seg = sample_segments(a, b, cfg.open_rim_probe)
    gap = ref_surface.rim_distance(pts, cfg.open_rim_probe / 2)
    far = gap > cfg.open_rim_gap
    if far.any() and cfg.open_rim_tip > cfg.open_rim_gap:
        # near a sharp tip of the mesh's rim, which a dense reference rounds off, farther
        tips = sharp_tips(mesh_u, he)
        if len(tips):
            near = cKDTree(v[tips]).query(pts[far], distance_upper_bound=cfg.open_rim_tip)[0] < np.inf
            far[np.flatnonzero(far)[near & (gap[far] <= cfg.open_rim_tip)]] = False
    if not far.any():
        return []
    pts, seg = pts[far], seg[far]
    # outward, in the plane of the edge and its face's centroid, away from the face
    c = mesh_u.face_centroids()[fo[seg]]
    e = b[seg] - a[seg]
    e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)
    w = pts - c
    w -= np.einsum("ij,ij->i", w, e)[:, None] * e
    lw = np.linalg.norm(w, axis=1)
    good = lw > 1e-9
    pts, seg, e, w = pts[good], seg[good], e[good], w[good] / lw[good, None]
    if cfg.shell_gap > 0 and len(pts):
        # a single-sided sheet's own border inside the reference's shell round it (shell_gap)
        inside = ref_surface.sheet_in_shell(mesh_scene(), pts - 1e-3 * w, mesh_u.face_normals()[fo[seg]],
                                            cfg.shell_gap, cfg.shell_clear)
        pts, seg, e, w = pts[~inside], seg[~inside], e[~inside], w[~inside]
    if len(pts) == 0:
        return []
    q, qn, owner, half = _rim_probes(pts, e, w, cfg.open_rim_probe)
    on_ref = _covered(ref_surface, q, qn, half)      # the reference goes on beyond the edge ...
    q, qn, owner, half = q[on_ref], qn[on_ref], owner[on_ref], half[on_ref]
    hole = np.zeros(len(pts), dtype=bool)
    if len(q):                                       # ... and the mesh does not
        hole[owner[~_covered(mesh_scene(), q, qn, half)]] = True
    pts, seg = pts[hole], seg[hole]
    if cfg.open_rim_seam > 0 and len(pts):
        edges = np.unique(seg)
        attached = edges[along_other_faces(mesh_u, he[edges], fo[edges], cfg.open_rim_seam)]
        keep = ~np.isin(seg, attached)
        pts, seg = pts[keep], seg[keep]
    if len(pts) < cfg.open_rim_min:
        return []
    # connected groups of qualifying edges (sharing a vertex)
    edges = np.unique(seg)
    ev = he[edges]
    m = len(edges)
    inc = coo_matrix((np.ones(2 * m), (np.r_[np.arange(m), np.arange(m)], ev.T.ravel())),
                     shape=(m, mesh_u.n_vertices)).tocsr()
    _, lab = connected_components(inc @ inc.T, directed=False)
    point_lab = lab[np.searchsorted(edges, seg)]
    out = []
    for g in np.unique(point_lab):
        p = pts[point_lab == g]
        if len(p) < cfg.open_rim_min:
            continue
        out.append(Cluster(len(p), p.mean(0), p, np.ones(len(p)), np.zeros(0, dtype=np.int64), None,
                           np.ones(len(p), dtype=bool), source="rim"))
    return out
