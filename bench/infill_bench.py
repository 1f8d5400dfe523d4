"""The local-editing benchmark of the paper's main table, on the dev split.

Each dev mesh gets Gaussian vertex noise (sigma 0.004 on its unit box, so its faces differ from
the clean reference) and 4 random target regions (8 to 48 faces, 30% percolation, 3-ring
context).  Each method regenerates each region; the paper's metrics (repair/metrics.py) are
computed against the clean mesh:

- MeshFIM (the shipped weights or --weights), K candidates, the best by the stated score;
- Liepa: the target removed and its loops filled (no training);
- Modified Butterfly: one level of global subdivision, the target's children kept (no training);
- no edit: the target itself (the reference for OvR and A-Overflow);
- target fitted: the target's own faces, its vertices off the boundary fitted to the reference
  (repair/fit.py, the step MeshFIM's candidates also get): what that fit alone does.

    .venv/bin/python -m bench.infill_bench [--meshes 20] [--regions 4] [--samples 8] [--weights CKPT]
                                           [--ablate] [--sampling NAME=VALUE ...] [--compare LABEL=CKPT ...]

--ablate adds MeshFIM rows that each change one decoding choice of the default (K = 1; no
done signal, i.e. neither cover_boundary nor stop_when_closed; block order off, so decoding
can loop; new vertices not held to the reference surface; not fitted; each face's winding as the
model decoded it), with six diagnostics per row: regions whose patch ended by [eos], patches
that stopped at a dead end (a slot where the grammar allowed nothing), patches that repeat a face, patches wound coherently with the mesh around them (no edge traversed
twice the same way), faces and new vertices per patch.
--compare adds one MeshFIM row per checkpoint (same decoding, same regions): how the training
choices of bench/train_ablation.py compare after the same budget.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from bench.detection_bench import dev_meshes
from configs import DataConfig
from pipeline.cli import parse_settings
from polymesh import PolyMesh, load
from polymesh.graph import region_boundary_vertices
from polymesh.graph import half_edges
from polymesh.sampling import sample_surface
from polymesh.transform import Similarity
from polymesh.triangulate import triangulate
from repair.fim.data import context_of, sample_target
from repair.butterfly import butterfly_patch
from repair.fit import fit_patch, patch_locator
from repair.fill import fill_region
from repair.metrics import N_GT, aggregate, score_sample


def repeats_a_face(faces: np.ndarray) -> bool:
    """Two faces of the patch on the same vertex set (the loop of a decoder that repeats itself)."""
    keys = {tuple(sorted(int(x) for x in f if x >= 0)) for f in np.asarray(faces)}
    return len(keys) < len(faces)


def wound_coherently(kept_faces: np.ndarray, patch_faces: np.ndarray) -> bool:
    """No edge traversed twice the same way in the mesh with the patch welded in: the patch's
    faces are wound like each other and like the faces around them."""
    he = np.concatenate([half_edges(kept_faces)[0], half_edges(patch_faces)[0]])
    return len(np.unique(he, axis=0)) == len(he)


def fitted_target(mesh: PolyMesh, target: np.ndarray, reference: PolyMesh):
    """The target's own faces with its vertices off the boundary fitted to the reference
    (repair/fit.py, no model): what the fit alone does.  (new vertices, faces)"""
    f = mesh.faces[target]
    inner = np.setdiff1d(np.unique(f[f >= 0]), region_boundary_vertices(mesh, target))
    remap = np.arange(mesh.n_vertices)
    remap[inner] = mesh.n_vertices + np.arange(len(inner))
    faces = np.where(f >= 0, remap[np.maximum(f, 0)], -1)
    tris, _ = triangulate(reference)
    nv, _, _ = fit_patch(mesh.vertices, mesh.vertices[inner], faces,
                         patch_locator(mesh.vertices, mesh.faces[target], reference.vertices, tris))
    return nv, faces


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--meshes", type=int, default=20)
    ap.add_argument("--regions", type=int, default=4)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--sigma", type=float, default=0.004)
    ap.add_argument("--no-meshfim", action="store_true")
    ap.add_argument("--ablate", action="store_true", help="MeshFIM rows changing one decoding choice each")
    ap.add_argument("--sampling", action="append", default=[], metavar="NAME=VALUE",
                    help="a SamplingConfig field for the MeshFIM rows (repeatable)")
    ap.add_argument("--compare", action="append", default=[], metavar="LABEL=CKPT",
                    help="a MeshFIM row with these weights, the same decoding (repeatable)")
    args = ap.parse_args(argv)
    variants = {}          # row name -> (repairer, K)
    if not args.no_meshfim:
        from repair.infill import MeshFIMRepairer
        base = MeshFIMRepairer(args.weights)
        if args.sampling:
            base = base.with_sampling(**parse_settings(args.sampling))
        variants["MeshFIM"] = (base, args.samples)
        for item in args.compare:
            label, _, ckpt = item.partition("=")
            other = MeshFIMRepairer(ckpt, sampling=base.sampling)
            variants[f"MeshFIM, {label}"] = (other, args.samples)
        if args.ablate:
            variants["MeshFIM, K = 1"] = (base, 1)
            variants["MeshFIM, no done signal"] = (base.with_sampling(cover_boundary=False, stop_when_closed=False),
                                                   args.samples)
            variants["MeshFIM, block order off (can loop)"] = (base.with_sampling(strict_order=False),
                                                                args.samples)
            variants["MeshFIM, not held to the reference"] = (base.with_sampling(on_reference=False),
                                                               args.samples)
            variants["MeshFIM, not fitted to the reference"] = (base.with_sampling(fit_iterations=0),
                                                                 args.samples)
            variants["MeshFIM, winding as decoded"] = (base.with_sampling(orient=False), args.samples)
    dcfg = DataConfig(min_faces=8, max_faces=48)
    scores = {**{k: [] for k in variants}, "Liepa": [], "Butterfly": [], "no edit": [], "target fitted": []}
    diag = {k: {"ended": 0, "repeat": 0, "faces": 0, "new": 0, "coherent": 0, "stuck": 0} for k in variants}
    interior = 0           # target vertices off the boundary, summed over regions
    secs = {k: 0.0 for k in scores}
    paths = dev_meshes(Path(args.data), args.meshes)
    for i, p in enumerate(paths):
        rng = np.random.default_rng(7000 + i)
        clean = load(p)
        lo, hi = clean.vertices.min(0), clean.vertices.max(0)
        noisy = PolyMesh(clean.vertices + rng.normal(0, args.sigma * float((hi - lo).max()), clean.vertices.shape),
                         clean.faces)
        fr = Similarity.unit_sphere(clean.vertices)
        gt_u, mesh_u = fr.apply_mesh(clean), fr.apply_mesh(noisy)
        tree = cKDTree(sample_surface(gt_u, N_GT, rng)[0])
        for j in range(args.regions):
            for _ in range(20):       # a region of 8+ faces with a context (small parts give fewer)
                target = np.unique(sample_target(mesh_u, rng, dcfg))
                context = context_of(mesh_u, target, dcfg.w, 10 ** 6)
                if len(target) >= dcfg.min_faces and len(context):
                    break
            else:
                continue
            seed = 100 * i + j
            tv = np.unique(mesh_u.faces[target][mesh_u.faces[target] >= 0])
            interior += len(np.setdiff1d(tv, region_boundary_vertices(mesh_u, target)))
            t = time.perf_counter()
            scores["no edit"].append(score_sample(gt_u, mesh_u, target, context, np.zeros((0, 3)),
                                                  mesh_u.faces[target], seed=seed, gt_tree=tree))
            secs["no edit"] += time.perf_counter() - t
            t = time.perf_counter()
            nv, faces = fitted_target(mesh_u, target, gt_u)
            secs["target fitted"] += time.perf_counter() - t
            scores["target fitted"].append(score_sample(gt_u, mesh_u, target, context, nv, faces, seed=seed,
                                                        gt_tree=tree))
            t = time.perf_counter()
            lp = fill_region(mesh_u, target)
            secs["Liepa"] += time.perf_counter() - t
            scores["Liepa"].append(score_sample(gt_u, mesh_u, target, context,
                                                np.zeros((0, 3)) if lp is None else lp.vertices,
                                                np.zeros((0, 3), np.int64) if lp is None else lp.faces,
                                                seed=seed, gt_tree=tree))
            t = time.perf_counter()
            bf = butterfly_patch(mesh_u, target)
            secs["Butterfly"] += time.perf_counter() - t
            scores["Butterfly"].append(score_sample(gt_u, mesh_u, target, context, bf.vertices, bf.faces,
                                                    seed=seed, gt_tree=tree))
            for name, (rep, k) in variants.items():
                t = time.perf_counter()
                cands = rep.candidates(mesh_u, target, gt_u, k=k, seed=seed)
                secs[name] += time.perf_counter() - t
                best = cands[0].patch if cands else None
                if best is not None:
                    d = diag[name]
                    d["ended"] += bool(best.info["ended"])
                    d["stuck"] += bool(best.info["stuck"])
                    d["repeat"] += repeats_a_face(best.faces)
                    d["faces"] += len(best.faces)
                    d["new"] += len(best.vertices)
                    kept = np.setdiff1d(np.arange(mesh_u.n_faces), target)
                    d["coherent"] += wound_coherently(mesh_u.faces[kept], best.faces)
                scores[name].append(score_sample(gt_u, mesh_u, target, context,
                                                 np.zeros((0, 3)) if best is None else best.vertices,
                                                 np.zeros((0, 3), np.int64) if best is None else best.faces,
                                                 seed=seed, gt_tree=tree))
        print(f"\r{i + 1}/{len(paths)} meshes", end="", flush=True)
    print()
    n = len(scores["no edit"])
    print(f"{n} regions from {len(paths)} dev meshes (8-48 faces, sigma {args.sigma}, K = {args.samples})\n")
    cols = ["PMR", "A-VMR", "O-CDIR", "CD-PR", "#F-Inc", "OvR", "A-Overflow"]
    print("| method | " + " | ".join(cols) + " | s/region |")
    print("|---|" + "---|" * (len(cols) + 1))
    for name, sc in scores.items():
        if not sc:
            continue
        row = aggregate(sc)
        print(f"| {name} | " + " | ".join(f"{row[c]:.2f}" for c in cols) + f" | {secs[name] / len(sc):.2f} |")
    if variants:
        print("\n| MeshFIM decoding | ended by [eos] % | at a dead end % | repeats a face % "
              "| wound coherently % | faces per patch | new vertices per patch |")
        print("|---|---|---|---|---|---|---|")
        for name, d in diag.items():
            m = max(1, len(scores[name]))
            print(f"| {name} | {100 * d['ended'] / m:.1f} | {100 * d['stuck'] / m:.1f} | {100 * d['repeat'] / m:.1f} "
                  f"| {100 * d['coherent'] / m:.1f} | {d['faces'] / m:.1f} "
                  f"| {d['new'] / m:.1f} |")
        print(f"(the targets: {interior / max(1, n):.1f} vertices off the boundary per region)")
    ne = aggregate(scores["no edit"])
    print(f"\nno-edit reference: OvR {ne['OvR no-edit']:.2f}, A-Overflow {ne['A-Overflow no-edit']:.2f}")


if __name__ == "__main__":
    main()
