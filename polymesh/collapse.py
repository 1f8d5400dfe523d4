"""Half-edge collapse of a triangle set where it is flat (the graft's simplification): a
vertex goes only where no face around it turns and the surface stays a manifold."""
from __future__ import annotations

import math

import numpy as np

from .graph import unique_pairs


# 3-vectors as tuples: the collapses below go one vertex at a time, and numpy's per-call cost
# on 3-vectors (np.cross, np.linalg.norm) was most of their time
def _sub(p, q):
    return (p[0] - q[0], p[1] - q[1], p[2] - q[2])


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _tri_normal(P, t):
    """The unnormalized normal of triangle t (three ids into the tuples P)."""
    a = P[t[0]]
    return _cross(_sub(P[t[1]], a), _sub(P[t[2]], a))


def collapse_flat(V: np.ndarray, tris: np.ndarray, fixed: np.ndarray, flat_deg: float):
    """Half-edge collapses of the vertices not `fixed` (bool per vertex of V) into a
    neighbour, shortest edges first, wherever every face around the vertex keeps its normal
    within `flat_deg` of the face's first one and the link condition holds (the surface stays
    a manifold).  Returns the triangles left."""
    tris = [list(t) for t in np.asarray(tris).tolist()]
    alive = [True] * len(tris)
    cos = float(np.cos(np.radians(flat_deg)))
    P = [tuple(p) for p in np.asarray(V, dtype=np.float64).tolist()]

    def normal(t):
        n = _tri_normal(P, t)
        ln = math.sqrt(_dot(n, n))
        return (n[0] / ln, n[1] / ln, n[2] / ln) if ln > 0 else None

    first = [normal(t) for t in tris]
    around = {}
    for f, t in enumerate(tris):
        for v in t:
            around.setdefault(v, set()).add(f)
    changed = True
    while changed:
        changed = False
        for u in sorted((v for v in around if not fixed[v]), key=lambda v: len(around[v])):
            fu = [f for f in around[u] if alive[f]]
            ring = {v for f in fu for v in tris[f]} - {u}
            pu = P[u]
            # a face that was degenerate (a strip triangle along a loop edge the outline runs
            # on) is judged against the mean of the others round u
            known = [first[f] for f in fu if first[f] is not None]
            mean = (sum(k[0] for k in known), sum(k[1] for k in known), sum(k[2] for k in known)) if known else None
            for v in sorted(ring, key=lambda w: _dot(_sub(P[w], pu), _sub(P[w], pu))):
                shared = [f for f in fu if v in tris[f]]
                if len(shared) != 2:
                    continue
                rest = [f for f in fu if v not in tris[f]]
                # link condition: the vertices next to both u and v are the shared faces' third ones
                nv = {w for f in around[v] if alive[f] for w in tris[f]} - {v}
                third = {w for f in shared for w in tris[f]} - {u, v}
                if (ring & nv) != third:
                    continue
                ok = True
                for f in rest:
                    t = [v if w == u else w for w in tris[f]]
                    n = normal(t)
                    if n is None and first[f] is None:
                        continue                     # degenerate before and after: no worse
                    ref_n = first[f] if first[f] is not None else mean
                    if n is None or ref_n is None or _dot(n, ref_n) < cos * math.sqrt(_dot(ref_n, ref_n)):
                        ok = False
                        break
                if not ok:
                    continue
                for f in shared:
                    alive[f] = False
                for f in rest:
                    tris[f] = [v if w == u else w for w in tris[f]]
                    around[v].add(f)
                around[u] = set()
                changed = True
                break
        around = {v: {f for f in fs if alive[f]} for v, fs in around.items() if any(alive[f] for f in fs)}
    return np.array([t for t, a in zip(tris, alive) if a], dtype=np.int64).reshape(-1, 3)


