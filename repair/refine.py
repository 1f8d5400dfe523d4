"""Refining a patch on the reference: edge flips and edge splits within a face budget (ours).

MeshFIM chooses a patch's faces; `fit_patch` then moves its new vertices onto the reference,
but a face laid across a crease or a curved stretch stays a chord however its corners move.
`refine_patch` changes the layout where the reference says it is wrong, never touching the rim:

1. **flips**: two patch triangles on an edge are replaced by the two on the other diagonal
   when that lowers their area-weighted distance to the reference (neither turned over, the
   new edge not already there);
2. **splits**: the triangles that contribute most to the patch's distance have their longest
   edge that is not a rim edge split at its midpoint (a new vertex, then fitted onto the
   reference with every other new vertex), as long as the patch stays within `budget` faces;
   flips again after each round of splits;
3. a round is kept only if the patch's mean distance went down (and it stays within the
   budget); otherwise the next round tries half as many splits; the faces that no flip or
   split touched stay as the model decoded them (quads included).

Every change is local to two triangles and keeps their winding, so a patch wound coherently
with its rim stays so, and an edge is never used by more than the two faces it had.  A decoded
face whose triangles sit on an edge that is not clean (used by three triangles, or twice the
same way: a quad folded back onto its neighbour) is never changed, since its triangles could
not stand alone; and a result with more unclean edges than the input is not returned.  The
distance is the one `fit_patch` minimizes: a fixed lattice of points on each triangle,
weighted by area, to the closest reference points.
"""
from __future__ import annotations

import numpy as np

from polymesh import PolyMesh
from polymesh.graph import edge_groups, half_edges, misoriented_edges, nonmanifold_edges, unique_pairs
from polymesh.proximity import TriangleLocator
from polymesh.sampling import barycentric_lattice
from polymesh.triangulate import triangle_areas, triangulate

from .fit import fit_patch


def _cross(V: np.ndarray, T: np.ndarray) -> np.ndarray:
    return np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])


def triangle_errors(V: np.ndarray, T: np.ndarray, locator: TriangleLocator, density: int = 4):
    """(area x mean lattice distance to the reference, area) per triangle."""
    lat = barycentric_lattice(density)
    pts = np.einsum("pk,tkj->tpj", lat, V[T]).reshape(-1, 3)
    d, _ = locator.closest(pts)
    area = triangle_areas(V, T)
    return area * d.reshape(len(T), len(lat)).mean(1), area


class _Errors:
    """`triangle_errors` at fixed vertex positions, each vertex set measured once (a flip
    pass looks at the same candidate triangles again)."""

    def __init__(self, V: np.ndarray, locator: TriangleLocator, density: int, ids: np.ndarray):
        self.V, self.locator, self.density = V, locator, density
        self.ids = np.unique(ids)                     # the vertices triangles may use
        self.keys = np.zeros(0, np.int64)
        self.err = np.zeros(0)
        self.area = np.zeros(0)

    def __call__(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.ids)
        c = np.sort(np.searchsorted(self.ids, T), axis=1)
        key = (c[:, 0] * n + c[:, 1]) * n + c[:, 2]
        pos = np.minimum(np.searchsorted(self.keys, key), max(len(self.keys) - 1, 0))
        hit = (self.keys[pos] == key) if len(self.keys) else np.zeros(len(T), bool)
        if not hit.all():
            new, first = np.unique(key[~hit], return_index=True)
            e, a = triangle_errors(self.V, T[~hit][first], self.locator, self.density)
            keys, err, area = np.r_[self.keys, new], np.r_[self.err, e], np.r_[self.area, a]
            order = np.argsort(keys)
            self.keys, self.err, self.area = keys[order], err[order], area[order]
            pos = np.searchsorted(self.keys, key)
        return self.err[pos], self.area[pos]


