"""Which quantization (bits) and which frame (the region's own cube or the mesh's unit sphere)?

For real regions of the dev split (8 to 48 target faces, 30% percolation, 3-ring context) it
prints, per setting: target faces that collapse when quantized (lost from the training
signal), context vertices that share their token triple with another one (the weld in token
space cannot tell them apart), boundary vertices among those (a seam that may weld wrongly),
and the quantization step in the unit-sphere frame (the geometric error of a new vertex).

    .venv/bin/python -m bench.tokenizer_bench [--meshes 200] [--regions 4]
"""
from __future__ import annotations

import argparse

import numpy as np

from configs import DataConfig, TokenizerConfig
from polymesh.graph import region_boundary_vertices
from repair.fim.data import context_of, load_unit, mesh_paths, sample_target
from repair.fim.tokenizer import Frame, face_blocks, split_faces


def measure(regions, tcfg: TokenizerConfig) -> dict:
    lost = total = amb = nctx = bamb = nb = 0
    steps = []
    for mesh, target, context in regions:
        V = mesh.vertices
        used = np.unique(mesh.faces[np.concatenate([target, context])].ravel())
        used = used[used >= 0]
        frame = Frame.region(V[used], tcfg) if tcfg.frame == "region" else Frame.unit(tcfg)
        steps.append(frame.step())
        vt = frame.quantize(V)
        t4, _ = split_faces(mesh.faces[target])
        blocks, _, _ = face_blocks(vt, t4, tcfg.levels)
        lost += len(t4) - len(blocks)
        total += len(t4)
        cv = np.unique(mesh.faces[context].ravel())
        cv = cv[cv >= 0]
        keys = vt[cv] @ np.array([tcfg.levels ** 2, tcfg.levels, 1])
        _, inv, cnt = np.unique(keys, return_inverse=True, return_counts=True)
        shared = cnt[inv.reshape(-1)] > 1
        amb += int(shared.sum())
        nctx += len(cv)
        bd = np.intersect1d(region_boundary_vertices(mesh, target), cv)
        bamb += int(shared[np.searchsorted(cv, bd)].sum())
        nb += len(bd)
    return dict(lost=100 * lost / max(total, 1), amb=100 * amb / max(nctx, 1),
                bamb=100 * bamb / max(nb, 1), step_med=float(np.median(steps)),
                step_p90=float(np.percentile(steps, 90)))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--manifest", default="../shared/data/manifest.csv")
    ap.add_argument("--meshes", type=int, default=200)
    ap.add_argument("--regions", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    paths = mesh_paths(args.manifest, "dev")[: args.meshes]
    rng = np.random.default_rng(args.seed)
    dcfg = DataConfig(min_faces=8, max_faces=48)
    regions = []
    for p in paths:
        try:
            mesh = load_unit(str(p))
        except Exception:
            continue
        for _ in range(args.regions):
            t = sample_target(mesh, rng, dcfg)
            c = context_of(mesh, t, dcfg.w, 10 ** 6)
            if len(c) and len(t) < mesh.n_faces:
                regions.append((mesh, t, c))
    print(f"{len(regions)} regions from {len(paths)} dev meshes (8-48 target faces, w = 3)\n")
    print("| frame | bits | target faces collapsed % | ctx vertices sharing a triple % "
          "| boundary vertices sharing % | step (unit sphere) median / p90 |")
    print("|---|---|---|---|---|---|")
    for frame in ("mesh", "region"):
        for bits in (6, 7, 8):
            r = measure(regions, TokenizerConfig(bits=bits, frame=frame))
            print(f"| {frame} | {bits} | {r['lost']:.2f} | {r['amb']:.2f} | {r['bamb']:.2f} "
                  f"| {r['step_med']:.4f} / {r['step_p90']:.4f} |")


if __name__ == "__main__":
    main()
