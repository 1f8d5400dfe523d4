"""Face-graph speed on 10k-face meshes: adjacency, 3 BFS rings, components, boundary loops.

    python -m bench.graph_bench [--data ../shared/data]
"""
from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np

from bench.inject import subdivide_reference
from polymesh import PolyMesh, graph, load


def quad_grid(n: int) -> PolyMesh:
    xs = np.arange(n + 1, dtype=float)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.sin(X.ravel()) * 0.1], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    f = np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)
    return PolyMesh(v, f)


def timed(fn, repeat=3):
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def measure(name: str, make) -> None:
    m0 = make()
    adj = timed(lambda: graph.face_adjacency(make()))
    m = make()
    graph.face_adjacency(m)
    rings = timed(lambda: graph.grow(m, [0], 3))
    comps = timed(lambda: graph.connected_components(m))
    loops = timed(lambda: graph.boundary_loops(make()))
    print(f"{name:<38} {m0.n_faces:>6} faces: adjacency {adj * 1e3:6.1f} ms, 3 rings {rings * 1e3:5.2f} ms, "
          f"components {comps * 1e3:5.1f} ms, boundary loops {loops * 1e3:6.1f} ms")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data")
    args = ap.parse_args(argv)
    measure("quad grid 100 x 100", lambda: quad_grid(100))
    rows = [r for r in csv.DictReader(open(Path(args.data) / "manifest.csv")) if r["split"] == "dev"]
    big = max(rows, key=lambda r: int(r["faces"]))
    src = load(Path(args.data) / "meshes" / big["out_file"])
    measure(f"dev mesh {big['name'][:22]}", lambda: PolyMesh(src.vertices, src.faces))
    sub = subdivide_reference(src)
    measure("the same, subdivided (reference)", lambda: PolyMesh(sub.vertices, sub.faces))


if __name__ == "__main__":
    main()
