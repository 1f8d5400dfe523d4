"""The face graph of a polygon mesh: edges, face adjacency, BFS rings, boundaries,
components and shortest paths.  Everything vectorized; results cached on the mesh."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from .mesh import PolyMesh, _next_corner_index


def unique_pairs(pairs: np.ndarray, return_inverse: bool = False, return_counts: bool = False):
    """`np.unique(pairs, axis=0, ...)` for non-negative integer pairs (k, 2), the same output
    in the same (lexicographic) order, through one int64 key per pair: numpy's row-wise unique
    sorts a structured view, ten times slower on a dense reference's edges."""
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    n = np.int64(int(p[:, 1].max()) + 1 if len(p) else 1)
    out = np.unique(p[:, 0] * n + p[:, 1], return_inverse=return_inverse, return_counts=return_counts)
    if not (return_inverse or return_counts):
        return np.stack([out // n, out % n], axis=1)
    key, *rest = out
    return (np.stack([key // n, key % n], axis=1), *rest)


def half_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The half-edges (E, 2) as (from, to) in winding order of a padded face array (-1 for
    missing corners), and the face of each."""
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim == 2 and f.shape[1] == 3 and (len(f) == 0 or f.min() >= 0):
        # all triangles (a dense reference): the same rows without the padding's masks
        return np.stack([f.reshape(-1), f[:, [1, 2, 0]].reshape(-1)], axis=1), np.repeat(np.arange(len(f)), 3)
    valid = f >= 0
    nxt = np.take_along_axis(f, _next_corner_index(f), axis=1)
    return np.stack([f[valid], nxt[valid]], axis=1), np.nonzero(valid)[0]


def directed_edges(mesh: PolyMesh) -> tuple[np.ndarray, np.ndarray]:
    """All half-edges (E, 2) as (from, to) in winding order, and the face of each."""
    return mesh.cached("directed_edges", lambda: half_edges(mesh.faces))


def edge_groups(mesh: PolyMesh):
    """Undirected edges: (unique (U, 2) sorted vertex pairs, inverse map half-edge -> U,
    count of half-edges per undirected edge)."""

    def build():
        he, _ = directed_edges(mesh)
        key = np.sort(he, axis=1)
        uniq, inv, counts = unique_pairs(key, return_inverse=True, return_counts=True)
        return uniq, inv.reshape(-1), counts

    return mesh.cached("edge_groups", build)


def face_adjacency(mesh: PolyMesh) -> sp.csr_matrix:
    """Symmetric (F, F) boolean CSR: faces that share an edge.  On a non-manifold edge every
    pair of its faces is adjacent."""

    def build():
        he, face_of = directed_edges(mesh)
        _, inv, counts = edge_groups(mesh)
        order = np.argsort(inv, kind="stable")
        g = inv[order]
        fo = face_of[order]
        starts = np.r_[0, np.flatnonzero(np.diff(g)) + 1]
        sizes = np.diff(np.r_[starts, len(g)])
        rows, cols = [], []
        two = starts[sizes == 2]
        rows.append(fo[two])
        cols.append(fo[two + 1])
        for s, n in zip(starts[sizes > 2], sizes[sizes > 2]):  # non-manifold edges are rare
            idx = fo[s : s + n]
            a, b = np.triu_indices(n, 1)
            rows.append(idx[a])
            cols.append(idx[b])
        r = np.concatenate(rows)
        c = np.concatenate(cols)
        keep = r != c
        r, c = r[keep], c[keep]
        n = mesh.n_faces
        m = sp.coo_matrix((np.ones(2 * len(r), dtype=bool), (np.r_[r, c], np.r_[c, r])), shape=(n, n))
        m = m.tocsr()
        m.sum_duplicates()
        m.data[:] = True
        return m

    return mesh.cached("face_adjacency", build)


def _mask(n: int, faces) -> np.ndarray:
    m = np.zeros(n, dtype=bool)
    m[np.asarray(faces, dtype=np.int64)] = True
    return m


def neighbors(mesh: PolyMesh, faces) -> np.ndarray:
    """Faces adjacent to any face of `faces`, excluding `faces` themselves."""
    adj = face_adjacency(mesh)
    faces = np.asarray(faces, dtype=np.int64)
    hit = np.unique(adj[faces].indices)
    return hit[~_mask(mesh.n_faces, faces)[hit]]


def bfs_rings(mesh: PolyMesh, seeds, rings: int, within=None) -> list[np.ndarray]:
    """Ring 0 is the seed set; ring r holds the faces at graph distance exactly r.
    `within` (a boolean mask) restricts growth to those faces."""
    seen = _mask(mesh.n_faces, seeds)
    out = [np.flatnonzero(seen)]
    adj = face_adjacency(mesh)
    frontier = out[0]
    for _ in range(rings):
        if len(frontier) == 0:
            break
        cand = np.unique(adj[frontier].indices)
        cand = cand[~seen[cand]]
        if within is not None:
            cand = cand[within[cand]]
        seen[cand] = True
        out.append(cand)
        frontier = cand
    return out


def grow(mesh: PolyMesh, seeds, rings: int, within=None) -> np.ndarray:
    """Seeds plus every face within `rings` BFS rings of them (sorted face ids)."""
    return np.sort(np.concatenate(bfs_rings(mesh, seeds, rings, within)))


def connected_components(mesh: PolyMesh, faces=None) -> list[np.ndarray]:
    """Connected components over shared edges, of the whole mesh or of the subset `faces`,
    largest first."""
    adj = face_adjacency(mesh)
    if faces is None:
        faces = np.arange(mesh.n_faces)
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) == 0:
        return []
    sub = adj[faces][:, faces]
    n, labels = csgraph.connected_components(sub, directed=False)
    order = np.argsort(labels, kind="stable")
    groups = np.split(faces[order], np.flatnonzero(np.diff(labels[order])) + 1)
    return sorted(groups, key=len, reverse=True)


def open_parts(mesh: PolyMesh) -> np.ndarray:
    """Per face: does its edge-connected part have an open edge (a sheet, an open shell),
    rather than being closed?"""
    def build():
        _, labels = csgraph.connected_components(face_adjacency(mesh), directed=False)
        _, fo = open_half_edges(mesh)
        is_open = np.zeros(labels.max() + 1 if len(labels) else 0, bool)
        is_open[labels[fo]] = True
        return is_open[labels]

    return mesh.cached("open_parts", build)


def is_connected(mesh: PolyMesh, faces) -> bool:
    return len(connected_components(mesh, faces)) == 1


def shortest_path(mesh: PolyMesh, sources, targets) -> np.ndarray | None:
    """A shortest face path (BFS on the face graph) from any face of `sources` to any face of
    `targets`, endpoints included; None when they lie in different components."""
    adj = face_adjacency(mesh).astype(np.float32)
    sources = np.asarray(sources, dtype=np.int64)
    dist, pred, src = csgraph.dijkstra(adj, directed=False, indices=sources, unweighted=True,
                                       min_only=True, return_predecessors=True)
    targets = np.asarray(targets, dtype=np.int64)
    d = dist[targets]
    if not np.isfinite(d).any():
        return None
    node = int(targets[np.argmin(d)])
    path = [node]
    while pred[node] >= 0:
        node = int(pred[node])
        path.append(node)
    return np.array(path[::-1], dtype=np.int64)


def open_half_edges(mesh: PolyMesh) -> tuple[np.ndarray, np.ndarray]:
    """Half-edges (from, to) whose undirected edge is used by exactly one face, in the
    winding of that face, and that face."""

    def build():
        he, face_of = directed_edges(mesh)
        if mesh.is_cached("edge_groups") or len(he) == 0:
            _, inv, counts = edge_groups(mesh)
            single = counts[inv] == 1
        else:
            # one sort of the edge keys, no inverse map: a dense reference's open edges (most
            # often none) without edge_groups' argsort of millions of half-edges
            lo, hi = np.minimum(he[:, 0], he[:, 1]), np.maximum(he[:, 0], he[:, 1])
            key = lo * np.int64(int(hi.max()) + 1) + hi
            s = np.sort(key)
            alone = np.ones(len(s), dtype=bool)
            same = s[1:] == s[:-1]
            alone[1:] &= ~same
            alone[:-1] &= ~same
            lone = s[alone]
            single = np.isin(key, lone) if len(lone) else np.zeros(len(key), dtype=bool)
        return he[single], face_of[single]

    return mesh.cached("open_half_edges", build)


def key_lookup(keys: np.ndarray):
    """A function from query keys to the index of the one equal key in `keys`; -1 where
    there is none, or more than one."""
    order = np.argsort(keys, kind="stable")
    sk = keys[order]

    def find(k):
        i = np.minimum(np.searchsorted(sk, k), len(sk) - 1)
        j = np.minimum(i + 1, len(sk) - 1)
        unique = (sk[i] == k) & ((i + 1 >= len(sk)) | (sk[j] != k))
        return np.where(unique, order[i], -1)

    return find


def rim_cycles(mesh: PolyMesh, halfedges: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The open half-edges `halfedges` (a subset of `open_half_edges(mesh)[0]`, any order)
    chained into vertex-simple loops in face winding: (vertex ids, index into `halfedges` of
    the edge loop[k] -> loop[k + 1]) per loop.

    Each edge u -> v is followed by the open edge out of v that comes next turning through
    the faces around v (the fan of its own face), so where two rims touch at a vertex (a
    pinch: a hole that touches another hole or the outline) each keeps its own edges; where
    that edge is not in the subset, by the one edge of the subset out of v, if there is one.
    A walk that passes a vertex twice is split there into simple loops; edges whose walk does
    not close (a rim through a non-manifold edge) are left out."""
    he = np.asarray(halfedges, dtype=np.int64).reshape(-1, 2)
    if len(he) == 0:
        return []
    n_v = np.int64(max(mesh.n_vertices, int(he.max()) + 1))
    all_he, face_of = directed_edges(mesh)
    # the next half-edge of the same face (corners of a face are contiguous, in winding order)
    starts = np.r_[0, np.flatnonzero(np.diff(face_of)) + 1]
    sizes = np.diff(np.r_[starts, len(face_of)])
    first, size = np.repeat(starts, sizes), np.repeat(sizes, sizes)
    nxt = first + (np.arange(len(face_of)) - first + 1) % size
    find = key_lookup(all_he[:, 0] * n_v + all_he[:, 1])   # half-edge index by (from, to); -1

    # turn through the fan around v: from u -> v to the face's v -> w, across to its twin
    # w -> v, to that face's v -> x, ... until an edge out of v with no twin
    g = find(he[:, 0] * n_v + he[:, 1])
    g = np.where(g >= 0, nxt[np.maximum(g, 0)], -1)
    out = np.full(len(he), -1, dtype=np.int64)
    active = g >= 0
    for _ in range(256):
        if not active.any():
            break
        a = np.flatnonzero(active)
        gg = g[a]
        twin = find(all_he[gg, 1] * n_v + all_he[gg, 0])
        stop = twin < 0
        out[a[stop]] = gg[stop]
        g[a[~stop]] = nxt[twin[~stop]]
        active[a[stop]] = False
    # the successor within the subset
    succ = np.full(len(he), -1, dtype=np.int64)
    has = out >= 0
    succ[has] = key_lookup(he[:, 0] * n_v + he[:, 1])(all_he[out[has], 0] * n_v + all_he[out[has], 1])
    out_count = np.bincount(he[:, 0], minlength=int(n_v))
    only = np.full(int(n_v), -1, dtype=np.int64)
    only[he[:, 0]] = np.arange(len(he))
    lone = (succ < 0) & (out_count[he[:, 1]] == 1)
    succ[lone] = only[he[lone, 1]]

    loops = []
    used = np.zeros(len(he), bool)
    for s in range(len(he)):
        if used[s]:
            continue
        walk, j = [], s
        while j >= 0 and not used[j]:
            used[j] = True
            walk.append(j)
            j = int(succ[j])
        if j != s:                              # did not close
            continue
        # split at repeated vertices: each return to a vertex closes a simple loop
        stack, at = [], {}
        for e in walk:
            v = int(he[e, 0])
            if v in at:
                cut = at[v]
                loop_e = stack[cut:]
                for x in loop_e:
                    del at[int(he[x, 0])]
                del stack[cut:]
                if len(loop_e) >= 3:
                    loops.append(np.asarray(loop_e))
            at[v] = len(stack)
            stack.append(e)
        if len(stack) >= 3:
            loops.append(np.asarray(stack))
    return [(he[e, 0], e) for e in loops]


def boundary_edges(mesh: PolyMesh) -> np.ndarray:
    """Half-edges (from, to) whose undirected edge is used by exactly one face, in the
    winding of that face."""
    return open_half_edges(mesh)[0]


def nonmanifold_edges(mesh: PolyMesh) -> np.ndarray:
    uniq, _, counts = edge_groups(mesh)
    return uniq[counts > 2]


def misoriented_edges(mesh: PolyMesh) -> np.ndarray:
    """Edges (u < v) that two faces run the same way: their windings disagree across it."""
    he, _ = directed_edges(mesh)
    if len(he) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    n = np.int64(max(mesh.n_vertices, int(he.max()) + 1))
    key = np.sort(he[:, 0] * n + he[:, 1])               # one int per half-edge: fast to sort
    dup = np.unique(key[1:][key[1:] == key[:-1]])
    e = np.sort(np.stack([dup // n, dup % n], axis=1), axis=1)
    return unique_pairs(e)


def boundary_loops(mesh: PolyMesh) -> list[np.ndarray]:
    """Boundary edges chained into vertex loops, following face winding.  Where a boundary
    vertex has several outgoing boundary edges (a pinch), loops are split there."""
    be = boundary_edges(mesh)
    if len(be) == 0:
        return []
    order = np.argsort(be[:, 0], kind="stable")
    be = be[order]
    used = np.zeros(len(be), dtype=bool)
    start_of = {}
    for i, v in enumerate(be[:, 0]):
        start_of.setdefault(int(v), []).append(i)
    loops = []
    for i in range(len(be)):
        if used[i]:
            continue
        loop = []
        j = i
        while j is not None and not used[j]:
            used[j] = True
            loop.append(int(be[j, 0]))
            nxt = [k for k in start_of.get(int(be[j, 1]), []) if not used[k]]
            j = nxt[0] if nxt else None
        loops.append(np.array(loop, dtype=np.int64))
    return loops


def region_boundary_vertices(mesh: PolyMesh, region) -> np.ndarray:
    """Vertices on the edges between `region` and the rest of the mesh (the exposed
    boundary once the region is removed)."""
    he, _ = directed_edges(mesh)
    _, inv, _ = edge_groups(mesh)
    return np.unique(he[_shared_edges(mesh, region)[inv]])


def region_rim(mesh: PolyMesh, region) -> np.ndarray:
    """(R, 2) half-edges (from, to) of `region`'s faces, in their winding order, on an edge
    shared with a face outside the region: the rim a patch that replaces the region must
    traverse the same way (edges on the mesh's own border are not in it)."""
    he, face_of = directed_edges(mesh)
    _, inv, _ = edge_groups(mesh)
    inside = _mask(mesh.n_faces, region)[face_of]
    return he[inside & _shared_edges(mesh, region)[inv]]


def _shared_edges(mesh: PolyMesh, region) -> np.ndarray:
    """Per undirected edge (`edge_groups` order): is it used both by a face of `region` and
    by a face outside it?"""
    uniq, inv, _ = edge_groups(mesh)
    _, face_of = directed_edges(mesh)            # edge_groups' half-edges, in the same order
    inside = _mask(mesh.n_faces, region)[face_of]
    in_count = np.bincount(inv[inside], minlength=len(uniq))
    out_count = np.bincount(inv[~inside], minlength=len(uniq))
    return (in_count > 0) & (out_count > 0)


def edge_island(mesh: PolyMesh, faces) -> bool:
    """Does no edge of the `faces` belong to a face outside them (loose fragments, joined to
    the rest of the mesh at most by vertices)?"""
    return not _shared_edges(mesh, faces).any()


def triangle_boundary(F: np.ndarray) -> np.ndarray:
    """The half-edges (k, 2) of triangles F that no triangle of F runs the other way."""
    he = np.stack([F, np.roll(F, -1, 1)], 2).reshape(-1, 2)
    m = int(F.max()) + 1
    return he[~np.isin(he[:, 0] * m + he[:, 1], he[:, 1] * m + he[:, 0])]


def triangle_outlines(F: np.ndarray) -> list[np.ndarray] | None:
    """The boundary cycles of triangles F (vertex ids, in face winding: the triangles on the
    left), or None where the boundary pinches (a vertex on two of its runs)."""
    bd = triangle_boundary(F)
    if not len(bd):
        return []
    if len(np.unique(bd[:, 0])) != len(bd):
        return None
    nxt = dict(zip(bd[:, 0].tolist(), bd[:, 1].tolist()))
    cycles, seen = [], set()
    for a in nxt:
        if a in seen:
            continue
        cyc, x = [a], nxt[a]
        seen.add(a)
        while x != a:
            if x in seen or x not in nxt:
                return None
            cyc.append(x)
            seen.add(x)
            x = nxt[x]
        cycles.append(np.array(cyc))
    return cycles


def triangle_pinches(F: np.ndarray) -> np.ndarray:
    """Vertices that start more than one boundary half-edge of triangles F."""
    u, c = np.unique(triangle_boundary(F)[:, 0], return_counts=True)
    return u[c > 1]
