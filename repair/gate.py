"""Alg. 3, the quality gate and the merge.

The paper's gate: sample the patch, reject it when more than theta_ovf of its points lie within
eps_ovf of the remaining mesh K = M minus (target and context); otherwise remove the target,
weld patch vertices within tau_weld of the exposed boundary, append.

Ours, stricter, because an unattended batch must never make a mesh worse: also reject a patch
of more faces than the face budget (a low-poly mesh stays low-poly), one that leaves an
exposed boundary vertex unused, adds an open or non-manifold edge the mesh did not have (an
open edge along the reference's own rim excepted: the surface ends there), or has a face
turned away from the reference where the reference is near.

Everything here works in the unit-sphere frame.  Faces outside the target are never touched:
the merged mesh is the kept faces in their file order, then the patches; every input vertex
keeps its index and coordinates, new vertices are appended.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from configs import GateConfig
from polymesh import PolyMesh
from polymesh.graph import (boundary_edges, edge_island, key_lookup, misoriented_edges, nonmanifold_edges,
                            open_half_edges, region_boundary_vertices)
from polymesh.facing import inverted_faces
from polymesh.proximity import closest_on_triangles, segments_along, within_distance
from polymesh.sampling import sample_surface
from polymesh.rays import RayScene

from .reference import ReferenceQueries
from polymesh.triangulate import face_areas, triangle_normals, triangulate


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
    faces: int = 0              # the patch's faces (the face budget counts them)
    face_budget: int = 0        # the most faces it may have (`face_budget`)

    def to_json(self) -> dict:
        return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in self.__dict__.items()}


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


@dataclass
class _Merge:
    """One patch merged for the gate's rules: the mesh and region as they are, the patch
    welded, the merged mesh and the patch alone in it, and the patch's sample points."""
    mesh: PolyMesh
    target: np.ndarray
    context: np.ndarray
    patch: Patch
    merged: PolyMesh
    alone: PolyMesh
    points: np.ndarray
    reference: ReferenceQueries | None
    cfg: GateConfig

    @property
    def open_before(self) -> np.ndarray:
        return boundary_edges(self.mesh)

    def away(self) -> np.ndarray:
        """Per face of the mesh: outside the target and its context."""
        out = np.ones(self.mesh.n_faces, bool)
        out[self.target] = False
        out[np.asarray(self.context, dtype=np.int64)] = False
        return out


