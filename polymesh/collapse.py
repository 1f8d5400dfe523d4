"""Half-edge collapse of a triangle set where it is flat (the graft's simplification): a
vertex goes only where no face around it turns and the surface stays a manifold."""
from __future__ import annotations

import numpy as np


def collapse_flat(V: np.ndarray, tris: np.ndarray, fixed: np.ndarray, flat_deg: float):
    """Half-edge collapses of the vertices not `fixed` (bool per vertex of V) into a
    neighbour, shortest edges first, wherever every face around the vertex keeps its normal
    within `flat_deg` of the face's first one and the link condition holds (the surface stays
    a manifold).  Returns the triangles left."""
    tris = [list(t) for t in np.asarray(tris).tolist()]
    alive = [True] * len(tris)
    cos = np.cos(np.radians(flat_deg))

    def normal(t):
        n = np.cross(V[t[1]] - V[t[0]], V[t[2]] - V[t[0]])
        ln = np.linalg.norm(n)
        return n / ln if ln > 0 else None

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
            for v in sorted(ring, key=lambda w: np.linalg.norm(V[w] - V[u])):
                shared = [f for f in fu if v in tris[f]]
                rest = [f for f in fu if v not in tris[f]]
                # link condition: the vertices next to both u and v are the shared faces' third ones
                nv = {w for f in around[v] if alive[f] for w in tris[f]} - {v}
                third = {w for f in shared for w in tris[f]} - {u, v}
                if len(shared) != 2 or (ring & nv) != third:
                    continue
                # a face that was degenerate (a strip triangle along a loop edge the outline
                # runs on) is judged against the mean of the others round u
                known = [first[f] for f in fu if first[f] is not None]
                mean = np.sum(known, 0) if known else None
                ok = True
                for f in rest:
                    t = [v if w == u else w for w in tris[f]]
                    n = normal(t)
                    if n is None and first[f] is None:
                        continue                     # degenerate before and after: no worse
                    ref_n = first[f] if first[f] is not None else mean
                    if n is None or ref_n is None or n @ ref_n < cos * np.linalg.norm(ref_n):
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
