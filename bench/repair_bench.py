"""The repair batch on injected damage from the dev split: repair rate by the paper's criterion
and by independent checks against the clean mesh, and throughput.

For each dev mesh (no non-manifold or inconsistent edges, no duplicate faces): a reference
(the clean mesh subdivided) and one jittered damaged copy, alternating flipped faces (1-10)
and holes (1-30 faces); every fourth mesh also gives a jittered clean copy.  Then
`meshfim repair` runs on the folder and each repaired mesh is checked against its clean mesh:
no open edge the clean mesh does not have, no face wound against the clean mesh, the removed
surface covered (95% of points sampled on it within 0.01 of the output, unit-sphere frame),
the input's kept faces unchanged and in order, and the faces made within max(2 x, + 8) the faces
they replace, a hole's lost faces counted (the gate's face budget over the whole mesh).  Clean copies must come back byte-identical.
Each damaged copy's ground truth (its clean faces on its jittered vertices: the damage
undone) is run through the detector too: where the detector flags it, no repair could meet the
paper's criterion, and the rate is also printed without those meshes.

    .venv/bin/python -m bench.repair_bench [--meshes 40] [--start 0] [--workers 1] [--repairers flip,liepa]
                                           [--weights CKPT] [--sampling NAME=VALUE ...] [--region NAME=VALUE ...]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from bench.detection_bench import dev_meshes
from configs import RegionConfig, RoundsConfig, SamplingConfig
from pipeline.batch import repair_batch
from pipeline.cli import parse_settings
from polymesh import PolyMesh, load, save
from polymesh.graph import boundary_edges, directed_edges
from polymesh.proximity import distance_to_triangles
from polymesh.sampling import sample_segments, sample_surface
from polymesh.transform import Similarity
from polymesh.triangulate import triangulate


def build(paths, folder: Path, first: int = 0, refs: Path | None = None):
    """The set of `paths`, the dev meshes from index `first` on (each mesh's damage and seed
    come from its index in the dev list).  References: the clean mesh subdivided, or with
    `refs` the file of the same name there (made by `../shared/tools/dense_refs.py`; a mesh
    without one is left out)."""
    from bench.inject import jitter, make_damaged, subdivide_reference, visible_faces

    (folder / "in").mkdir(parents=True, exist_ok=True)
    (folder / "refs").mkdir(exist_ok=True)
    truth = {}
    for i, p in enumerate(paths, start=first):
        rng = np.random.default_rng(5000 + i)
        clean = load(p)
        name = Path(p).stem
        if refs is not None and not (refs / Path(p).name).exists():
            continue
        ref = subdivide_reference(clean) if refs is None else load(refs / Path(p).name)
        kind = "flip" if i % 2 == 0 else "hole"
        n = int(rng.integers(1, 11 if kind == "flip" else 31))
        made = make_damaged(clean, kind, n, rng, visible_faces(clean), 1e-3)
        if made is None:
            continue
        damaged, defect = made
        save(damaged, folder / "in" / f"{name}.obj")
        save(ref, folder / "refs" / f"{name}.ply")
        truth[f"{name}.obj"] = {"clean": p, "kind": kind, "size": n, "gt": defect.gt_faces.tolist()}
        if i % 4 == 0:
            save(jitter(clean, 1e-3, rng), folder / "in" / f"{name}__clean.obj")
            save(ref, folder / "refs" / f"{name}__clean.ply")
            truth[f"{name}__clean.obj"] = {"clean": p, "kind": "clean"}
    (folder / "truth.json").write_text(json.dumps(truth, indent=1))
    return truth


def removed_faces(clean: PolyMesh, damaged: PolyMesh) -> np.ndarray:
    """The clean mesh's faces a hole deleted: those the damaged copy (the same vertex ids, the
    other faces in order) does not have.  The truth's `gt` are the damaged copy's faces around
    the hole, the faces a repair region must reach, not the missing surface."""
    have = set(map(tuple, damaged.faces.tolist()))
    return np.array([i for i, f in enumerate(clean.faces.tolist()) if tuple(f) not in have], dtype=np.int64)


def independent_checks(clean: PolyMesh, damaged: PolyMesh, out: PolyMesh, truth: dict, kept: int) -> dict:
    """Checks of a repaired mesh against its clean original (vertex ids shared by construction)."""
    res = {}
    # no open edge beyond the clean mesh's: every point of the output's open edges lies within
    # 0.01 (unit-sphere frame) of an open edge of the clean mesh (a fill may close a hole at a
    # border with new vertices on the outline, so vertex ids cannot say it)
    fr = Similarity.unit_sphere(clean.vertices)
    ce, oe = boundary_edges(clean), boundary_edges(out)
    if len(oe) == 0:
        res["no_new_open"] = True
    elif len(ce) == 0:
        res["no_new_open"] = False
    else:
        cv, ov = fr.apply(clean.vertices), fr.apply(out.vertices)
        tree = cKDTree(sample_segments(cv[ce[:, 0]], cv[ce[:, 1]], 0.0025)[0])
        pts = sample_segments(ov[oe[:, 0]], ov[oe[:, 1]], 0.005)[0]
        res["no_new_open"] = bool(tree.query(pts)[0].max() <= 0.01)
    # orientation: every directed edge of the output that clean has undirected, clean has directed
    che = set(map(tuple, directed_edges(clean)[0].tolist()))
    ohe = directed_edges(out)[0].tolist()
    und = {tuple(sorted(e)) for e in che}
    res["no_inverted"] = all(tuple(e) in che for e in ohe if tuple(sorted(e)) in und)
    # the removed surface covered
    if truth["kind"] == "hole":
        gt = removed_faces(clean, damaged)
        pts, _ = sample_surface(PolyMesh(fr.apply(clean.vertices), clean.faces[gt]), 400, np.random.default_rng(0))
        ou = fr.apply_mesh(out)
        tris, _ = triangulate(ou)
        d = distance_to_triangles(pts, ou.vertices, tris)
        res["covered"] = bool((d <= 0.01).mean() >= 0.95)
    else:
        res["covered"] = True
    # the kept faces are the input's, in order
    dm = {tuple(f): i for i, f in enumerate(damaged.faces.tolist())}
    idx = [dm.get(tuple(f[:damaged.faces.shape[1]]), -1) for f in out.faces[:kept].tolist()]
    res["outside_unchanged"] = all(i >= 0 for i in idx) and idx == sorted(idx)
    # low-poly stays low-poly: the faces made at most max(2 x, + 8) what they replace, the
    # faces replaced plus, for a hole, the clean faces the damage took (the gate's default face
    # budget, over the whole mesh)
    replaced, made = damaged.n_faces - kept, out.n_faces - kept
    lost = len(removed_faces(clean, damaged)) if truth["kind"] == "hole" else 0
    res["within_budget"] = made <= max(2 * (replaced + lost), replaced + 8)
    return res


def ground_truth_flagged(clean: PolyMesh, damaged: PolyMesh, reference: PolyMesh) -> int:
    """Broken points the detector finds on the damage undone: the clean mesh's faces on the
    damaged copy's vertices (holes keep their vertices, flips their positions)."""
    from configs import DetectConfig
    from detection.detect import detect

    det = detect(PolyMesh(damaged.vertices, clean.faces), reference, DetectConfig())
    return int(sum(c.size for c in det.clusters))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--meshes", type=int, default=40)
    ap.add_argument("--start", type=int, default=0,
                    help="skip the first START dev meshes (a set held out from the first ones)")
    ap.add_argument("--refs", type=Path, default=None,
                    help="dense references, one per dev mesh of the same file name (made by "
                         "../shared/tools/dense_refs.py from the dev meshes; default: each clean mesh subdivided)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--repairers", default=",".join(RoundsConfig().repairers))
    ap.add_argument("--out", default="bench_out/repair")
    ap.add_argument("--weights", default=None, help="MeshFIM checkpoint (default: the shipped weights)")
    ap.add_argument("--sampling", action="append", default=[], metavar="NAME=VALUE",
                    help="a SamplingConfig field for MeshFIM (repeatable)")
    ap.add_argument("--region", action="append", default=[], metavar="NAME=VALUE",
                    help="a RegionConfig field for Alg. 2 (repeatable)")
    args = ap.parse_args(argv)
    sampling = SamplingConfig().override(**parse_settings(args.sampling))
    root = Path(args.out)
    paths = dev_meshes(Path(args.data), args.start + args.meshes)[args.start:]
    if not (root / "set" / "truth.json").exists():
        build(paths, root / "set", first=args.start, refs=args.refs)
    truth = json.loads((root / "set" / "truth.json").read_text())
    t0 = time.time()
    stats = repair_batch(root / "set" / "in", root / "set" / "refs", root / "out", workers=args.workers,
                         rounds=RoundsConfig(repairers=tuple(args.repairers.split(","))), progress=True,
                         weights=args.weights, sampling=sampling,
                         reg_cfg=RegionConfig().override(**parse_settings(args.region)))
    wall = time.time() - t0
    recs = {m["name"]: m for m in json.loads((root / "out" / "stats.json").read_text())["meshes"]}
    damaged = [n for n, t in truth.items() if t["kind"] != "clean"]
    ok_paper = ok_all = 0
    fails = {"no_new_open": 0, "no_inverted": 0, "covered": 0, "outside_unchanged": 0, "within_budget": 0}
    growth = []                   # per processed damaged mesh: (faces made, faces replaced + lost)
    by_kind = {}
    failed_checks = []            # repaired by the paper's criterion, failing an independent check
    gt_flagged = {}               # damaged copies whose damage undone the detector flags
    for n in damaged:
        r = recs[n]
        t = truth[n]
        paper = r["status"] == "repaired"
        good = False
        clean, dmg = load(t["clean"]), load(root / "set" / "in" / n)
        if r["status"] in ("repaired", "broken"):
            out = load(root / "out" / "meshes" / n)
            kept = dmg.n_faces - r.get("faces_changed", 0)
            chk = independent_checks(clean, dmg, out, t, kept)
            lost = len(removed_faces(clean, dmg)) if t["kind"] == "hole" else 0
            growth.append((out.n_faces - kept, dmg.n_faces - kept + lost))
            for k, v in chk.items():
                fails[k] += int(not v)
            good = paper and all(chk.values())
            if paper and not good:
                failed_checks.append(f"{n}: " + ", ".join(k for k, v in chk.items() if not v))
        ok_paper += paper
        ok_all += good
        ref = load(next((root / "set" / "refs").glob(Path(n).stem + ".*")))
        if (b := ground_truth_flagged(clean, dmg, ref)) > RoundsConfig().tau_fp:
            gt_flagged[n] = (b, paper, good)
        k = by_kind.setdefault(t["kind"], [0, 0, 0])
        k[0] += 1
        k[1] += paper
        k[2] += good
    cleans = [n for n, t in truth.items() if t["kind"] == "clean"]
    same = sum((root / "out" / "meshes" / n).read_bytes() == (root / "set" / "in" / n).read_bytes() for n in cleans)
    nd = len(damaged)
    print(f"\n{nd} damaged + {len(cleans)} clean jittered copies from {len(paths)} dev meshes; "
          f"repairers {args.repairers}; {args.workers} worker(s)")
    print(f"repaired by the paper's criterion (no broken point): {ok_paper}/{nd} = {100 * ok_paper / max(nd, 1):.1f}%")
    print(f"... and passing every independent check: {ok_all}/{nd} = {100 * ok_all / max(nd, 1):.1f}%")
    if gt_flagged:
        fair = nd - len(gt_flagged)
        p2 = ok_paper - sum(v[1] for v in gt_flagged.values())
        a2 = ok_all - sum(v[2] for v in gt_flagged.values())
        for n, (b, _, _) in gt_flagged.items():
            print(f"  the damage undone is flagged too ({b} broken points): {n}")
        print(f"without those: paper's criterion {p2}/{fair} = {100 * p2 / max(fair, 1):.1f}%, "
              f"every check {a2}/{fair} = {100 * a2 / max(fair, 1):.1f}%")
    for line in failed_checks:
        print(f"  no detected defect, but failing a check: {line}")
    print("by kind: " + ", ".join(f"{k} {v[1]}/{v[0]} paper, {v[2]}/{v[0]} all checks" for k, v in by_kind.items()))
    print(f"independent check failures among processed: {fails}")
    if growth:
        ratio = sorted(m / max(r, 1) for m, r in growth if r)
        print(f"faces made per face replaced (a hole's lost faces counted): median {np.median(ratio):.2f}, "
              f"max {max(ratio):.2f}; over max(2x, +8): {sum(m > max(2 * r, r + 8) for m, r in growth)} "
              f"of {len(growth)} meshes")
    print(f"clean copies byte-identical: {same}/{len(cleans)}; flagged clean copies: "
          f"{sum(recs[n]['status'] != 'clean' for n in cleans)}")
    s = stats["seconds"]
    print(f"throughput: {3600 * len(truth) / wall:.0f} meshes/hour wall; summed seconds detect {s['detect']:.0f}, "
          f"generate {s['generate']:.0f}, gate {s['gate']:.0f}, total {s['total']:.0f}")
    print(f"\n{(root / 'out' / 'stats.md').read_text().split(chr(10) + chr(10) + '| Mesh')[0]}")


if __name__ == "__main__":
    main()
