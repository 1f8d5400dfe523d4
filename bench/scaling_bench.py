"""Cost against the reference's size: the repair bench's dev meshes and damages (holes and
flips, every fourth mesh also a clean copy) against references from ~10^3 to ~10^6 triangles,
printing per stage (reading the reference, one detection, the repair and its detection,
generation by each repairer and gate) the seconds and each mesh's peak memory.

Rows: `subdivided` (each clean mesh subdivided, as in the other benches) and each
`--refs NAME=DIR`: references of the dev meshes by file name, made with
`../shared/tools/dense_refs.py` (its own venv is fine), e.g. for the first 10 dev meshes:

    mkdir dev10 && for p in $(.venv/bin/python -m bench.scaling_bench --list --meshes 10); do ln -s "$PWD/$p" dev10/; done

    python ../shared/tools/dense_refs.py dev10 refs/remesh --kind remesh
    python ../shared/tools/dense_refs.py dev10 refs/mc256 --kind mc
    python ../shared/tools/dense_refs.py dev10 refs/mc512 --kind mc --res 512 --mc-cap 1000000
    .venv/bin/python -m bench.scaling_bench --meshes 10 --refs remesh=refs/remesh \\
        --refs mc256=refs/mc256 --refs mc512=refs/mc512

`--closed` (with `--list` too): only the dev meshes made of closed parts, whose `mc`
references have no single-sided sheet for the detector to take for a defect;
docs/benchmarks.md uses the first 6.

Every row takes the same meshes: those of the first `--meshes` dev meshes that every `--refs`
folder has a reference of (so a folder of references of closed meshes only picks those).  A
mesh runs in a fresh process, so its peak memory is its own; the meshes run one after another.
"s per region" is the generation and gate time over the regions the rounds tried: a dense
reference's false alarms add regions, and this says what each costs.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def one(mesh_path: str, ref_path: str) -> dict:
    """Read, detect and repair one mesh against one reference file; the figures as a dict."""
    from configs import DetectConfig
    from detection.detect import detect
    from pipeline.rounds import repair_mesh
    from polymesh import load

    mesh = load(mesh_path)
    t = time.perf_counter()
    ref = load(ref_path)
    read = time.perf_counter() - t
    t = time.perf_counter()
    detect(mesh, ref, DetectConfig())
    check = time.perf_counter() - t
    print(json.dumps({"ref_faces": int(ref.n_faces), "read": read, "check": check}), flush=True)  # if the repair times out
    res = repair_mesh(mesh, ref)
    by, regions = {}, 0
    for r in res.rounds:
        regions += len(r["regions"])
        for e in r["regions"]:
            for tr in e["tried"]:
                by[tr["repairer"]] = by.get(tr["repairer"], 0.0) + tr.get("seconds", 0.0)
    return {"ref_faces": int(ref.n_faces), "read": read, "check": check, "status": res.status,
            "faces_added": res.faces_added, "seconds": res.seconds, "by_repairer": by, "regions": regions,
            "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20}


def _per_region(v: list) -> str:
    """Generation and gate seconds per region tried, over the meshes that tried any."""
    n = sum(x["regions"] for x in v)
    work = sum(x["seconds"].get("generate", 0.0) + x["seconds"].get("gate", 0.0) for x in v)
    return f"{work / n:.2f}" if n else "-"


def print_tables(results: dict, rows: list[str]) -> None:
    """The per-row table and the seconds by repairer; unfinished meshes count apart."""
    base = {m: r for m, r in results.get("subdivided", {}).items() if not r.get("unfinished")}
    print("\n| reference | meshes | triangles (median) | read s | check s | repair s (mean) | ratio to subdivided "
          "| detect s | generate s | gate s | regions | s per region | peak GB (max) | repaired |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in rows:
        every = list(results.get(name, {}).values())
        rs = {m: r for m, r in results.get(name, {}).items() if not r.get("unfinished")}
        unfinished = len(every) - len(rs)
        if not every:
            continue
        # meshes, triangles, read and check: known for every mesh, finished or not
        known = lambda k: [x[k] for x in every if k in x] or [np.nan]  # noqa: E731 (a child that died early says nothing)
        head = (f"| {name} | {len(every)} | {np.median(known('ref_faces')):.0f} | "
                f"{np.mean(known('read')):.2f} | {np.mean(known('check')):.2f} | ")
        tail = f" ({unfinished} not finished) |" if unfinished else " |"
        if not rs:
            print(head + "none finished | | | | | | | | " + tail.strip())
            continue
        v = list(rs.values())
        same = [m for m in rs if m in base]
        ratio = (np.mean([rs[m]["seconds"]["total"] for m in same]) /
                 max(np.mean([base[m]["seconds"]["total"] for m in same]), 1e-9)) if same else float("nan")
        mean = lambda k: float(np.mean([x["seconds"].get(k, 0.0) for x in v]))  # noqa: E731
        print(head + f"{mean('total'):.1f} | {ratio:.2f} | {mean('detect'):.1f} | {mean('generate'):.1f} | "
              f"{mean('gate'):.1f} | {np.mean([x['regions'] for x in v]):.1f} | "
              f"{_per_region(v)} | {max(x['peak_gb'] for x in v):.2f} | "
              f"{sum(x['status'] != 'broken' for x in v)}/{len(v)}" + tail)
    reps = sorted({k for r in results.values() for x in r.values() for k in x.get("by_repairer", {})})
    print("\ngeneration seconds by repairer (mean per mesh)\n\n| reference | " + " | ".join(reps) + " |")
    print("|---|" + "---|" * len(reps))
    for name in rows:
        v = [x for x in results.get(name, {}).values() if not x.get("unfinished")]
        if v:
            print(f"| {name} | " + " | ".join(f"{np.mean([x['by_repairer'].get(k, 0.0) for x in v]):.1f}"
                                             for k in reps) + " |")



def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--meshes", type=int, default=10)
    ap.add_argument("--refs", action="append", default=[], metavar="NAME=DIR",
                    help="a row of dense references (repeatable)")
    ap.add_argument("--out", default="bench_out/scaling")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per mesh before it counts as not finished")
    ap.add_argument("--list", action="store_true", help="print the dev meshes' paths and stop")
    ap.add_argument("--closed", action="store_true",
                    help="only dev meshes made of closed parts (the manifest's boundary_edges = 0)")
    ap.add_argument("--one", nargs=2, metavar=("MESH", "REF"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one(*args.one)))
        return
    from bench.detection_bench import dev_meshes
    from bench.repair_bench import build

    rows = [("subdivided", None)] + [tuple(r.split("=", 1)) for r in args.refs]
    paths = dev_meshes(Path(args.data), args.meshes, closed=args.closed)
    # every row takes the same meshes: those every --refs folder has a reference of
    paths = [p for p in paths if all((Path(f) / Path(p).name).exists() for _, f in rows[1:])]
    if args.list:
        print("\n".join(paths))
        return
    root = Path(args.out)
    results = {}
    for name, folder in rows:
        rows_dir = root / name
        if not (rows_dir / "truth.json").exists():
            build(paths, rows_dir, refs=None if folder is None else Path(folder))
        truth = json.loads((rows_dir / "truth.json").read_text())
        for m in sorted(truth):
            stem = Path(m).stem
            ref = (rows_dir / "refs" / f"{stem}.ply") if folder is None else \
                Path(folder) / (Path(truth[m]["clean"]).name)
            try:
                out = subprocess.run([sys.executable, "-m", "bench.scaling_bench", "--one", str(rows_dir / "in" / m),
                                      str(ref)], capture_output=True, text=True, timeout=args.timeout)
            except subprocess.TimeoutExpired as exc:
                partial = (exc.stdout.decode() if isinstance(exc.stdout, bytes) else exc.stdout or "").strip()
                p = json.loads(partial.splitlines()[0]) if partial else {}
                print(f"{name:>10} {m[:48]:48} ref {p.get('ref_faces', 0):>8} tris  read {p.get('read', 0):5.1f} s  check "
                      f"{p.get('check', float('nan')):5.1f} s  repair not finished in {args.timeout:.0f} s", flush=True)
                results.setdefault(name, {})[m] = dict(p, unfinished=True)
                continue
            if out.returncode != 0:
                print(f"{name} {m}: failed: {out.stderr.strip().splitlines()[-1:]}", flush=True)
                continue
            r = json.loads(out.stdout.strip().splitlines()[-1])
            results.setdefault(name, {})[m] = r
            print(f"{name:>10} {m[:48]:48} ref {r['ref_faces']:>8} tris  read {r['read']:5.1f} s  check "
                  f"{r['check']:5.1f} s  repair {r['seconds']['total']:6.1f} s  peak {r['peak_gb']:.2f} GB  {r['status']}",
                  flush=True)
    (root / "results.json").write_text(json.dumps(results, indent=1))
    print_tables(results, [name for name, _ in rows])

if __name__ == "__main__":
    main()