def _plane_quadrics(V: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Per vertex, the sum of the area-weighted plane quadrics (4 x 4) of its triangles."""
    a, b, c = V[tris[:, 0]], V[tris[:, 1]], V[tris[:, 2]]
    n = np.cross(b - a, c - a)
    area2 = np.linalg.norm(n, axis=1)
    ok = area2 > 0
    n = np.where(ok[:, None], n / np.where(ok, area2, 1)[:, None], 0.0)
    p = np.concatenate([n, -(n * a).sum(1, keepdims=True)], 1)          # (t, 4): n . x + d = 0
    K = p[:, :, None] * p[:, None, :] * (0.5 * area2)[:, None, None]
    Q = np.zeros((len(V), 4, 4))
    for j in range(3):
        np.add.at(Q, tris[:, j], K)
    return Q


def _outline_neighbours(tris: list, faces, u: int) -> list:
    """The vertices next to u along the outline: those of edges at u that one face uses."""
    count: dict = {}
    for f in faces:
        for w in tris[f]:
            if w != u:
                count[w] = count.get(w, 0) + 1
    return [w for w, c in count.items() if c == 1]


def decimate(V: np.ndarray, tris: np.ndarray, fixed: np.ndarray, budget: int, accept=None,
             min_cos: float = 0.5, slide: np.ndarray | None = None, along=None) -> np.ndarray:
    """Half-edge collapses (a vertex not `fixed` moved onto a neighbour, so every vertex left
    is one of V's), cheapest first by the quadric error of the triangles it came from
    (Garland-Heckbert), until at most `budget` triangles are left or no collapse is allowed.
    A collapse is allowed where the link condition holds (the surface stays a manifold), no
    triangle moved turns by more than acos(min_cos) or degenerates, and `accept(V, moved
    triangles) -> bool`, when given, agrees (the caller's test against a reference).
    Returns the triangles left; the fixed vertices and the outline (a patch's rim) are never
    moved, except the outline vertices `slide` marks (bool per vertex of V; with `along`): such a
    vertex may collapse onto a neighbour along the outline, where `along(P, Q) -> bool` (the
    caller's test of a segment) agrees that the outline edge it leaves, P -> Q, still lies
    where the outline should (a sheet's rim left open along the reference's rim)."""
    import heapq

    tris = [list(t) for t in np.asarray(tris, dtype=np.int64).reshape(-1, 3).tolist()]
    if len(tris) <= budget:
        return np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    V = np.asarray(V, dtype=np.float64)
    T = np.asarray(tris, dtype=np.int64)
    e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), 1)
    uniq, count = unique_pairs(e, return_counts=True)
    fixed = np.array(fixed, dtype=bool)
    on_outline = np.zeros(len(V), bool)
    on_outline[uniq[count == 1].ravel()] = True
    slides = np.asarray(slide, dtype=bool) if slide is not None and along is not None else np.zeros(len(V), bool)
    fixed |= on_outline & ~slides                      # the outline stays where it is, but where it slides
    Q = _plane_quadrics(V, T)
    alive = [True] * len(tris)
    around: dict = {}
    for f, t in enumerate(tris):
        for v in t:
            around.setdefault(v, set()).add(f)
    version = {v: 0 for v in around}
    vh = np.concatenate([V, np.ones((len(V), 1))], 1)
    P = [tuple(p) for p in V.tolist()]

    def ring(u):
        return {w for f in around[u] for w in tris[f]} - {u}

    heap = []

    def push(u):
        if fixed[u] or u not in around:
            return
        for v in ring(u):
            heapq.heappush(heap, (float(vh[v] @ Q[u] @ vh[v]), u, v, version[u], version[v]))

    for u in list(around):
        push(u)
    n_alive = len(tris)
    while heap and n_alive > budget:
        _, u, v, ku, kv = heapq.heappop(heap)
        if version.get(u) != ku or version.get(v) != kv or u not in around or v not in around:
            continue
        fu = list(around[u])
        shared = [f for f in fu if v in tris[f]]
        rest = [f for f in fu if v not in tris[f]]
        third = {w for f in shared for w in tris[f]} - {u, v}
        if on_outline[u]:
            # a vertex of the outline goes only along it, onto the next outline vertex, and the
            # outline edge left from the one before it must still lie where the outline should
            if len(shared) != 1 or (ring(u) & ring(v)) != third:
                continue
            ends = _outline_neighbours(tris, around[u], u)
            if v not in ends or len(ends) != 2:
                continue
            w = ends[0] if ends[1] == v else ends[1]
            if w == v or not along(V[[w]], V[[v]]):
                continue
        elif len(shared) != 2 or (ring(u) & ring(v)) != third:
            continue                                   # link condition
        moved = [[v if w == u else w for w in tris[f]] for f in rest]
        ok = True
        for f, t in zip(rest, moved):
            n0, n1 = _tri_normal(P, tris[f]), _tri_normal(P, t)
            l0, l1 = math.sqrt(_dot(n0, n0)), math.sqrt(_dot(n1, n1))
            if l1 <= 1e-12 * max(l0, 1e-30) or (l0 > 0 and _dot(n0, n1) < min_cos * l0 * l1):
                ok = False
                break
        if not ok or (accept is not None and moved and not accept(V, np.asarray(moved, dtype=np.int64))):
            continue
        for f in shared:
            alive[f] = False
            for w in tris[f]:
                around[w].discard(f)
        for f, t in zip(rest, moved):
            tris[f] = t
            around[v].add(f)
        n_alive -= len(shared)
        del around[u]
        Q[v] += Q[u]
        for w in ring(v) | {v}:
            version[w] += 1
        for w in ring(v) | {v}:
            push(w)
    return np.asarray([t for t, a in zip(tris, alive) if a], dtype=np.int64).reshape(-1, 3)
