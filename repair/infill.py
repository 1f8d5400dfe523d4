"""One region in, candidate patches out: MeshFIM on a target region of a mesh.

The target is removed, its 3-ring context tokenized in the region's frame, K candidates are
sampled in one batch (the first greedy, the rest with temperature / top-p), new vertices held
to the reference surface (repair/fim/surface.py), decoded with the weld in token space (context
vertices are reused exactly), and ranked by a stated score: boundary vertices matched (more is
better), then overflow onto the rest of the mesh above the gate's theta_ovf or not (the gate's
own test), then the one-way Chamfer distance from the patch to the reference, then overflow.
The best few are then refined on the reference (repair/refine.py: edge flips and splits within
the target's face count) and all ranked again.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from configs import GateConfig, SamplingConfig
from polymesh import PolyMesh
from polymesh.graph import region_boundary_vertices
from polymesh.orient import orient_coherently
from polymesh.proximity import distance_near
from polymesh.sampling import sample_surface
from polymesh.triangulate import triangulate

from .fit import fit_patch, locator_spacing, reference_locator
from .gate import Patch, face_budget, overflow_ratio
from .refine import refine_patch, rim_edges_of

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "meshfim-tiny.pt"


@dataclass
class Scored:
    patch: Patch
    matched: int
    boundary: int
    overflow: float
    chamfer: float
    overflows: bool = False       # overflow above the gate's theta_ovf (the gate would reject it)

    def key(self):
        return (-self.matched, self.overflows, self.chamfer, self.overflow)


def own_border(mesh: PolyMesh, target: np.ndarray, reference: PolyMesh, gap: float) -> bool:
    """Has the target an open edge of the mesh along the reference's rim (within `gap`): a
    border the surface has of its own (a sheet's edge), not a hole's?"""
    from polymesh import graph
    from polymesh.rays import RayScene

    he, face = graph.open_half_edges(mesh)
    he = he[np.isin(face, target)]
    return bool(len(he)) and bool(RayScene(reference).along_rim(mesh.vertices, he, gap).any())


def rim_borders(mesh: PolyMesh, ex, reference: PolyMesh, gap: float):
    """For the front grammar: is the edge between two vertex triples of the example `ex` (a
    context vertex's, or a new vertex's cell centre) along the reference's rim within `gap`?
    A patch's border block then follows the border the surface has of its own."""
    from polymesh.rays import RayScene

    scene = RayScene(reference)
    cand = {tuple(int(x) for x in t): int(v) for t, v in zip(ex.cand.tolist(), ex.ctx_vid.tolist())}
    seen: dict = {}

    def at(t) -> np.ndarray:
        v = cand.get(tuple(t))
        return mesh.vertices[v] if v is not None else ex.frame.dequantize(np.asarray(t))

    def along(a, b) -> bool:
        if (a, b) not in seen:
            seen[(a, b)] = bool(scene.along_rim(np.stack([at(a), at(b)]), np.array([[0, 1]]), gap)[0])
        return seen[(a, b)]

    return along


class MeshFIMRepairer:
    """Loads the model once (a Ray actor holds one); `candidates` gives ranked patches."""

    def __init__(self, weights: str | Path | None = None, device: str = "cpu", threads: int | None = None,
                 sampling: SamplingConfig = SamplingConfig()):
        import torch

        from .fim.sample import Sampler
        from .fim.train import load_checkpoint

        if threads:
            torch.set_num_threads(threads)
        path = Path(weights) if weights else DEFAULT_WEIGHTS
        if not path.exists():
            raise FileNotFoundError(f"MeshFIM weights not found: {path}")
        self.model, self.cfgs, _ = load_checkpoint(path, device)
        self.model.eval()
        self.sampling = sampling
        self.sampler = Sampler.from_config(self.model, sampling, order=self.cfgs["tokenizer"].order)
        self.device = device
        self.path = path

    def with_sampling(self, **kw) -> "MeshFIMRepairer":
        """The same loaded model with other sampling settings (no reload)."""
        from .fim.sample import Sampler

        other = object.__new__(MeshFIMRepairer)
        other.__dict__.update(self.__dict__)
        other.sampling = self.sampling.override(**kw)
        other.sampler = Sampler.from_config(self.model, other.sampling, order=self.cfgs["tokenizer"].order)
        return other

    def _surface(self, mesh: PolyMesh, target, ctx, reference: PolyMesh, r_tris, ex):
        """The reference's token cells near the region (target and context, box grown by
        `reference_margin`); context triples added for a model that names them by value."""
        from .fim.surface import SurfaceCells

        f = mesh.faces[np.concatenate([target, ctx])]
        p = mesh.vertices[np.unique(f[f >= 0])]
        lo, hi = p.min(0), p.max(0)
        grow = self.sampling.reference_margin * float((hi - lo).max()) + 2 * ex.frame.step()
        extra = None if self.cfgs["model"].pointer else ex.frame.quantize(p)
        return SurfaceCells.of(reference, ex.frame, lo - grow, hi + grow, extra, r_tris)

    @staticmethod
    def _locator(mesh: PolyMesh, target, ctx, reference: PolyMesh, r_tris):
        """The reference near the region (its box grown by its size) for every candidate's
        fit, samples a quarter of the region's median edge apart."""
        f = mesh.faces[np.concatenate([target, ctx])]
        p = mesh.vertices[np.unique(f[f >= 0])]
        lo, hi = p.min(0), p.max(0)
        grow = float((hi - lo).max())
        return reference_locator(reference.vertices, r_tris, lo - grow, hi + grow,
                                 locator_spacing(mesh.vertices, mesh.faces[target]))

    def candidates(self, mesh: PolyMesh, target: np.ndarray, reference: PolyMesh, k: int = 8,
                   seed: int = 0, gate_cfg: GateConfig = GateConfig(), context: np.ndarray | None = None) -> list[Scored]:
        """Ranked candidate patches for `target` (all unit-sphere frame)."""
        import torch

        from .fim.data import build_example, collate, context_of
        from .fim.tokenizer import decode
        from .fim.train import to_torch

        dcfg, tcfg, mcfg = self.cfgs["data"], self.cfgs["tokenizer"], self.cfgs["model"]
        target = np.unique(np.asarray(target, dtype=np.int64))
        rng = np.random.default_rng(seed)
        ctx = context_of(mesh, target, dcfg.w, dcfg.max_ctx_faces) if context is None else context
        if len(ctx) == 0:        # a whole separate part: nothing to infill from
            return []
        ex, clouds = build_example(mesh, target, ctx, tcfg, dcfg, mcfg.n_queries, rng, augment=False,
                                   reference=reference, with_target=False)
        b = to_torch(collate([(ex, clouds)], tcfg.levels, with_labels=False, pointer=mcfg.pointer), self.device)
        sc = self.sampling
        # the decoder stops within the gate's face budget, which would refuse a longer patch
        max_faces = min(mcfg.max_tgt_faces, max(sc.min_face_budget, int(sc.face_budget * len(target))),
                        face_budget(len(target), gate_cfg))
        r_tris, _ = triangulate(reference)
        surface = self._surface(mesh, target, ctx, reference, r_tris, ex) if sc.on_reference else None
        borders = True
        if sc.borders_on_rim and self.sampler.front:
            borders = own_border(mesh, target, reference, gate_cfg.reference_gap) and \
                rim_borders(mesh, ex, reference, gate_cfg.reference_gap)
        torch.manual_seed(seed)
        runs = self.sampler.generate(b, k=1, temperature=0.0, max_faces=max_faces, seed=seed, surface=surface,
                                     borders=borders)
        if k > 1:
            runs += self.sampler.generate(b, k=k - 1, temperature=sc.temperature, top_p=sc.top_p,
                                          max_faces=max_faces, seed=seed + 1, surface=surface, borders=borders)
        bd = region_boundary_vertices(mesh, target)
        rest = np.ones(mesh.n_faces, bool)
        rest[target] = False
        rest[ctx] = False
        K = PolyMesh(mesh.vertices, mesh.faces[rest])
        kept = mesh.faces[np.setdiff1d(np.arange(mesh.n_faces), target)]
        decoded = []
        for i, r in enumerate(runs):
            nv, faces = decode(r["blocks"], ex, mesh.vertices)
            if len(faces) == 0:
                continue
            if sc.orient:       # the model chooses each face's winding too; the rim decides it
                faces, _ = orient_coherently(faces, kept)
            if surface is not None:
                nv = surface.onto(nv, ex.frame.step())
            decoded.append((i, r, nv, faces, int(np.isin(bd, faces).sum())))
        # the fit cannot change how many boundary vertices a candidate uses, the first key of
        # the ranking: only the candidates that use the most are fitted
        most = max((d[-1] for d in decoded), default=0)
        locator = self._locator(mesh, target, ctx, reference, r_tris) if decoded else None
        out = []
        for i, r, nv, faces, matched in decoded:
            if sc.fit_iterations > 0 and matched == most:
                nv, _, _ = fit_patch(mesh.vertices, nv, faces, locator, iterations=sc.fit_iterations,
                                     density=sc.fit_density)
            p = Patch(nv, faces, "meshfim", {"candidate": i, "ended": bool(r["ended"]), "stuck": bool(r["stuck"]),
                                            "faces": int(len(faces))})
            s = self._score(mesh, p, matched, len(bd), K, locator, reference, r_tris, gate_cfg, seed)
            if s is not None:
                out.append(s)
        out.sort(key=Scored.key)
        if sc.refine_candidates > 0 and out:
            # the best few laid out again where the reference says (repair/refine.py), then all
            # re-ranked; a refined patch replaces its candidate only if it scores better
            budget = max(1, int(sc.refine_budget * len(target)))
            for j, s in enumerate(out[:sc.refine_candidates]):
                nv, faces, before, after = refine_patch(mesh.vertices, s.patch.vertices, s.patch.faces,
                                                        rim_edges_of(s.patch.faces, kept), locator, budget,
                                                        density=sc.fit_density)
                if not after < before:
                    continue
                p = Patch(nv, faces, "meshfim", {**s.patch.info, "faces": int(len(faces)), "refined": True})
                r = self._score(mesh, p, s.matched, s.boundary, K, locator, reference, r_tris, gate_cfg, seed)
                if r is not None and r.key() < s.key():
                    out[j] = r
            out.sort(key=Scored.key)
        return out

    @staticmethod
    def _score(mesh, patch, matched, boundary, K, locator, reference, r_tris, gate_cfg, seed) -> Scored | None:
        """The stated score of one candidate (overflow and Chamfer from 500 points on it)."""
        pm = PolyMesh(np.concatenate([mesh.vertices, patch.vertices]), patch.faces)
        pts, _ = sample_surface(pm, 500, np.random.default_rng(seed))
        if len(pts) == 0:
            return None
        ovf = overflow_ratio(pts, K, gate_cfg.eps_ovf)
        ch = float(distance_near(pts, locator, reference.vertices, r_tris).mean())
        return Scored(patch, matched, boundary, ovf, ch, ovf > gate_cfg.theta_ovf)


def hole_target(mesh: PolyMesh, target: np.ndarray, context: np.ndarray, holed: np.ndarray,
                rings: int) -> tuple[np.ndarray, np.ndarray]:
    """MeshFIM's (target, context) in a region at a hole (ours): the region's faces along the
    hole (`holed`, per face) and `rings` BFS rings around them within the region, with the
    rest of the region added to the context the patch is welded to; the region as it is where
    none of its faces is along a hole, or with rings = -1."""
    from polymesh.graph import grow

    target = np.asarray(target, dtype=np.int64)
    seeds = target[np.asarray(holed)[target]]
    if rings < 0 or len(seeds) == 0:
        return target, np.asarray(context, dtype=np.int64)
    inside = np.zeros(mesh.n_faces, bool)
    inside[target] = True
    sub = grow(mesh, seeds, rings, within=inside)
    return sub, np.union1d(context, np.setdiff1d(target, sub))


class InfillError(ValueError):
    """A target that cannot be infilled (one line, for the command's exit code 2)."""


def check_target(mesh: PolyMesh, target) -> np.ndarray:
    """The target as sorted unique face ids, or an InfillError saying what is wrong with it."""
    from polymesh.graph import is_connected

    from .fim.data import context_of

    target = np.asarray(target, dtype=np.int64).reshape(-1)
    if len(target) == 0:
        raise InfillError("no target faces given")
    bad = target[(target < 0) | (target >= mesh.n_faces)]
    if len(bad):
        raise InfillError(f"face ids out of range (the mesh has {mesh.n_faces} faces): {bad[:5].tolist()}")
    target = np.unique(target)
    if len(target) >= mesh.n_faces:
        raise InfillError("the target is the whole mesh: there is no context to infill from")
    if not is_connected(mesh, target):
        raise InfillError("the target faces are not one connected region (over shared edges)")
    if len(context_of(mesh, target, 1, mesh.n_faces)) == 0:
        raise InfillError("the target is a whole separate part of the mesh: there is no context to infill from")
    return target


def infill(mesh: PolyMesh, target, reference: PolyMesh, repairer: MeshFIMRepairer | None = None,
           k: int = 8, seed: int = 0) -> tuple[PolyMesh, Scored]:
    """Replace `target` (face ids, the file's order) by the best of k MeshFIM candidates.

    Input coordinates in and out: every face outside the target and every input vertex is kept
    exactly (same coordinates, same order); the patch's new vertices and faces are appended."""
    from polymesh.transform import Similarity, used_vertices

    from .gate import apply

    target = check_target(mesh, target)
    repairer = repairer or MeshFIMRepairer()
    frame = Similarity.unit_sphere(np.concatenate([used_vertices(reference), used_vertices(mesh)]))
    mesh_u, ref_u = frame.apply_mesh(mesh), frame.apply_mesh(reference)
    cands = repairer.candidates(mesh_u, target, ref_u, k=k, seed=seed)
    if not cands:
        raise InfillError("MeshFIM produced no face for this region")
    best = cands[0]
    patch = Patch(frame.invert(best.patch.vertices), best.patch.faces, "meshfim", best.patch.info)
    return apply(mesh, [(target, patch)]), best
