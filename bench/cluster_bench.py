"""Throughput of the repair batch on a real Ray cluster against one node and the embedded Ray.

The repair benchmark's set (`bench/repair_bench.py`: dev meshes with injected damage and some
clean copies, built once) is repaired three ways in one run, each into a fresh OUT:

  1 node x 1 worker     a head started with `ray start --head --num-cpus 1`, `--address`
  2 nodes x 1 worker    the same head and a worker node (`ray start --address`) that sees none
                        of the data (its own mount namespace, bench/cluster.py; root only)
  local, 2 workers      the embedded Ray of `meshfim repair --workers 2`

and prints meshes/hour, the speed-up over one node, and where the time goes: the workers'
own seconds per mesh (summed from the records) against the wall time times the workers, the
rest being the actors' start (each loads the model), the bytes sent to and from them, and
scheduling.  The outputs of the three runs are compared byte for byte.

    sudo .venv/bin/python -m bench.cluster_bench [--meshes 40] [--repairers ...]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from bench.cluster import LocalCluster, can_hide
from configs import RoundsConfig
from bench.detection_bench import dev_meshes
from bench.repair_bench import build

ROOT = Path(__file__).resolve().parents[1]


def _outputs(out: Path) -> dict:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted((out / "meshes").rglob("*")) if p.is_file()}


def _run(args: list[str], out: Path, env: dict) -> dict:
    cmd = [sys.executable, "-m", "pipeline.cli", "repair", *args, "--out", str(out), "--quiet"]
    t0 = time.time()
    p = subprocess.run(cmd, cwd=ROOT, env=dict(env, PYTHONPATH=str(ROOT)), capture_output=True, text=True)
    wall = time.time() - t0
    if p.returncode not in (0, 2):
        raise SystemExit(f"repair failed: {p.stderr.strip().splitlines()[-1:]}")
    recs = json.loads((out / "stats.json").read_text())["meshes"]
    busy = sum(r.get("seconds", {}).get("wall", 0.0) for r in recs)
    nodes = {r.get("node") for r in recs}
    return {"wall": wall, "meshes": len(recs), "busy": busy, "nodes": len(nodes), "outputs": _outputs(out)}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--meshes", type=int, default=40)
    ap.add_argument("--repairers", default=",".join(RoundsConfig().repairers))
    ap.add_argument("--out", default="bench_out/cluster")
    args = ap.parse_args(argv)
    if not can_hide():
        raise SystemExit("cluster_bench needs root and unshare (worker nodes in their own mount namespace)")
    root = Path(args.out).resolve()
    data = root / "data"
    if not (data / "set" / "truth.json").exists():
        build(dev_meshes(Path(args.data), args.meshes), data / "set")
    common = [str(data / "set" / "in"), "--ref-dir", str(data / "set" / "refs"), "--repairers", args.repairers]
    for d in ("one", "two", "local"):
        subprocess.run(["rm", "-rf", str(data / d)])
    rows = {}
    with LocalCluster(nodes=1, hidden=[data]) as c:
        rows["1 node x 1 worker"] = (_run(common + ["--address", c.address], data / "one", c.env), 1)
    with LocalCluster(nodes=2, hidden=[data]) as c:
        rows["2 nodes x 1 worker"] = (_run(common + ["--address", c.address], data / "two", c.env), 2)
    rows["local, 2 workers"] = (_run(common + ["--workers", "2"], data / "local", dict(os.environ)), 2)
    base = rows["1 node x 1 worker"][0]["wall"]
    n = rows["1 node x 1 worker"][0]["meshes"]
    print(f"\n{n} meshes ({args.meshes} dev meshes' set), repairers {args.repairers}, "
          f"{os.cpu_count()} cores on this machine")
    print("| run | wall s | meshes/hour | speed-up | nodes used | workers busy |")
    print("|---|---|---|---|---|---|")
    for name, (r, workers) in rows.items():
        print(f"| {name} | {r['wall']:.0f} | {3600 * r['meshes'] / r['wall']:.0f} | {base / r['wall']:.2f}x | "
              f"{r['nodes']} | {100 * r['busy'] / (workers * r['wall']):.0f}% |")
    same = all(r["outputs"] == rows["1 node x 1 worker"][0]["outputs"] for r, _ in rows.values())
    print(f"outputs byte-identical across the three runs: {same}")
    print("workers busy: the workers' own seconds per mesh, summed, over wall x workers; the rest is "
          "Ray's and the actors' start (the model loads once per actor), the bytes sent, and scheduling")


if __name__ == "__main__":
    main()
