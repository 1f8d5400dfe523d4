"""Alg. 3, the quality gate and the merge.

The paper's gate: sample the patch, reject it when more than theta_ovf of its points lie within
eps_ovf of the remaining mesh K = M minus (target and context); otherwise remove the target,
weld patch vertices within tau_weld of the exposed boundary, append.

Ours, stricter, because an unattended batch must never make a mesh worse: also reject a patch
that leaves an exposed boundary vertex unused, adds an open or non-manifold edge the mesh did
not have (an open edge along the reference's own rim excepted: the surface ends there), or has
a face turned away from the reference where the reference is near.

Everything here works in the unit-sphere frame.  Faces outside the target are never touched:
the merged mesh is the kept faces in their file order, then the patches; every input vertex
keeps its index and coordinates, new vertices are appended.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from configs import GateConfig
from polymesh import PolyMesh
from polymesh.graph import (boundary_edges, edge_island, key_lookup, misoriented_edges, nonmanifold_edges,
                            open_half_edges, region_boundary_vertices)
from polymesh.facing import inverted_faces
from polymesh.proximity import TriangleIndex, closest_on_triangles, mesh_index, segments_along, within_distance
from polymesh.sampling import sample_surface
from polymesh.rays import RayScene
from polymesh.triangulate import triangle_normals, triangulate


@dataclass
class Patch:
    """A replacement for a target region: `faces` (G, k) index the mesh's vertices, or
    n_vertices + i for new vertex i of `vertices` (N, 3), in the same frame as the mesh."""

    vertices: np.ndarray
    faces: np.ndarray
    repairer: str = ""
    info: dict = field(default_factory=dict)


@dataclass
class GateResult:
    ok: bool
    reason: str                 # "" when accepted, else one line
    overflow: float = 0.0       # share of patch points within eps_ovf of K
    baseline_overflow: float = 0.0   # the same for the target faces as they are (no edit)
    unmatched: int = 0          # exposed boundary vertices the patch does not use
    new_open: int = 0
    new_nonmanifold: int = 0
    new_misoriented: int = 0    # edges two faces run the same way (windings disagree) that were not
    inverted: int = 0           # patch faces turned away from the reference
    off_reference: float = 0.0  # share of patch points farther than reference_gap from it

    def to_json(self) -> dict:
        return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in self.__dict__.items()}


class ReferenceNormals(RayScene):
    """The reference (unit-sphere frame) for the facing and on-reference tests: an Embree BVH
    for rays and a `TriangleIndex` for exact distances, each built once per mesh."""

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


def _edge_set(edges: np.ndarray) -> set:
    e = np.sort(np.asarray(edges).reshape(-1, 2), axis=1)
    return set(map(tuple, e.tolist()))


def weld(mesh: PolyMesh, target: np.ndarray, patch: Patch, tau_weld: float) -> Patch:
    """Alg. 3's weld: new patch vertices within tau_weld of an exposed boundary vertex become
    that vertex."""
    if len(patch.vertices) == 0:
        return patch
    bd = region_boundary_vertices(mesh, target)
    if len(bd) == 0:
        return patch
    d, j = cKDTree(mesh.vertices[bd]).query(patch.vertices, distance_upper_bound=tau_weld)
    hit = np.isfinite(d)
    if not hit.any():
        return patch
    n = mesh.n_vertices
    remap = np.arange(n + len(patch.vertices))
    remap[n + np.flatnonzero(hit)] = bd[j[hit]]
    keep_new = np.flatnonzero(~hit)
    remap[n + keep_new] = n + np.arange(len(keep_new))
    f = patch.faces
    faces = np.where(f >= 0, remap[np.maximum(f, 0)], -1)
    return Patch(patch.vertices[keep_new], faces, patch.repairer, dict(patch.info))


def apply(mesh: PolyMesh, patches: list[tuple[np.ndarray, Patch]]) -> PolyMesh:
    """The merge: remove every target, append every patch (targets pairwise disjoint)."""
    keep = np.ones(mesh.n_faces, bool)
    verts = [mesh.vertices]
    new_faces = []
    n = mesh.n_vertices
    for target, p in patches:
        keep[np.asarray(target, dtype=np.int64)] = False
        f = p.faces.copy()
        f[f >= mesh.n_vertices] += n - mesh.n_vertices
        verts.append(p.vertices)
        n += len(p.vertices)
        new_faces.append(f)
    k = max([mesh.faces.shape[1]] + [f.shape[1] for f in new_faces])
    pad = lambda f: np.pad(f, ((0, 0), (0, k - f.shape[1])), constant_values=-1)
    faces = np.concatenate([pad(mesh.faces[keep])] + [pad(f) for f in new_faces])
    return PolyMesh(np.concatenate(verts), faces)


def _removal(mesh: PolyMesh, target: np.ndarray, cfg: GateConfig, seed: int) -> GateResult:
    """An empty patch (ours): the target removed, nothing in its place.  Accepted only where
    no face outside the target loses an edge partner (no new open edge: the target is loose
    fragments) and the rest of the mesh covers the target's surface facing the same way (at
    most max_off_reference of its points farther than reference_gap from a face of the rest
    wound as theirs; a two-sided card's other layer faces the other way and does not count):
    nothing is lost."""
    if not edge_island(mesh, target):
        return GateResult(False, "an empty patch would open the target's rim")
    keep = np.ones(mesh.n_faces, bool)
    keep[target] = False
    tm = PolyMesh(mesh.vertices, mesh.faces[target])
    pts, pf = sample_surface(tm, cfg.n_points, np.random.default_rng(seed))
    rm = PolyMesh(mesh.vertices, mesh.faces[keep])
    rest, _ = triangulate(rm)
    if len(pts) == 0 or len(rest) == 0:
        return GateResult(False, "nothing would cover the removed faces")
    d, _ = closest_on_triangles(pts, mesh.vertices, rest, cfg.reference_gap,
                                facing=(tm.face_normals()[pf], triangle_normals(rm)))
    far = float((d > cfg.reference_gap).mean())
    if far > cfg.max_off_reference:
        return GateResult(False, f"removing the faces loses surface ({100 * far:.0f}% not covered)", off_reference=far)
    return GateResult(True, "", off_reference=far)


def check(mesh: PolyMesh, target: np.ndarray, context: np.ndarray, patch: Patch,
          ref: ReferenceNormals | None, cfg: GateConfig = GateConfig(), seed: int = 0) -> tuple[GateResult, Patch]:
    """Gate one patch against the mesh (all unit-sphere frame).  Returns the verdict and the
    welded patch (what `apply` should merge)."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    patch = weld(mesh, target, patch, cfg.tau_weld)
    f = patch.faces
    if len(f) == 0:
        return _removal(mesh, target, cfg, seed), patch
    if ((f >= 0).sum(1) < 3).any():
        return GateResult(False, "degenerate patch face"), patch
    if f.max() >= mesh.n_vertices + len(patch.vertices):
        return GateResult(False, "patch face refers to a missing vertex"), patch
    merged = apply(mesh, [(target, patch)])
    pm = PolyMesh(merged.vertices, merged.faces[mesh.n_faces - len(target):])   # the patch alone
    # overflow onto K = M \ (target U context)
    rest = np.ones(mesh.n_faces, bool)
    rest[target] = False
    rest[np.asarray(context, dtype=np.int64)] = False
    away = rest.copy()              # outside the target and its context
    # faces welded to the patch (sharing a seam vertex) are its neighbours, as the context is:
    # a fill whose hole runs past the context touches them by construction
    seam = np.zeros(mesh.n_vertices + 1, bool)
    rim = np.zeros(mesh.n_vertices, bool)
    bd = region_boundary_vertices(mesh, target)
    open_before = boundary_edges(mesh)
    rim[bd] = True
    rim[open_before.ravel()] = True
    sv = f[(f >= 0) & (f < mesh.n_vertices)]
    seam[sv[rim[sv]]] = True
    rest &= ~seam[np.where(mesh.faces >= 0, mesh.faces, mesh.n_vertices)].any(1)
    K = PolyMesh(mesh.vertices, mesh.faces[rest])
    layered = ref if cfg.layered_overflow else None
    tm = PolyMesh(mesh.vertices, mesh.faces[target]) if cfg.relative_overflow else None
    measured = _overflows(pm, tm, K, cfg, layered, seed)
    if measured is None:
        return GateResult(False, "patch has no area"), patch
    overflow, baseline, pts = measured
    res = GateResult(True, "", overflow=overflow, baseline_overflow=baseline)
    if overflow > baseline + cfg.theta_ovf:
        res.ok, res.reason = False, (f"overflow {100 * overflow:.1f}% > {100 * cfg.theta_ovf:.0f}%"
                                     + (f" + no-edit {100 * baseline:.1f}%" if cfg.relative_overflow else ""))
        return res, patch
    if cfg.require_boundary:
        res.unmatched = int(len(np.setdiff1d(bd, f[f >= 0])))
        if res.unmatched:
            res.ok, res.reason = False, f"{res.unmatched} boundary vertices not matched"
            return res, patch
    for on, edges, before, field_, what in (
            (cfg.forbid_new_open, boundary_edges, open_before, "new_open", "open"),
            (cfg.forbid_new_nonmanifold, nonmanifold_edges, None, "new_nonmanifold", "non-manifold"),
            (cfg.forbid_new_misoriented, misoriented_edges,
             mesh.cached("misoriented_edges", lambda: misoriented_edges(mesh)) if cfg.forbid_new_misoriented
             else None, "new_misoriented", "misoriented")):
        if before is None and on:
            before = edges(mesh)
        after = edges(merged) if on else None
        new = _edge_set(after) - _edge_set(before) if on else set()
        if new and what == "open" and ref is not None:
            # an open edge along the reference's own rim is where the surface ends (a hole
            # at a sheet's border is closed up to the border, which stays open): the rim of
            # the surface the edge's face lies on (RayScene.open_along_rim)
            e = np.array(sorted(new), dtype=np.int64)
            he_m, fo_m = open_half_edges(merged)
            m = merged.n_vertices
            i = key_lookup(np.sort(he_m, 1) @ np.array([m, 1]))(e @ np.array([m, 1]))   # each new edge's half-edge
            new = set(map(tuple, e[~ref.open_along_rim(merged, he_m[i], fo_m[i], cfg.reference_gap)].tolist()))
        if new and what == "open" and cfg.seam_open:
            # an open edge along an open edge of the mesh away from the region (outside the
            # target and its context) is a seam between two parts, as the mesh has them
            e = np.array(sorted(new), dtype=np.int64)
            he, fo = open_half_edges(mesh)
            he = he[away[fo]]
            v = merged.vertices
            seam_ = segments_along(v[e[:, 0]], v[e[:, 1]], mesh.vertices[he[:, 0]], mesh.vertices[he[:, 1]],
                                   cfg.reference_gap / 2)
            new = set(map(tuple, e[~seam_].tolist()))
        n_new = len(new)
        if what == "misoriented" and n_new:
            # counted, not matched: restoring a face an author wound against its neighbour
            # brings back that edge, while it removes as many the damage made
            n_new = max(0, len(_edge_set(after)) - len(_edge_set(before)))
        setattr(res, field_, n_new)
        if n_new:
            res.ok, res.reason = False, f"{n_new} new {what} edges"
            return res, patch
    if cfg.max_off_reference < 1 and ref is not None:
        off = float((~ref.within(pts, cfg.reference_gap)).mean())
        res.off_reference = off
        if off > cfg.max_off_reference:
            res.ok, res.reason = False, f"{100 * off:.0f}% of the patch is off the reference"
            return res, patch
    if cfg.forbid_inverted and ref is not None:
        # a face of the target that the patch keeps as it is (a fill keeps the target and adds
        # to it) is not the patch's doing: it was turned that way before (ours; the facing
        # verdict is deterministic per face)
        inv = inverted_faces(pm, ref, cfg.facing_radius, cfg.sliver_width)
        if inv.any():
            k = max(pm.faces.shape[1], mesh.faces.shape[1])
            pad = lambda f: np.pad(f, ((0, 0), (0, k - f.shape[1])), constant_values=-1)
            kept = set(map(tuple, pad(mesh.faces[target]).tolist()))
            inv &= ~np.array([tuple(f) in kept for f in pad(pm.faces).tolist()])
        res.inverted = int(inv.sum())
        if res.inverted:
            res.ok, res.reason = False, f"{res.inverted} patch faces turned away from the reference"
            return res, patch
    return res, patch


