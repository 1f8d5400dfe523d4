"""Detection benchmark on the shared dev meshes.

For each clean dev mesh (no non-manifold or inconsistent edges, no duplicate faces) it makes a
reference (subdivided clean mesh) and five jittered copies: clean, a single flipped face, a
flipped region of 2-10 faces, a single-face hole and a hole of 2-30 faces.  It runs Alg. 1+2
and prints recall by defect kind and size, the fraction of clean meshes flagged, spurious
clusters on damaged meshes, and the median seconds per mesh split into rendering, ray casting
and clustering, with the coverage test on and off (the off figures recluster the back-face
points of the same run, which is exactly what coverage=False computes).  A clean copy that is
not clean (a closed part of the source wound inside out, `polymesh.orient.inside_out_parts`,
which a reference oriented outward rightly flags; or sliver triangles the jitter turned over)
is counted in the flagged rate and also shown apart, with the rate of the others.

    python -m bench.detection_bench --data ../shared/data --limit 180 --workers 2 --out bench_out/detection.jsonl
    python -m bench.detection_bench --limit 40 --refs REFS/remesh --out bench_out/detection-remesh.jsonl

With `--refs`, the references are dense ones made from the dev meshes by
`../shared/tools/dense_refs.py` (`--kind remesh` or `mc`), as a generator's would be.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from pipeline.cli import parse_settings

VARIANTS = [("clean", 0), ("flip", 1), ("flip", "2-10"), ("hole", 1), ("hole", "2-30")]


def dev_meshes(data: Path, limit: int | None, max_faces: int = 3000, closed: bool = False) -> list[str]:
    """The benches' dev meshes (manifold, consistently wound, at most `max_faces`), the first
    `limit` in file order; with `closed`, only those made of closed parts (no open edge)."""
    rows = [r for r in csv.DictReader(open(data / "manifest.csv"))
            if r["split"] == "dev" and r["nonmanifold_edges"] == "0" and r["inconsistent_edges"] == "0"
            and r["dup_faces"] == "0" and int(r["faces"]) <= max_faces
            and (not closed or r["boundary_edges"] == "0")]
    rows.sort(key=lambda r: r["out_file"])
    return [str(data / "meshes" / r["out_file"]) for r in rows[:limit]]


def _init_worker(core: int | None):
    if core is not None:
        os.environ["LP_NUM_THREADS"] = "1"  # llvmpipe renders on the calling thread only
        try:
            os.sched_setaffinity(0, {core % os.cpu_count()})
        except (AttributeError, OSError):
            pass


def variants(index: int, path: str, sigma: float, refs: str | None = None):
    """The reference and the five jittered copies of dev mesh `index` (deterministic; the
    copies do not depend on the reference).  The reference: the clean mesh subdivided, or with
    `refs` the file of the mesh's name in that folder (`../shared/tools/dense_refs.py`)."""
    from bench.inject import jitter, make_damaged, subdivide_reference, visible_faces
    from polymesh import load

    rng = np.random.default_rng(1000 + index)
    clean = load(path)
    ref = subdivide_reference(clean) if refs is None else load(Path(refs) / Path(path).name)
    vis = visible_faces(clean)
    for kind, size in VARIANTS:
        if isinstance(size, str):
            lo, hi = map(int, size.split("-"))
            n = int(rng.integers(lo, hi + 1))
        else:
            n = size
        if kind == "clean":
            yield kind, n, clean, ref, jitter(clean, sigma, rng), None
            continue
        made = make_damaged(clean, kind, n, rng, vis, sigma)
        if made is not None:
            yield (kind, n, clean, ref) + made


def hits(det, clusters, defect) -> list[bool]:
    """For each cluster: does its Alg. 2 region reach the defect's ground-truth faces?"""
    from configs import RegionConfig
    from detection.regions import extract_regions

    out = []
    for c in clusters:
        groups = extract_regions(det.mesh_unit, [c], RegionConfig())
        out.append(defect is not None and any(np.isin(defect.gt_faces, g.target).any() for g in groups))
    return out


