"""The paper's local-editing metrics (Appendix A), exactly as defined there.

Per sample s (all in the unit-sphere frame): the exposed boundary vertices V_d and the
generated vertices; r(s) = |matched| / |V_d| with matching within tau = 1e-6; the one-way
Chamfer distances CD(T -> G) and CD(P -> G) (20,000 points on the patch or target, 100,000 on
the ground truth G, nearest sample); the face counts; the overflow ratio O(s), the share of
patch points within eps_ovf = 1/256 of the residual faces (the mesh minus target and context),
and the same for the no-edit reference (the target itself as the patch).

Over the test set: PMR = mean 1[r = 1]; A-VMR = mean r; O-CDIR and #F-Inc over the
perfect-match subset; CD-PR = mean 1[CD(P -> G) < CD(T -> G)]; OvR = share with O > theta_ovf
(0.01); A-Overflow = mean O over that share.  Percentages are returned as percentages.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from polymesh import PolyMesh
from polymesh.graph import region_boundary_vertices
from polymesh.sampling import sample_surface
from .gate import overflow_ratio

TAU = 1e-6
N_GT, N_PATCH = 100_000, 20_000
EPS_OVF, THETA_OVF = 1 / 256, 0.01


@dataclass
class SampleScore:
    matched: int
    boundary: int
    cd_target: float
    cd_generated: float
    faces_target: int
    faces_generated: int
    overflow: float
    overflow_noedit: float

    @property
    def r(self) -> float:
        return self.matched / self.boundary if self.boundary else 1.0

    def to_json(self) -> dict:
        return asdict(self)


def one_way_chamfer(points: np.ndarray, gt_tree: cKDTree) -> float:
    """CD(A -> G): mean distance from A's samples to the nearest sample of G."""
    if len(points) == 0:
        return float("inf")
    return float(gt_tree.query(points)[0].mean())


def score_sample(gt: PolyMesh, mesh: PolyMesh, target, context, new_vertices: np.ndarray,
                 patch_faces: np.ndarray, seed: int = 0, gt_tree: cKDTree | None = None,
                 n_gt: int = N_GT, n_patch: int = N_PATCH, tau: float = TAU, eps_ovf: float = EPS_OVF) -> SampleScore:
    """One region: `mesh` is the (perturbed) input, `target`/`context` face ids of it, the patch
    indexes mesh vertices then `new_vertices`.  `gt_tree` (a KD-tree on n_gt samples of gt)
    may be passed to share it between the regions of one mesh."""
    rng = np.random.default_rng(seed)
    target = np.unique(np.asarray(target, dtype=np.int64))
    context = np.asarray(context, dtype=np.int64)
    if gt_tree is None:
        gt_tree = cKDTree(sample_surface(gt, n_gt, rng)[0])
    allv = np.concatenate([mesh.vertices, np.asarray(new_vertices, dtype=np.float64).reshape(-1, 3)])
    pf = np.asarray(patch_faces, dtype=np.int64)
    patch = PolyMesh(allv, pf.reshape(len(pf), -1) if len(pf) else np.zeros((0, 3), np.int64))
    bd = region_boundary_vertices(mesh, target)
    used = np.unique(pf[pf >= 0]) if len(pf) else np.zeros(0, np.int64)
    if len(bd) and len(used):
        d, _ = cKDTree(allv[used]).query(mesh.vertices[bd])
        matched = int((d < tau).sum())
    else:
        matched = 0
    tgt_mesh = PolyMesh(mesh.vertices, mesh.faces[target])
    p_pts = sample_surface(patch, n_patch, rng)[0] if len(pf) else np.zeros((0, 3))
    t_pts = sample_surface(tgt_mesh, n_patch, rng)[0]
    rest = np.ones(mesh.n_faces, bool)
    rest[target] = False
    rest[context] = False
    residual = PolyMesh(mesh.vertices, mesh.faces[rest])
    return SampleScore(matched, int(len(bd)), one_way_chamfer(t_pts, gt_tree), one_way_chamfer(p_pts, gt_tree),
                       int(len(target)), int(len(pf)), overflow_ratio(p_pts, residual, eps_ovf),
                       overflow_ratio(t_pts, residual, eps_ovf))


def aggregate(scores: list[SampleScore], theta_ovf: float = THETA_OVF) -> dict:
    """The paper's table row (percentages), plus the no-edit reference for OvR and A-Overflow."""
    n = len(scores)
    if n == 0:
        return {}
    r = np.array([s.r for s in scores])
    perfect = [s for s in scores if s.r == 1.0]
    cdir = [(s.cd_target - s.cd_generated) / s.cd_target for s in perfect if s.cd_target > 0]
    finc = [(s.faces_generated - s.faces_target) / s.faces_target for s in perfect if s.faces_target]
    ov = np.array([s.overflow for s in scores])
    ov0 = np.array([s.overflow_noedit for s in scores])

    def a_over(o):
        big = o[o > theta_ovf]
        return float(100 * big.mean()) if len(big) else 0.0

    return {
        "N": n,
        "PMR": float(100 * (r == 1.0).mean()),
        "A-VMR": float(100 * r.mean()),
        "O-CDIR": float(100 * np.mean(cdir)) if cdir else 0.0,
        "CD-PR": float(100 * np.mean([s.cd_generated < s.cd_target for s in scores])),
        "#F-Inc": float(100 * np.mean(finc)) if finc else 0.0,
        "OvR": float(100 * (ov > theta_ovf).mean()),
        "A-Overflow": a_over(ov),
        "OvR no-edit": float(100 * (ov0 > theta_ovf).mean()),
        "A-Overflow no-edit": a_over(ov0),
    }