def _overflows(pm: PolyMesh, tm: PolyMesh | None, K: PolyMesh, cfg: GateConfig, layered, seed: int):
    """(overflow of the patch pm, of the target tm as it is (0 without), the first sample of
    the patch's points), or None when the patch has no area.  Measured on cfg.n_points points
    each; while overflow - baseline is within cfg.recheck_sigmas standard errors of theta_ovf,
    on twice as many more again (fresh samples, pooled), up to cfg.n_points_recheck in all."""
    total, hit_p, hit_t, first, n = 0, 0.0, 0.0, None, cfg.n_points
    pn = pm.face_normals()
    tn = tm.face_normals() if tm is not None else None
    while n > 0:
        pts, pf = sample_surface(pm, n, np.random.default_rng(seed))
        if len(pts) == 0:
            return None
        first = pts if first is None else first
        hit_p += n * overflow_ratio(pts, K, cfg.eps_ovf, layered, pn[pf])
        if tm is not None:
            base_pts, bf = sample_surface(tm, n, np.random.default_rng(seed))
            hit_t += n * overflow_ratio(base_pts, K, cfg.eps_ovf, layered, tn[bf])
        total += n
        overflow, baseline = hit_p / total, hit_t / total
        # the standard error of overflow - baseline (each a share of `total` independent points)
        se = np.sqrt((overflow * (1 - overflow) + baseline * (1 - baseline)) / total)
        if abs(overflow - baseline - cfg.theta_ovf) > cfg.recheck_sigmas * max(se, 1 / total):
            break
        n, seed = min(2 * total, cfg.n_points_recheck - total), seed + 1
    return overflow, baseline, first