def run_mesh(args):
    index, path, sigma, configs, refs = args
    from configs import DetectConfig
    from detection.cluster import cluster_points
    from detection.detect import BACKFACE, detect

    from polymesh.orient import inside_out_parts
    from polymesh.triangulate import triangle_normals

    out = []
    for kind, n, clean, ref, mesh, defect in variants(index, path, sigma, refs):
        # a clean copy that is not clean: a closed part of the source wound inside out, or
        # triangles (slivers) the jitter turned over; a flag there is no false alarm
        source = len(inside_out_parts(clean)) if kind == "clean" else 0
        turned = int(((triangle_normals(clean) * triangle_normals(mesh)).sum(1) < 0).sum()) if kind == "clean" else 0
        for name, overrides in configs.items():
            cfg = DetectConfig().override(**overrides)
            det = detect(mesh, ref, cfg, measure_all=True)
            results = {name: det.clusters}
            if cfg.support_filter:
                results[name + "+nofilter"] = det.unfiltered
            if cfg.open_rims:  # rim clusters are only ever added, nothing depends on them: exact
                results[name + "+norims"] = [c for c in det.clusters if c.source != "rim"]
            if cfg.coverage:
                bf = det.source == BACKFACE
                results[name + "+nocov"] = cluster_points(det.points[bf], cfg.eps_cls, cfg.tau_bp,
                                                          cfg.dedupe_voxel)
            for vname, clusters in results.items():
                h = hits(det, clusters, defect)
                out.append({"mesh": Path(path).name, "faces": clean.n_faces, "kind": kind, "size": n,
                            "source_inside_out": source, "jitter_turned": turned,
                            "config": vname, "flagged": bool(clusters), "detected": bool(any(h)),
                            "spurious": int(len(h) - sum(h)),
                            # per cluster: points, distinct views, reaches the defect, support,
                            # local support, source (raster, facing, rim)
                            "clusters": [[int(c.size), int(len(np.unique(det.view[c.members]))), bool(x),
                                          None if vname.endswith("+nocov") else round(float(c.support), 4),
                                          None if vname.endswith("+nocov") else round(float(c.local_support), 4),
                                          c.source]
                                         for c, x in zip(clusters, h)],
                            "timings": det.timings if vname == name else None})
    return out


def size_bin(kind: str, n: int) -> str:
    if n <= 1:
        return "1"
    if n <= 5:
        return "2-5"
    if n <= 10:
        return "6-10"
    return "11-30"


def report(rows: list[dict]) -> str:
    lines = []
    for cfg in sorted({r["config"] for r in rows}):
        rs = [r for r in rows if r["config"] == cfg]
        dmg = [r for r in rs if r["kind"] != "clean"]
        clean = [r for r in rs if r["kind"] == "clean"]
        rec = np.mean([r["detected"] for r in dmg]) if dmg else float("nan")
        fa = np.mean([r["flagged"] for r in clean]) if clean else float("nan")
        sp = np.mean([r["spurious"] > 0 for r in dmg]) if dmg else float("nan")
        lines.append(f"\n== {cfg}: recall {rec:.1%} over {len(dmg)} defects; clean flagged {fa:.1%} "
                     f"of {len(clean)}; damaged meshes with a spurious cluster {sp:.1%}")
        src = [r for r in clean if r.get("source_inside_out")]
        jit = [r for r in clean if r.get("jitter_turned") and not r.get("source_inside_out")]
        if src or jit:
            good = [r["flagged"] for r in clean if not (r.get("source_inside_out") or r.get("jitter_turned"))]
            lines.append(f"  clean copies that are not clean: {len(src)} with a closed part of the source wound inside "
                         f"out (flagged {sum(r['flagged'] for r in src)}), {len(jit)} with triangles the jitter turned "
                         f"over (flagged {sum(r['flagged'] for r in jit)}); the others flagged "
                         f"{np.mean(good) if good else float('nan'):.1%} of {len(good)}")
        lines.append(f"  {'kind':<5} {'size':>6} {'n':>5} {'recall':>8}")
        for kind in ("flip", "hole"):
            for b in ("1", "2-5", "6-10", "11-30"):
                sel = [r["detected"] for r in dmg if r["kind"] == kind and size_bin(kind, r["size"]) == b]
                if sel:
                    lines.append(f"  {kind:<5} {b:>6} {len(sel):>5} {np.mean(sel):>8.1%}")
        t = [r["timings"] for r in rs if r["timings"]]
        if t:
            med = {k: float(np.median([x[k] for x in t])) for k in t[0]}
            other = med["total"] - med["render"] - med["raycast"] - med["cluster"]
            lines.append(f"  median s/mesh: total {med['total']:.3f} = render {med['render']:.3f} + raycast "
                         f"{med['raycast']:.3f} + cluster {med['cluster']:.3f} + other {other:.3f}; "
                         f"p90 total {np.percentile([x['total'] for x in t], 90):.3f}")
    return "\n".join(lines)


