"""The Modified Butterfly baseline (Zorin, Schroeder and Sweldens 1996), as the paper runs it:
subdivide the whole triangulated mesh (interpolatory: every old vertex stays where it is),
track which input face each child descends from, and keep the children of the target as the
patch (App. "Baseline Implementation Details").

New edge points: between two regular (valence 6) interior vertices the 8-point butterfly
stencil (1/2, 1/8, -1/16); at an extraordinary interior vertex of valence k its own rule
(k = 3: 5/12, -1/12, -1/12; k = 4: 3/8, 0, -1/8, 0; k >= 5: (1/4 + cos(2 pi j / k) +
cos(4 pi j / k) / 2) / k), averaged when both ends are extraordinary; on open edges the
4-point rule (-1/16, 9/16, 9/16, -1/16) along the boundary; the midpoint where no rule applies
(non-manifold edges, broken rings).
"""
from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from polymesh import PolyMesh
from polymesh.triangulate import triangulate

from .gate import Patch


def _weights(k: int) -> list[float]:
    if k == 3:
        return [5 / 12, -1 / 12, -1 / 12]
    if k == 4:
        return [3 / 8, 0.0, -1 / 8, 0.0]
    return [(0.25 + math.cos(2 * math.pi * j / k) + 0.5 * math.cos(4 * math.pi * j / k)) / k for j in range(k)]


def subdivide(V: np.ndarray, T: np.ndarray, face_of: np.ndarray):
    """One level: (vertices, triangles, source face of each triangle)."""
    nxt = defaultdict(dict)            # nxt[v][a] = b for each triangle (v, a, b), ccw
    edge_opp = defaultdict(list)       # undirected edge -> opposite vertices
    for a, b, c in T.tolist():
        for v, p, q in ((a, b, c), (b, c, a), (c, a, b)):
            nxt[v][p] = q
            edge_opp[(min(p, q), max(p, q))].append(v)
    bnext, bprev = {}, {}              # boundary: u -> v along open edges (mesh winding)
    for (p, q), opp in edge_opp.items():
        if len(opp) == 1:
            o = opp[0]
            u, w = (p, q) if nxt[o].get(p) == q else (q, p)   # triangle (o, u, w): edge u -> w
            bnext[u], bprev[w] = w, u

    def ring(v, start):
        out, cur = [start], nxt[v].get(start)
        while cur is not None and cur != start and len(out) <= 64:
            out.append(cur)
            cur = nxt[v].get(cur)
        return out if cur == start else None

    def interior_valence(v):
        if v in bnext or v in bprev:
            return None
        r = ring(v, next(iter(nxt[v])))
        return len(r) if r else None

    val = {}
    newpos, index = [], {}
    base = len(V)
    for (p, q), opp in edge_opp.items():
        if len(opp) == 1:
            a, b = (p, q) if bnext.get(p) == q else (q, p)
            pa, nb = bprev.get(a), bnext.get(b)
            if pa is not None and nb is not None:
                x = (9 * (V[a] + V[b]) - V[pa] - V[nb]) / 16
            else:
                x = (V[a] + V[b]) / 2
        elif len(opp) == 2:
            kp = val.setdefault(p, interior_valence(p))
            kq = val.setdefault(q, interior_valence(q))
            c, d = opp
            if kp == 6 and kq == 6:
                w = []         # the wings: across the four outer edges of the two triangles
                for (s, t) in ((p, c), (c, q), (q, d), (d, p)):
                    o = [u for u in edge_opp.get((min(s, t), max(s, t)), []) if u not in (p, q, c, d)]
                    w.append(o[0] if len(o) == 1 else None)
                if all(x is not None for x in w):
                    x = (V[p] + V[q]) / 2 + (V[c] + V[d]) / 8 - sum(V[u] for u in w) / 16
                else:
                    x = (V[p] + V[q]) / 2
            elif kp or kq:
                xs = []
                for v, o, k in ((p, q, kp), (q, p, kq)):
                    if k and k != 6:
                        r = ring(v, o)
                        if r:
                            xs.append(0.75 * V[v] + sum(s * V[u] for s, u in zip(_weights(k), r)))
                x = np.mean(xs, axis=0) if xs else (V[p] + V[q]) / 2
            else:
                x = (V[p] + V[q]) / 2
        else:
            x = (V[p] + V[q]) / 2
        index[(p, q)] = base + len(newpos)
        newpos.append(x)
    e = lambda s, t: index[(min(s, t), max(s, t))]
    out_t, out_f = [], []
    for (a, b, c), f in zip(T.tolist(), face_of.tolist()):
        ab, bc, ca = e(a, b), e(b, c), e(c, a)
        out_t += [(a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)]
        out_f += [f] * 4
    return (np.concatenate([V, np.array(newpos).reshape(-1, 3)]), np.array(out_t, np.int64),
            np.array(out_f, np.int64))


def butterfly_patch(mesh: PolyMesh, target, levels: int = 1) -> Patch:
    """The children of the target faces after `levels` of global Modified Butterfly."""
    tris, face_of = triangulate(mesh)
    V, T, F = mesh.vertices, tris, face_of
    for _ in range(levels):
        V, T, F = subdivide(V, T, F)
    keep = np.isin(F, np.asarray(target))
    faces = T[keep]
    used = np.unique(faces)
    new = used[used >= mesh.n_vertices]
    remap = np.arange(len(V))
    remap[new] = mesh.n_vertices + np.arange(len(new))
    return Patch(V[new], remap[faces], "butterfly", {"levels": levels})