def _keys(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    return np.minimum(a, b) * n + np.maximum(a, b)


def _edge_table(T: np.ndarray, n: int):
    """Half-edges of the triangles: (from, to), triangle, corner (the edge is corner ->
    corner + 1), undirected key."""
    he, tri = half_edges(T)                  # row-major: triangle t's corners 3t, 3t + 1, 3t + 2
    corner = np.tile(np.arange(3), len(T))
    return he, tri, corner, _keys(he[:, 0], he[:, 1], n)


def _claim(tri_a: np.ndarray, tri_b: np.ndarray, priority: np.ndarray, n_tris: int) -> np.ndarray:
    """Which operations to apply at once: each touches triangles tri_a and tri_b (tri_b -1
    for none); an operation is taken when it has the highest priority on both of its
    triangles (ties to the lower index), so no triangle is touched twice."""
    order = np.lexsort((np.arange(len(priority)), -priority))
    rank = np.empty(len(priority), np.int64)
    rank[order] = np.arange(len(priority))
    best = np.full(n_tris + 1, len(priority), np.int64)
    np.minimum.at(best, tri_a, rank)
    np.minimum.at(best, np.where(tri_b >= 0, tri_b, n_tris), rank)
    return (best[tri_a] == rank) & ((tri_b < 0) | (best[np.maximum(tri_b, 0)] == rank))


def _flips(V: np.ndarray, T: np.ndarray, rim: np.ndarray, errors: _Errors, nk: int, frozen: np.ndarray,
           passes: int = 12, gain: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Edge flips that lower the distance by more than `gain` of the pair's, none on a
    `frozen` triangle; returns the triangles and a mask of those changed.  `errors`: the
    triangles' errors at V; `nk`: the key base (more than any vertex id)."""
    T = T.copy()
    changed = np.zeros(len(T), bool)
    for _ in range(passes):
        err, _ = errors(T)
        he, tri, corner, key = _edge_table(T, nk)
        order = np.argsort(key, kind="stable")
        ks = key[order]
        # interior edges: exactly two half-edges, opposite ways, not on the rim
        first = np.flatnonzero((ks[:-1] == ks[1:]) & np.r_[True, ks[1:-1] != ks[:-2]]
                               & np.r_[ks[2:] != ks[1:-1], True])
        i, j = order[first], order[first + 1]
        ok = ((he[i, 0] == he[j, 1]) & (he[i, 1] == he[j, 0]) & ~np.isin(key[i], rim)
              & ~frozen[tri[i]] & ~frozen[tri[j]])
        i, j = i[ok], j[ok]
        if len(i) == 0:
            break
        t1, t2 = tri[i], tri[j]
        a, b = he[i, 0], he[i, 1]
        c = T[t1, (corner[i] + 2) % 3]
        d = T[t2, (corner[j] + 2) % 3]
        new1 = np.stack([a, d, c], axis=1)
        new2 = np.stack([d, b, c], axis=1)
        n_old = _cross(V, T[t1]) + _cross(V, T[t2])
        e1, a1 = errors(new1)
        e2, a2 = errors(new2)
        valid = ((c != d) & ~np.isin(_keys(c, d, nk), key) & ~np.isin(_keys(c, d, nk), rim)
                 & (np.einsum("ij,ij->i", _cross(V, new1), n_old) > 0)
                 & (np.einsum("ij,ij->i", _cross(V, new2), n_old) > 0)
                 & (np.minimum(a1, a2) > 1e-3 * (a1 + a2)))
        old = err[t1] + err[t2]
        w = np.flatnonzero(valid & (e1 + e2 < (1 - gain) * old))
        if len(w) == 0:
            break
        take = w[_claim(t1[w], t2[w], (old - e1 - e2)[w], len(T))]
        # two flips may create the same new edge: keep the first
        _, u = np.unique(_keys(c[take], d[take], nk), return_index=True)
        take = take[np.sort(u)]
        T[t1[take]], T[t2[take]] = new1[take], new2[take]
        changed[t1[take]] = changed[t2[take]] = True
    return T, changed


def _splits(V: np.ndarray, T: np.ndarray, rim: np.ndarray, err: np.ndarray, most: int, nk: int,
            frozen: np.ndarray):
    """Up to `most` edge splits at the worst triangles' longest non-rim edges, no triangle
    split twice, none `frozen`: (midpoints (S, 3), triangles, the row of T each comes from,
    which rows are new).  The midpoints take the ids len(V), len(V) + 1, ..."""
    n = len(V)
    he, tri, corner, key = _edge_table(T, nk)
    length = np.linalg.norm(V[he[:, 0]] - V[he[:, 1]], axis=1)
    length[np.isin(key, rim)] = -1.0
    per = length.reshape(-1, 3)
    h = np.arange(len(T)) * 3 + per.argmax(1)          # each triangle's longest non-rim edge
    order = np.argsort(key, kind="stable")
    ks = key[order]
    lo, hi = np.searchsorted(ks, key[h], "left"), np.searchsorted(ks, key[h], "right")
    two = (hi - lo) == 2
    pair = np.where(two, order[np.minimum(lo + 1, len(order) - 1)], -1)   # its other half-edge
    pair = np.where(two & (pair == h), order[lo], pair)
    mate = np.where(two, tri[np.maximum(pair, 0)], -1)
    cand = np.flatnonzero((per.max(1) > 0) & ((hi - lo) <= 2) & (err > 0) & ~frozen
                          & ~frozen[np.maximum(mate, 0)])
    cand = cand[np.argsort(-err[cand], kind="stable")]
    take = cand[_claim(cand, mate[cand], err[cand], len(T))][:most]
    if len(take) == 0:
        return np.zeros((0, 3)), T, np.arange(len(T)), np.zeros(len(T), bool)
    mid = n + np.arange(len(take))
    midpoints = 0.5 * (V[he[h[take], 0]] + V[he[h[take], 1]])
    # every triangle on a split edge becomes two: (a, m, c) and (m, b, c), a -> b its own edge
    both = mate[take] >= 0
    owners = np.concatenate([take, mate[take][both]])
    m_of = np.concatenate([mid, mid[both]])
    edge_h = np.concatenate([h[take], pair[take][both]])
    a, b = he[edge_h, 0], he[edge_h, 1]
    c = T[owners, (corner[edge_h] + 2) % 3]
    keep = np.ones(len(T), bool)
    keep[owners] = False
    parent = np.concatenate([np.flatnonzero(keep), owners, owners])
    fresh = np.arange(len(parent)) >= keep.sum()
    return midpoints, np.concatenate([T[keep], np.stack([a, m_of, c], 1), np.stack([m_of, b, c], 1)]), parent, fresh


def _unclean_edges(V: np.ndarray, faces: np.ndarray, rim: np.ndarray, nk: int) -> np.ndarray:
    """Keys of the faces' edges that are not clean: used by more than two faces, twice the
    same way (polymesh.graph's nonmanifold and misoriented edges), or by two where it is
    also the rim's (the mesh's own face is the other one)."""
    m = PolyMesh(V, faces)
    bad = np.concatenate([nonmanifold_edges(m), misoriented_edges(m)])
    uniq, _, counts = edge_groups(m)
    ku = _keys(uniq[:, 0], uniq[:, 1], nk)
    return np.unique(np.concatenate([_keys(bad[:, 0], bad[:, 1], nk), ku[(counts > 1) & np.isin(ku, rim)]]))


def _faults(V: np.ndarray, T: np.ndarray, rim: np.ndarray, nk: int) -> np.ndarray:
    """Per triangle: has an edge that is not clean (`_unclean_edges`)."""
    _, tri, _, key = _edge_table(T, nk)
    bad = np.isin(key, _unclean_edges(V, T, rim, nk))
    return np.bincount(tri[bad], minlength=len(T)) > 0


def _unmake(own: np.ndarray, changed: np.ndarray) -> np.ndarray:
    """The decoded face of each triangle (-1: none) once `changed` triangles are new: a
    decoded face with any triangle changed is no longer whole, so none of its triangles
    stands for it."""
    broken = np.unique(own[changed & (own >= 0)])
    return np.where(changed | np.isin(own, broken), -1, own)


def _count(own: np.ndarray) -> int:
    """Faces out: the whole decoded faces plus the loose triangles."""
    return len(np.unique(own[own >= 0])) + int((own < 0).sum())


def refine_patch(vertices: np.ndarray, new_vertices: np.ndarray, faces: np.ndarray, rim_edges: np.ndarray,
                 locator: TriangleLocator, budget: int, rounds: int = 8, share: float = 0.25, density: int = 4,
                 fit_iterations: int = 4, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(new vertices, faces, mean distance before, after) of the patch refined on the reference.

    `vertices`: the mesh's (never moved); `faces` index them then `new_vertices`;
    `rim_edges` (R, 2): the mesh's edges among the patch's vertices (`rim_edges_of`: never
    flipped, split or made again); `budget`: the most faces the result may have (a patch at
    or over it is only flipped); `share`: at most this share of the triangles split in a
    round; `tol`: a distance below which nothing is worth changing.  Faces that no change
    touched are returned as they were (quads stay quads), then the changed ones as
    triangles, padded to the faces' width."""
    faces = np.asarray(faces, dtype=np.int64)
    new_vertices = np.asarray(new_vertices, dtype=np.float64).reshape(-1, 3)
    n0 = len(vertices)
    V = np.concatenate([vertices, new_vertices])
    T, own = triangulate(PolyMesh(V, faces))
    if len(T) == 0 or len(locator.owner) == 0:
        return new_vertices, faces, np.nan, np.nan
    nk = len(V) + rounds * max(budget, len(T)) + 1      # more than any vertex id a split makes
    re = np.asarray(rim_edges, dtype=np.int64).reshape(-1, 2)
    rim = np.unique(_keys(re[:, 0], re[:, 1], nk))

    def mean(errors, T):
        e, a = errors(T)
        return float(e.sum() / max(a.sum(), 1e-300)), e

    errors = _Errors(V, locator, density, T)
    before, err = mean(errors, T)
    if not before > tol:
        return new_vertices, faces, before, before
    # a decoded face with a triangle on an edge that is not clean (a quad folded onto a
    # neighbour, say) is never changed: its triangles could not stand alone
    bad = _faults(V, T, rim, nk)
    frozen = bad | np.isin(own, own[bad])
    T1, flipped = _flips(V, T, rim, errors, nk, frozen)
    now, err1 = mean(errors, T1)
    best = before
    if now < before - tol and _count(_unmake(own, flipped)) <= max(budget, len(faces)):
        T, own, best, err = T1, _unmake(own, flipped), now, err1
    most = None                              # splits per round; halved after a round that did not pay
    for _ in range(rounds):
        room = budget - _count(own)
        if room < 2:
            break
        most = max(1, min(int(share * len(T)), room // 2, most or len(T)))
        pos, T2, parent, fresh = _splits(V, T, rim, err, most, nk, frozen)
        if len(pos) == 0:
            break
        frozen2 = frozen[parent]                 # a frozen triangle is never split
        own2 = _unmake(own[parent], fresh)
        nv, _, _ = fit_patch(vertices, np.concatenate([V[n0:], pos]), T2, locator, iterations=fit_iterations,
                             density=density)
        V2 = np.concatenate([vertices, nv])
        errors2 = _Errors(V2, locator, density, T2)
        T2, flipped = _flips(V2, T2, rim, errors2, nk, frozen2)
        own2 = _unmake(own2, flipped)
        now, err2 = mean(errors2, T2)
        if now < best - tol and _count(own2) <= budget:
            V, T, own, frozen, best, err = V2, T2, own2, frozen2, now, err2
            most = None
        elif most == 1:
            break
        else:
            most //= 2
    whole = np.unique(own[own >= 0])
    loose = np.pad(T[own < 0], ((0, 0), (0, faces.shape[1] - 3)), constant_values=-1)
    out = np.concatenate([faces[whole], loose])
    if len(_unclean_edges(V, out, rim, nk)) > len(_unclean_edges(V, faces, rim, nk)):   # never seen
        return new_vertices, faces, before, before
    return V[n0:], out, before, best


def rim_edges_of(faces: np.ndarray, kept_faces: np.ndarray) -> np.ndarray:
    """The kept faces' edges between vertices that the patch uses: the rim the patch is
    welded to, and any other edge of the mesh a flip must not create a second time."""
    f = np.asarray(faces)
    he_k, _ = half_edges(np.asarray(kept_faces))
    used = np.unique(f[f >= 0])
    on = np.isin(he_k, used).all(1)
    return unique_pairs(np.sort(he_k[on], axis=1)) if on.any() else np.zeros((0, 2), np.int64)