def overflow_ratio(points: np.ndarray, K: PolyMesh, eps: float, ref=None, normals=None) -> float:
    """Share of `points` within eps of the mesh K (exact point-triangle distances).  With a
    reference (ours, `GateConfig.layered_overflow`), a point where the reference itself has
    two surfaces within 2 eps along the point's normal does not count: the patch lies on one
    of them and K on the other (leaf cards stacked 0.002 apart), as in the reference; nor
    does one within 2 eps of two of the reference's parts (parts that touch or pass through
    each other, coplanar caps of wheels that overlap: Embree's repeated casts step over a
    surface coincident with the one hit, so the rays alone miss those).  A patch that lies
    over K where the reference has one surface of one part still does."""
    if len(points) == 0 or K.n_faces == 0:
        return 0.0
    tris, _ = triangulate(K)
    near = within_distance(points, K.vertices, tris, eps)
    if ref is not None and normals is not None and near.any():
        i = np.flatnonzero(near)
        near[i[reference_layers(ref, points[i], normals[i], 2 * eps) >= 2]] = False
        i = np.flatnonzero(near)
        if len(i):
            near[i[ref.parts_within(points[i], 2 * eps) >= 2]] = False
    return float(near.mean())


def reference_layers(ref: RayScene, points: np.ndarray, normals: np.ndarray, reach: float) -> np.ndarray:
    """How many distinct reference surfaces cross each point's normal within `reach` of it
    (hits closer than 1e-4 along the ray count once)."""
    out = np.zeros(len(points), np.int64)
    ray, t, _ = ref.normal_hits(points, normals, reach)
    keep = (t >= 0) & (t <= 2 * reach)
    ray, t = ray[keep], t[keep]
    if len(ray) == 0:
        return out
    order = np.lexsort((t, ray))
    ray, t = ray[order], t[order]
    new = np.r_[True, (ray[1:] != ray[:-1]) | (np.diff(t) > 1e-4)]
    np.add.at(out, ray[new], 1)
    return out
