"""MeshFIM against the classical hole fills, region by region: the hole regions the first
round finds on a repair-bench set (`bench/repair_bench.py`'s `set/` folder: `in/`, `refs/`,
`truth.json`), each one given to MeshFIM (one row per checkpoint) and to the graft (which
collapses and decimates its piece within the face budget) and Liepa's fill, every candidate
through the gate as the rounds would; the first that passes stands for its repairer.

Printed per repairer: the regions it fixes, its faces per target face, its one-way Chamfer
distance (mean distance of 2,000 points on the patch to the reference, unit-sphere frame) and
its seconds per region (MeshFIM's target: the region's faces along the hole and
`RoundsConfig.fim_hole_rings` rings, as the rounds give it); then, per MeshFIM row, on the regions where MeshFIM and the graft
both pass: where MeshFIM's patch is nearer the reference with no more faces.

    .venv/bin/python -m bench.fim_bench --set bench_out/repair/set [--meshes N]
                                        [--compare LABEL=CKPT[@name=value,...] ...] [--out regions.jsonl]

Without --compare the one MeshFIM row is the shipped weights; `@name=value` sets that row's
SamplingConfig (e.g. `front=ckpt.pt@close_in_budget=true`), the same weights once per row.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from configs import DetectConfig, GateConfig, RegionConfig, RoundsConfig, SamplingConfig
from detection.detect import detect
from detection.regions import extract_regions
from pipeline.rounds import hole_faces, propose
from polymesh import PolyMesh, load
from polymesh.sampling import sample_surface
from polymesh.transform import Similarity, used_vertices
from repair import gate as gate_mod
from repair.infill import hole_target
from repair.reference import ReferenceQueries

CLASSICAL = ("graft", "liepa")


def chamfer(mesh_u: PolyMesh, patch, ref_q: ReferenceQueries, seed: int) -> float:
    """Mean distance from 2,000 points on the patch to the reference."""
    pm = PolyMesh(np.concatenate([mesh_u.vertices, patch.vertices]), patch.faces)
    pts, _ = sample_surface(pm, 2000, np.random.default_rng(seed))
    return float(ref_q.distance(pts, 1.0).mean()) if len(pts) else float("nan")


def first_passing(name, mesh_u, target, context, ref_u, ref_q, gate_cfg, cfg, meshfim, seed):
    """(patch that passed or None, reason of the first refusal, seconds, MeshFIM candidates
    that reached [eos])."""
    t = time.perf_counter()
    patches = propose(name, mesh_u, target, context, ref_u, ref_q, gate_cfg, cfg, meshfim, seed) or []
    ended = sum(bool(p.info.get("ended")) for p in patches if "seal_faces" not in p.info)
    reason = "no candidate" if not patches else None
    for p in patches:
        res, welded = gate_mod.check(mesh_u, target, context, p, ref_q, gate_cfg, seed=seed)
        if res.ok:
            return welded, None, time.perf_counter() - t, ended
        reason = reason or res.reason
    return None, reason, time.perf_counter() - t, ended


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", type=Path, required=True)
    ap.add_argument("--meshes", type=int, default=0, help="the first N hole meshes (0: all)")
    ap.add_argument("--compare", action="append", default=[], metavar="LABEL=CKPT[@name=value,...]",
                    help="a MeshFIM row: a checkpoint, and SamplingConfig settings for it "
                         "(e.g. front=ckpt.pt@close_in_budget=true)")
    ap.add_argument("--out", type=Path, default=None, help="one JSON line per region and repairer")
    ap.add_argument("--hole-rings", type=int, default=RoundsConfig().fim_hole_rings,
                    help="MeshFIM's target at a hole: the faces along it and this many rings (-1: the region)")
    args = ap.parse_args(argv)
    from repair.infill import DEFAULT_WEIGHTS, MeshFIMRepairer

    rows = {}
    for item in args.compare or [f"shipped={DEFAULT_WEIGHTS}"]:
        label, _, ckpt = item.partition("=")
        ckpt, _, opts = ckpt.partition("@")      # CKPT@name=value,...: SamplingConfig settings
        kw = {k: json.loads(v) for k, v in (o.split("=", 1) for o in opts.split(",") if o)}
        rows[f"meshfim {label}"] = MeshFIMRepairer(ckpt, sampling=SamplingConfig().override(**kw))
    det_cfg, reg_cfg, gate_cfg = DetectConfig(), RegionConfig(), GateConfig()
    cfg = RoundsConfig(fim_hole_rings=args.hole_rings)
    truth = json.loads((args.set / "truth.json").read_text())
    names = [n for n, t in truth.items() if t["kind"] == "hole"]
    names = names[:args.meshes] if args.meshes else names
    results = []                       # (region key, repairer, passed, faces, target faces, chamfer, seconds)
    out = args.out.open("w") if args.out else None
    for i, n in enumerate(names):
        mesh = load(args.set / "in" / n)
        ref = load(next((args.set / "refs").glob(Path(n).stem + ".*")))
        frame = Similarity.unit_sphere(np.concatenate([used_vertices(ref), used_vertices(mesh)]))
        mesh_u, ref_u = frame.apply_mesh(mesh), frame.apply_mesh(ref)
        ref_q = ReferenceQueries(ref_u)
        det = detect(mesh, ref, det_cfg)
        holed = hole_faces(mesh_u, ref_q, gate_cfg.reference_gap)
        for gi, grp in enumerate(extract_regions(mesh_u, det.clusters, reg_cfg)):
            if not holed[np.asarray(grp.target)].any():
                continue
            seed = 1000 * i + gi
            region, region_ctx = np.asarray(grp.target), np.asarray(grp.context)
            for name in [*CLASSICAL, *rows]:
                fim = rows.get(name)
                target, context = region, region_ctx
                if fim:                    # the rounds' MeshFIM target at a hole (RoundsConfig.fim_hole_rings)
                    target, context = hole_target(mesh_u, region, region_ctx, holed, cfg.fim_hole_rings)
                welded, reason, secs, ended = first_passing("meshfim" if fim else name, mesh_u, target, context,
                                                            ref_u, ref_q, gate_cfg, cfg, fim, seed)
                rec = {"mesh": n, "region": gi, "repairer": name, "target_faces": int(len(target)),
                       "passed": welded is not None, "reason": reason, "seconds": round(secs, 2)}
                if fim:
                    rec["ended"] = ended
                if welded is not None:
                    rec["faces"] = int(len(welded.faces))
                    rec["chamfer"] = chamfer(mesh_u, welded, ref_q, seed)
                    rec["seal_faces"] = int(welded.info.get("seal_faces", 0))   # MeshFIM's cracks closed by Liepa
                results.append(rec)
                if out:
                    out.write(json.dumps(rec) + "\n")
                    out.flush()
        print(f"{i + 1}/{len(names)} {n}", flush=True)
    by = {}
    for r in results:
        by.setdefault(r["repairer"], []).append(r)
    n_regions = len(by.get("graft", []))
    print(f"\n{n_regions} hole regions of {len(names)} hole meshes ({args.set})")
    print("| repairer | regions fixed | faces per target face (median) | one-way Chamfer (median) | s per region |")
    print("|---|---|---|---|---|")
    for name, rs in by.items():
        ok = [r for r in rs if r["passed"]]
        fpt = np.median([r["faces"] / r["target_faces"] for r in ok]) if ok else float("nan")
        ch = np.median([r["chamfer"] for r in ok]) if ok else float("nan")
        print(f"| {name} | {len(ok)}/{len(rs)} | {fpt:.2f} | {ch:.4f} | {np.mean([r['seconds'] for r in rs]):.1f} |")
    key = lambda r: (r["mesh"], r["region"])
    graft = {key(r): r for r in by.get("graft", []) if r["passed"]}
    for name in rows:
        both = [(r, graft[key(r)]) for r in by[name] if r["passed"] and key(r) in graft]
        wins = sum(m["chamfer"] < g["chamfer"] and m["faces"] - m["target_faces"] <= g["faces"] - g["target_faces"]
                   for m, g in both)
        sealed = sum(r.get("seal_faces", 0) > 0 for r in by[name] if r["passed"])
        print(f"{name}: candidates that reached [eos]: {sum(r['ended'] for r in by[name])} of "
              f"{cfg.K * len(by[name])} ({cfg.K} per region)")
        print(f"{name}: where it and the graft both pass ({len(both)} regions), nearer the reference adding no more "
              f"faces on {wins}; {sealed} of its passing patches have cracks sealed by Liepa's fill (repair/seal.py)")
        reasons = {}
        for r in by[name]:
            if not r["passed"]:
                reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
        for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])[:6]:
            print(f"  refused: {v} x {k}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