def trade_table(rows: list[dict], field: int, name: str, thresholds, sizes=(10, 30, 100)) -> str:
    """Recall and clean-flag rate if clusters needed at least `sizes` points (rows) and a value
    of at least each of `thresholds` in per-cluster field `field` (columns).  Both filters act
    after DBSCAN, so a run made with them off gives the exact figures for every setting."""
    lines = []
    for cfg in sorted({r["config"] for r in rows}):
        rs = [r for r in rows if r["config"] == cfg and "clusters" in r]
        if not rs or any(len(c) <= field or c[field] is None for r in rs for c in r["clusters"]):
            continue  # older runs (and the reclustered +nocov rows for support) lack the field
        lines.append(f"\n-- {cfg}: recall / clean flagged, by minimum {name} (columns) and points (rows)")
        lines.append("  points " + "".join(f"{name[0] + '>=' + str(x):>16}" for x in thresholds))
        for n in sizes:
            cells = []
            for x in thresholds:
                keep = lambda c: c[0] >= n and c[field] >= x
                rec = np.mean([any(keep(c) and c[2] for c in r["clusters"]) for r in rs if r["kind"] != "clean"])
                fa = np.mean([any(keep(c) for c in r["clusters"]) for r in rs if r["kind"] == "clean"])
                cells.append(f"{rec:7.1%} /{fa:6.1%}")
            lines.append(f"  {n:>6} " + "".join(f"{c:>16}" for c in cells))
    return "\n".join(lines)


def tables(rows: list[dict]) -> str:
    """The report, then the trade-offs of cluster size against views and against support."""
    return "\n".join([report(rows), trade_table(rows, 1, "views", (1, 2, 3, 4, 5, 6, 8)),
                      trade_table(rows, 3, "support", (0.0, 0.01, 0.02, 0.03, 0.05, 0.1)),
                      trade_table(rows, 4, "local support", (0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4))])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--workers", type=int, default=2, help="processes, each pinned to one core")
    ap.add_argument("--sigma", type=float, default=1e-3, help="vertex jitter, fraction of the bounding radius")
    ap.add_argument("--config", action="append", default=[], metavar="NAME:k=v,k=v",
                    help="extra detection configurations to compare (default: the shipped defaults)")
    ap.add_argument("--refs", default=None,
                    help="dense references, one per dev mesh of the same file name (made by "
                         "../shared/tools/dense_refs.py; meshes without one are left out; default: the clean mesh subdivided)")
    ap.add_argument("--out", default="bench_out/detection.jsonl")
    ap.add_argument("--from-jsonl", help="only print the tables of an earlier run's JSONL")
    args = ap.parse_args(argv)
    if args.from_jsonl:
        rows = [json.loads(line) for line in open(args.from_jsonl)]
        print(tables(rows))
        return
    configs = {"default": {}}
    for spec in args.config:
        name, _, kv = spec.partition(":")
        configs[name] = parse_settings([x for x in kv.split(",") if x])
    paths = dev_meshes(Path(args.data), args.limit)
    jobs = [(i, p, args.sigma, configs, args.refs) for i, p in enumerate(paths)
            if args.refs is None or (Path(args.refs) / Path(p).name).exists()]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    from pipeline.progress import Progress  # bench may use the pipeline's progress bar

    bar = Progress(len(jobs), "detection bench")
    rows = []
    t0 = time.time()
    with open(args.out, "w") as fh:
        if args.workers > 1:
            ctx = get_context("spawn")
            pools = [ProcessPoolExecutor(1, mp_context=ctx, initializer=_init_worker, initargs=(c,))
                     for c in range(args.workers)]
            futs = [pools[i % len(pools)].submit(run_mesh, j) for i, j in enumerate(jobs)]
            for f in futs:
                res = f.result()
                rows.extend(res)
                fh.write("".join(json.dumps(r) + "\n" for r in res))
                bar.update(1)
            for p in pools:
                p.shutdown()
        else:
            _init_worker(0)
            for j in jobs:
                res = run_mesh(j)
                rows.extend(res)
                fh.write("".join(json.dumps(r) + "\n" for r in res))
                bar.update(1)
    print(f"{len(jobs)} dev meshes ({'references from ' + args.refs if args.refs else 'subdivided references'}), jitter sigma {args.sigma} of the bounding radius, "
          f"{time.time() - t0:.0f} s wall on {args.workers} worker(s), one core each")
    print(tables(rows))


if __name__ == "__main__":
    sys.exit(main())