def check(mesh: PolyMesh, target: np.ndarray, context: np.ndarray, patch: Patch,
          reference: ReferenceQueries | None, cfg: GateConfig, seed: int = 0) -> tuple[GateResult, Patch]:
    """Gate one patch against the mesh (all unit-sphere frame).  Returns the verdict and the
    welded patch (what `apply` should merge).  An empty patch is a removal (`_removal`);
    else the patch must be well formed, within the face budget (`face_budget`), and then pass
    each of RULES in order, the first that fails giving the reason."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    patch = weld(mesh, target, patch, cfg.tau_weld)
    if len(patch.faces) == 0:
        return _removal(mesh, target, cfg, seed), patch
    why = _malformed(mesh, patch)
    if why:
        return GateResult(False, why), patch
    budget = face_budget(len(target), cfg, faces_equivalent(
        mesh, target, patch_area(np.concatenate([mesh.vertices, patch.vertices]), patch.faces)))
    if len(patch.faces) > budget:
        return GateResult(False, f"{len(patch.faces)} faces for a {len(target)}-face region (budget {budget})",
                          faces=len(patch.faces), face_budget=budget), patch
    merged = apply(mesh, [(target, patch)])
    alone = PolyMesh(merged.vertices, merged.faces[mesh.n_faces - len(target):])
    layered = reference if cfg.layered_overflow else None
    tm = PolyMesh(mesh.vertices, mesh.faces[target]) if cfg.relative_overflow else None
    measured = _overflows(alone, tm, _far_from_patch(mesh, target, context, patch), cfg, layered, seed)
    if measured is None:
        return GateResult(False, "patch has no area"), patch
    overflow, baseline, points = measured
    res = GateResult(True, "", overflow=overflow, baseline_overflow=baseline, faces=len(patch.faces),
                     face_budget=budget)
    m = _Merge(mesh, target, context, patch, merged, alone, points, reference, cfg)
    for rule in RULES:
        reason = rule(m, res)
        if reason:
            res.ok, res.reason = False, reason
            return res, patch
    return res, patch


def face_budget(target_faces: int, cfg: GateConfig, equivalent: float = 0.0) -> int:
    """The most faces a patch for a region of `target_faces` faces may have: face_budget times
    the larger of the target's faces and `equivalent` (the patch's area in faces of the
    mesh's size there, `faces_equivalent`: a hole's lost surface counts, so a sheet rebuilt
    from its last face may have the sheet's faces), and at least target faces +
    face_budget_extra.  No limit when cfg.face_budget is 0."""
    if cfg.face_budget <= 0:
        return np.iinfo(np.int64).max
    return int(max(cfg.face_budget * max(target_faces, equivalent), target_faces + cfg.face_budget_extra))


def fill_room(mesh: PolyMesh, target: np.ndarray, fill_area: float, keeps_target: bool, cfg: GateConfig,
              outline_faces: int | None = None) -> int:
    """How many faces a fill of `fill_area` may have within the face budget: the budget of its
    patch (the fill and, where the patch `keeps_target`'s faces as they are, those faces too)
    less the target faces it keeps.  With `outline_faces` (the faces the fill's loops take with
    no new vertex: Liepa's plain triangulation), the fill counts as at most that many faces: a
    hole's outline says how many faces it lost, where its area in the target's mean face
    counts faces larger than the target's several times over."""
    kept = len(target) if keeps_target else 0
    if keeps_target:
        fill_area += patch_area(mesh.vertices, mesh.faces[target])
    equivalent = faces_equivalent(mesh, target, fill_area)
    if outline_faces is not None:
        equivalent = min(equivalent, kept + outline_faces)
    return face_budget(len(target), cfg, equivalent) - kept


def faces_equivalent(mesh: PolyMesh, target: np.ndarray, area: float) -> float:
    """`area` in faces of the size the mesh has at the target (its faces' mean area, so that
    the target's own area counts as its faces: a median below the mean, where a few large
    faces hold most of the area, counted a hole's lost faces 1.5-16x over on the remesh
    bench)."""
    a = face_areas(mesh)[np.asarray(target, dtype=np.int64)]
    a = a[a > 0]
    return float(area / a.mean()) if len(a) else 0.0


def patch_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """The area of a patch's faces (rows of vertex ids into `vertices`, -1 padded)."""
    return float(face_areas(PolyMesh(vertices, faces)).sum()) if len(faces) else 0.0


def _malformed(mesh: PolyMesh, patch: Patch) -> str:
    """Why the patch's faces cannot be merged at all, or ""."""
    f = patch.faces
    if ((f >= 0).sum(1) < 3).any():
        return "degenerate patch face"
    if f.max() >= mesh.n_vertices + len(patch.vertices):
        return "patch face refers to a missing vertex"
    return ""


def _far_from_patch(mesh: PolyMesh, target: np.ndarray, context: np.ndarray, patch: Patch) -> PolyMesh:
    """Alg. 3's K = M minus (target and context), less the faces welded to the patch
    (sharing a seam vertex): those are its neighbours, as the context is, and a fill whose
    hole runs past the context touches them by construction."""
    f = patch.faces
    rest = np.ones(mesh.n_faces, bool)
    rest[target] = False
    rest[np.asarray(context, dtype=np.int64)] = False
    seam = np.zeros(mesh.n_vertices + 1, bool)
    rim = np.zeros(mesh.n_vertices, bool)
    rim[region_boundary_vertices(mesh, target)] = True
    rim[boundary_edges(mesh).ravel()] = True
    sv = f[(f >= 0) & (f < mesh.n_vertices)]
    seam[sv[rim[sv]]] = True
    rest &= ~seam[np.where(mesh.faces >= 0, mesh.faces, mesh.n_vertices)].any(1)
    return PolyMesh(mesh.vertices, mesh.faces[rest])


def _overflow_rule(m: _Merge, res: GateResult) -> str:
    """Alg. 3: at most theta_ovf of the patch's points within eps_ovf of K (ours, with
    relative_overflow: more than the target's own as it is)."""
    cfg = m.cfg
    if res.overflow > res.baseline_overflow + cfg.theta_ovf:
        return (f"overflow {100 * res.overflow:.1f}% > {100 * cfg.theta_ovf:.0f}%"
                + (f" + no-edit {100 * res.baseline_overflow:.1f}%" if cfg.relative_overflow else ""))
    return ""


def _boundary_rule(m: _Merge, res: GateResult) -> str:
    """Every vertex of the exposed boundary used by the patch (require_boundary)."""
    if not m.cfg.require_boundary:
        return ""
    f = m.patch.faces
    res.unmatched = int(len(np.setdiff1d(region_boundary_vertices(m.mesh, m.target), f[f >= 0])))
    return f"{res.unmatched} boundary vertices not matched" if res.unmatched else ""


def _open_edges_rule(m: _Merge, res: GateResult) -> str:
    """No open edge the mesh did not have (forbid_new_open), but one along the reference's
    own rim (the surface ends there: a hole at a sheet's border is closed up to the border,
    which stays open) or, with seam_open, along an open edge of the mesh away from the region
    (a seam between two parts, as the mesh has them)."""
    cfg = m.cfg
    if not cfg.forbid_new_open:
        return ""
    new = _edge_set(boundary_edges(m.merged)) - _edge_set(m.open_before)
    if new and m.reference is not None:
        # the rim of the surface the edge's face lies on (RayScene.open_along_rim)
        e = np.array(sorted(new), dtype=np.int64)
        he_m, fo_m = open_half_edges(m.merged)
        n = m.merged.n_vertices
        i = key_lookup(np.sort(he_m, 1) @ np.array([n, 1]))(e @ np.array([n, 1]))   # each new edge's half-edge
        new = set(map(tuple, e[~m.reference.open_along_rim(m.merged, he_m[i], fo_m[i], cfg.reference_gap)].tolist()))
    if new and cfg.seam_open:
        e = np.array(sorted(new), dtype=np.int64)
        he, fo = open_half_edges(m.mesh)
        he = he[m.away()[fo]]
        v = m.merged.vertices
        seam = segments_along(v[e[:, 0]], v[e[:, 1]], m.mesh.vertices[he[:, 0]], m.mesh.vertices[he[:, 1]],
                              cfg.reference_gap / 2)
        new = set(map(tuple, e[~seam].tolist()))
    res.new_open = len(new)
    return f"{res.new_open} new open edges" if res.new_open else ""


def _nonmanifold_rule(m: _Merge, res: GateResult) -> str:
    """No non-manifold edge the mesh did not have (forbid_new_nonmanifold)."""
    if not m.cfg.forbid_new_nonmanifold:
        return ""
    res.new_nonmanifold = len(_edge_set(nonmanifold_edges(m.merged)) - _edge_set(nonmanifold_edges(m.mesh)))
    return f"{res.new_nonmanifold} new non-manifold edges" if res.new_nonmanifold else ""


def _misoriented_rule(m: _Merge, res: GateResult) -> str:
    """No more edges whose two faces run the same way than the mesh had
    (forbid_new_misoriented).  Counted, not matched: restoring a face an author wound against
    its neighbour brings back that edge, while it removes as many the damage made."""
    if not m.cfg.forbid_new_misoriented:
        return ""
    before = m.mesh.cached("misoriented_edges", lambda: misoriented_edges(m.mesh))
    after = misoriented_edges(m.merged)
    if not _edge_set(after) - _edge_set(before):
        return ""
    res.new_misoriented = max(0, len(_edge_set(after)) - len(_edge_set(before)))
    return f"{res.new_misoriented} new misoriented edges" if res.new_misoriented else ""


def _off_reference_rule(m: _Merge, res: GateResult) -> str:
    """At most max_off_reference of the patch's points farther than reference_gap from the
    reference (ours), or, where the region's own faces lie farther off than that (a dense
    reference that rounds a low-poly mesh's sharp features: a marching-cubes reference of a
    rock), farther than they do: the distance that all but max_off_reference / 2 of their
    points are within.  A flip-back, which puts the region's faces back as they were, is no
    farther off than they are; a patch that lifts them off further is."""
    cfg = m.cfg
    if cfg.max_off_reference >= 1 or m.reference is None:
        return ""
    res.off_reference = float((~m.reference.within(m.points, cfg.reference_gap)).mean())
    if res.off_reference <= cfg.max_off_reference:
        return ""
    pts, _ = sample_surface(PolyMesh(m.mesh.vertices, m.mesh.faces[m.target]), cfg.n_points, np.random.default_rng(0))
    if len(pts):
        far = 4 * cfg.reference_gap
        gap = float(np.quantile(np.minimum(m.reference.distance(pts, far), far), 1 - cfg.max_off_reference / 2))
        if gap > cfg.reference_gap and (~m.reference.within(m.points, gap)).mean() <= cfg.max_off_reference:
            return ""
    return f"{100 * res.off_reference:.0f}% of the patch is off the reference"


def _inverted_rule(m: _Merge, res: GateResult) -> str:
    """No patch face turned away from the reference where the reference is near (the facing
    test, forbid_inverted).  A face of the target that the patch keeps as it is (a fill keeps
    the target and adds to it) is not the patch's doing: it was turned that way before (the
    facing verdict is deterministic per face)."""
    cfg = m.cfg
    if not cfg.forbid_inverted or m.reference is None:
        return ""
    pm, mesh = m.alone, m.mesh
    inv = inverted_faces(pm, m.reference, cfg.facing_radius, cfg.sliver_width)
    if inv.any():
        k = max(pm.faces.shape[1], mesh.faces.shape[1])
        pad = lambda f: np.pad(f, ((0, 0), (0, k - f.shape[1])), constant_values=-1)  # noqa: E731
        kept = set(map(tuple, pad(mesh.faces[m.target]).tolist()))
        inv &= ~np.array([tuple(f) in kept for f in pad(pm.faces).tolist()])
    res.inverted = int(inv.sum())
    return f"{res.inverted} patch faces turned away from the reference" if res.inverted else ""


RULES = (_overflow_rule, _boundary_rule, _open_edges_rule, _nonmanifold_rule, _misoriented_rule,
         _off_reference_rule, _inverted_rule)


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
