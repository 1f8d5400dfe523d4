"""Hole loops (ours, for the classical fills and the graft): the open loops a repair region
runs along, each with Liepa's triangulation of it (repair/liepa.py).

- `target_loops`: every open loop with an edge on the target's faces, as `HoleLoop`s.  With a
  reference, a loop made only of the reference's own open edges is an opening it has too
  (never filled); a loop that mixes them with others is a hole at a border, whose hole chains
  are closed along the reference's rim (`_rim_path`) or through other chains (`_bridges`).
- `with_islands`: holes with loose pieces floating in them filled as a ring round them.
- `fill_loops` / `fill_new_openings`: the loops of given open edges, or of the edges a removal
  exposed, triangulated.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.sparse import csgraph

from configs import GateConfig
from polymesh import PolyMesh
from polymesh.graph import edge_groups, face_adjacency, open_half_edges, rim_cycles
from polymesh.proximity import distance_to_triangles
from polymesh.triangulate import triangulate

from .liepa import triangulate_loop

MAX_LOOP = 200   # loops longer than this are not filled (O(n^3))


class HoleLoop(NamedTuple):
    """One open loop of a target: `loop`, its vertex ids in fill orientation (ids from
    `n_vertices` on are `rim_points`, reference rim points that close a hole at a border);
    `triangles` (t, 3), Liepa's fill of it in those ids, or None for an opening the
    reference has too (never filled)."""
    triangles: np.ndarray | None
    loop: list
    rim_points: np.ndarray

    @property
    def opening(self) -> bool:
        return self.triangles is None


_NO_POINTS = np.zeros((0, 3))


def fill_loops(mesh: PolyMesh, halfedges: np.ndarray, faces_of: np.ndarray, reference=None,
               facing_radius: float | None = None, touching: set | None = None) -> tuple[list, list]:
    """Chain the open half-edges (u -> v) of the faces along holes into simple loops
    (`graph.rim_cycles`: split where rims touch at a vertex) and fill each.  Returns
    (triangles (t, 3) per loop, loop vertex ids per loop); the fill runs each rim edge
    opposite to its mesh face (v -> u).  Loops longer than MAX_LOOP are skipped, and so is
    the outline of a loose face (all its edges open): a fill would be its reversed twin; with
    `touching` (vertex ids), so is every loop with none of them.  With a `reference`, Liepa's
    programme judges triangles by the gate's facing test at `facing_radius`."""
    tris, loops = [], []
    for verts, edges in _cycles(mesh, halfedges, faces_of, touching):
        if len(verts) > MAX_LOOP or loose_piece(mesh, np.asarray(faces_of)[edges], verts):
            continue
        t, loop = _fill_cycle(mesh, verts, edges, faces_of, reference, facing_radius)
        tris.append(t)
        loops.append(loop)
    return tris, loops


def _cycles(mesh: PolyMesh, halfedges: np.ndarray, faces_of: np.ndarray, touching: set | None) -> list:
    """`graph.rim_cycles` less loose faces' outlines and, with `touching`, the loops with none
    of those vertices."""
    faces_of = np.asarray(faces_of)
    return [(v, e) for v, e in rim_cycles(mesh, halfedges) if len(np.unique(faces_of[e])) > 1
            and (touching is None or not touching.isdisjoint(v.tolist()))]


def loose_piece(mesh: PolyMesh, faces: np.ndarray, loop: np.ndarray) -> bool:
    """Do `faces` (those along a hole's loop) make one edge-connected part with no vertex off
    the loop (two triangles of a split quad, loose)?  A fill would be their reversed twin."""
    labels = _part_labels(mesh)
    part = np.unique(labels[faces])
    if len(part) != 1:
        return False
    f = mesh.faces[labels == part[0]]
    return bool(np.isin(f[f >= 0], loop).all())


def _part_labels(mesh: PolyMesh) -> np.ndarray:
    """Each face's edge-connected part."""
    return mesh.cached("face_parts", lambda: csgraph.connected_components(face_adjacency(mesh), directed=False)[1])


def _fill_cycle(mesh: PolyMesh, verts: np.ndarray, edges: np.ndarray, faces_of: np.ndarray, reference,
                facing_radius: float | None) -> tuple:
    """Liepa's triangles (mesh vertex ids) and the loop (fill orientation) of one rim cycle."""
    loop = verts[::-1]
    # the fill edge loop[i] -> loop[i + 1] runs along the mesh edge edges[::-1][i + 1]:
    # triangulate_loop wants the normal of the face across it
    adj = np.roll(mesh.face_normals()[np.asarray(faces_of)[edges[::-1]]], -1, axis=0)
    t = triangulate_loop(mesh.vertices[loop], adj, mesh_chords(mesh, loop), reference, facing_radius)
    return loop[t], loop.tolist()


def mesh_chords(mesh: PolyMesh, loop) -> np.ndarray:
    """Pairs of positions in `loop` whose vertices an edge of two mesh faces already joins
    (one more face would make it non-manifold; an open edge can take one)."""
    uniq, _, counts = edge_groups(mesh)
    uniq = uniq[counts >= 2]
    loop = np.asarray(loop, dtype=np.int64)
    pos = np.full(max(mesh.n_vertices, int(loop.max()) + 1), -1, dtype=np.int64)
    pos[loop] = np.arange(len(loop))
    e = uniq[(uniq < len(pos)).all(1)]
    p = pos[e]
    return p[(p >= 0).all(1)]


def fill_new_openings(before: PolyMesh, after: PolyMesh, reference=None,
                      facing_radius: float | None = None) -> tuple[list, list]:
    """fill_loops on the edges open in `after` that `before` had closed (vertex ids shared):
    the rim a removal exposed, or the cracks a patch left."""
    he, fo = open_half_edges(after)
    if len(he) == 0:
        return [], []
    was_open, _ = open_half_edges(before)
    old = set(map(tuple, np.sort(was_open, 1).tolist()))
    new = np.array([tuple(e) not in old for e in np.sort(he, 1).tolist()], bool)
    if not new.any():
        return [], []
    return fill_loops(after, he[new], fo[new], reference, facing_radius)


def _across(mesh: PolyMesh, he: np.ndarray, fo: np.ndarray) -> dict:
    """Open half-edge (u, v) -> the normal of its face: the face across the fill edge v -> u."""
    normals = mesh.face_normals()
    return {(int(u), int(v)): normals[f] for (u, v), f in zip(he.tolist(), fo.tolist())}


def _loose_pieces(mesh: PolyMesh, he: np.ndarray, fo: np.ndarray, along: np.ndarray, most: int = 8) -> list:
    """The outlines (vertex ids, in the faces' own winding) of the loose pieces: edge-connected
    parts of at most `most` faces with no vertex off their one open outline, none of it
    along the reference's rim (a loose face, two triangles of a split quad)."""
    labels = _part_labels(mesh)
    n_part = labels.max() + 1
    count = np.bincount(labels, minlength=n_part)
    f = mesh.faces
    on_open = np.zeros(mesh.n_vertices + 1, bool)
    on_open[he.ravel()] = True
    on_open[-1] = True                               # (a padding slot)
    inner = ~on_open[np.where(f >= 0, f, mesh.n_vertices)].all(1)
    ok = (count <= most) & (np.bincount(labels, inner, minlength=n_part) == 0)
    ok &= np.bincount(labels[fo[along]], minlength=n_part) == 0
    ok &= np.bincount(labels[fo], minlength=n_part) > 0
    single = np.zeros(n_part, np.int64)
    single[labels] = np.arange(mesh.n_faces)         # the face of a one-face part
    sizes = mesh.face_sizes
    out = [f[g][:sizes[g]] for g in single[np.flatnonzero(ok & (count == 1))]]
    multi = np.flatnonzero(ok & (count > 1))
    order = np.argsort(labels[fo], kind="stable")
    starts = np.searchsorted(labels[fo][order], multi)
    ends = np.searchsorted(labels[fo][order], multi, side="right")
    for a, b in zip(starts, ends):
        cyc = rim_cycles(mesh, he[order[a:b]])
        if len(cyc) == 1:
            out.append(cyc[0][0])
    return out


def with_islands(mesh: PolyMesh, loops: list[HoleLoop], reference, gate: GateConfig) -> list[HoleLoop]:
    """The loops with each hole that has loose pieces inside it (ours: a face every edge of
    which is open, or a few with no vertex off their outline, none along the reference's
    rim, all its corners within the hole's
    bounding ball, and within gap of the hole's plain fill unless it is pinched to the rim
    at a corner) filled as a ring round them: the hole's loop and the island's outline
    joined by a keyhole cut between their closest vertices, one polygon for Liepa's
    programme; an island pinched to the hole at one corner is a detour of the loop there (a
    hole grown round a face leaves the face floating in it, and a fill that ignores it
    covers the surface there twice, or not at all).  The same list (`is` loops)
    when no hole has an island."""
    he, fo = open_half_edges(mesh)
    if len(he) == 0:
        return loops
    gap = gate.reference_gap
    along = reference.rim_half_edges(mesh, gap)
    loose = _loose_pieces(mesh, he, fo, along)
    if not loose:
        return loops
    V = mesh.vertices
    across = _across(mesh, he, fo)
    out, used, changed = [], set(), False
    for t, lp, extra in loops:
        if t is None:
            out.append(HoleLoop(t, lp, extra))
            continue
        Vx = np.concatenate([V, extra])                  # a bite's rim points after the mesh's
        c = Vx[lp].mean(0)
        r = np.linalg.norm(Vx[lp] - c, axis=1).max()
        poly = list(lp)
        for f, corners in enumerate(loose):
            shared = set(corners.tolist()) & set(poly)
            if f in used or len(shared) > 1 or (np.linalg.norm(V[corners] - c, axis=1) > r).any():
                continue
            if not shared and (distance_to_triangles(V[corners], Vx, np.asarray(t), max_dist=gap) > gap).any():
                continue                                 # a free island must lie on the hole's plain fill
            island = corners[::-1].tolist()              # its outline in fill orientation
            if shared:                                   # pinched to the hole at a corner: the detour there
                v = shared.pop()
                k, j = poly.index(v), island.index(v)
                poly = poly[:k + 1] + island[j + 1:] + island[:j] + poly[k:]
            else:
                d = np.linalg.norm(Vx[poly][:, None] - V[island][None], axis=2)
                i, j = np.unravel_index(np.argmin(d), d.shape)
                poly = poly[i:] + poly[:i + 1] + island[j:] + island[:j + 1]
            used.add(f)
        if len(poly) == len(lp):
            out.append(HoleLoop(t, lp, extra))
            continue
        changed = True
        n = len(poly)
        adj = np.array([across.get((b, a), np.zeros(3)) for a, b in zip(poly, poly[1:] + poly[:1])])
        # the two copies of each cut end are never joined (a chord of length 0)
        pos = {}
        for k, v in enumerate(poly):
            pos.setdefault(v, []).append(k)
        twins = [(ks[0], k) for ks in pos.values() if len(ks) > 1 for k in ks[1:]]
        taken = np.concatenate([mesh_chords(mesh, poly).reshape(-1, 2), np.array(twins).reshape(-1, 2)])
        tri = np.asarray(poly)[triangulate_loop(Vx[poly], adj, taken, reference, gate.facing_radius)]
        if n > 3 and (tri[:, 0] == tri[:, 1]).any() | (tri[:, 1] == tri[:, 2]).any() | (tri[:, 0] == tri[:, 2]).any():
            out.append(HoleLoop(t, lp, extra))                   # no fill avoids a cut end's twin
            continue
        out.append(HoleLoop(tri, poly, extra))
    return out if changed else loops


def _douglas_peucker(P: np.ndarray, tol: float) -> np.ndarray:
    """Douglas-Peucker on a polyline (n, 3): indices of the points kept (both ends always)."""
    keep = np.zeros(len(P), bool)
    keep[[0, -1]] = True
    stack = [(0, len(P) - 1)]
    while stack:
        i, k = stack.pop()
        if k - i < 2:
            continue
        seg = P[k] - P[i]
        ln = np.linalg.norm(seg)
        rel = P[i + 1:k] - P[i]
        if ln > 0:
            d = np.linalg.norm(rel - np.outer(rel @ seg / ln ** 2, seg), axis=1)
        else:
            d = np.linalg.norm(rel, axis=1)
        j = int(np.argmax(d))
        if d[j] > tol:
            keep[i + 1 + j] = True
            stack += [(i, i + 1 + j), (i + 1 + j, k)]
    return np.flatnonzero(keep)


def _rim_path(mesh: PolyMesh, reference, a: int, b: int, gap: float, tol: float,
              own_part: bool = False) -> np.ndarray | None:
    """Where a hole at a border reaches out beyond the chord b -> a (a leaf's tip bitten off),
    the reference's own rim says where the surface ended: the points of the reference's open
    rim from near b to near a, on the side the mesh does not cover, simplified to within
    `tol` (Douglas-Peucker), without the two ends.  (0, 3) when the chord itself is the rim;
    None when the rim cannot be followed (no reference rim at both ends, or on two loops).
    `own_part`: where the mesh lies along both ways, the mesh is only the chain's own part."""
    loops, tree, which, at = reference.rim_loops()
    if tree is None:
        return None
    V = mesh.vertices
    (da, ia), (db, ib) = tree.query(V[a]), tree.query(V[b])
    if da > gap or db > gap or which[ia] != which[ib]:
        return None
    loop = loops[which[ia]]
    n, ja, jb = len(loop), at[ia], at[ib]
    tris, _ = triangulate(mesh)
    ways = []
    for step in (1, -1):                         # the two ways round the loop from b to a
        idx = (jb + step * np.arange(((ja - jb) * step) % n + 1)) % n
        pts = reference.mesh.vertices[loop[idx]]
        inner = pts[1:-1]
        if len(inner) == 0:
            return np.zeros((0, 3))
        ways.append((_uncovered(inner, V, tris, gap), pts))
    free, pts = max(ways, key=lambda w: w[0])
    if free < 0.5:
        if not own_part:
            return None                          # both ways run along the mesh: not a bite
        # ... but another part may lie along the reference's rim (a knob on a plate's border,
        # the far side of an unwelded seam): the bite is the one way the chain's own part
        # leaves uncovered, if there is one
        own = _own_part(mesh, tris, a, b)
        off = [_uncovered(w[1][1:-1], V, own, gap) >= 0.5 for w in ways]
        if sum(off) != 1:
            return None                          # not a bite
        pts = ways[off.index(True)][1]
    return pts[_douglas_peucker(pts, tol)][1:-1]


def _own_part(mesh: PolyMesh, tris: np.ndarray, *verts: int) -> np.ndarray:
    """The triangles (of `triangulate(mesh)`) of the edge-connected parts holding `verts`."""
    labels = _part_labels(mesh)
    _, face_of = triangulate(mesh)
    mine = np.unique(labels[np.flatnonzero((mesh.faces[:, :, None] == np.array(verts)).any(axis=(1, 2)))])
    return tris[np.isin(labels[face_of], mine)]


def _uncovered(points: np.ndarray, V: np.ndarray, tris: np.ndarray, gap: float) -> float:
    """The share of `points` (reference rim points) farther than gap / 2 from the mesh."""
    return float((distance_to_triangles(points, V, tris, max_dist=gap) > gap / 2).mean()) if len(points) else 1.0


def circular_runs(mask: np.ndarray) -> list[np.ndarray]:
    """Maximal circular runs of True in `mask` (not all True), as index arrays in order."""
    n = len(mask)
    start = int(np.flatnonzero(~mask)[0]) + 1         # begin just after a False
    order = (start + np.arange(n)) % n
    m = mask[order]
    cuts = np.flatnonzero(np.diff(np.r_[0, m.astype(np.int8), 0]))
    return [order[a:b] for a, b in zip(cuts[::2], cuts[1::2])]


def target_loops(mesh: PolyMesh, target: np.ndarray, reference, gate: GateConfig) -> list[HoleLoop]:
    """Every open loop with an edge on a target face, with its Liepa triangles.

    With a `reference`, a loop's edges along the reference's own open edges are where the
    surface ends: a loop made only of them is an opening the reference has too, returned
    with no triangles (`HoleLoop.opening`) and never filled; a loop that mixes them with others is a hole at a
    border (a leaf with a bite out of its outline), and each run of the others is filled as a
    polygon closed along the reference's rim between its ends (`_rim_path`; a straight chord
    where that rim is straight), which stays open; the rim points it adds are numbered after
    the mesh's vertices."""
    he, fo = open_half_edges(mesh)
    if len(he) == 0:
        return []
    gap, facing_radius = gate.reference_gap, gate.facing_radius
    inside = np.zeros(mesh.n_faces, bool)
    inside[target] = True
    on_target = set(he[inside[fo]].ravel().tolist())
    out, done = [], set()
    if reference is not None:
        # the closed loops of edges the reference does not share come first: a hole that
        # touches the outline at a vertex is its own loop there, while the whole rim, chained
        # through that vertex, is ambiguous
        hole = ~reference.rim_half_edges(mesh, gap)
        on_rim = {(int(u), int(v)): not h for (u, v), h in zip(he.tolist(), hole)}
        for t, lp in zip(*fill_loops(mesh, he[hole], fo[hole], reference, facing_radius, on_target)):
            if on_target.intersection(lp):
                out.append(HoleLoop(t, lp, _NO_POINTS))
                done.add(frozenset(lp))
    # every loop on the target; only those the fill closes whole are triangulated as loops
    # (a loop that runs mostly along the reference's rim may be long: only its hole chains
    # are filled)
    cycles = _cycles(mesh, he, fo, on_target)
    loops = [v[::-1].tolist() for v, _ in cycles]
    across, unclosed = None, []
    seen = set(done) | {frozenset(lp) for lp in loops}
    # the rim edges those loops already fill: a run of the whole rim chained through a pinch
    # can repeat one, and a second fill on it would make it non-manifold
    claimed = {frozenset(e) for _, lp, _ in out for e in zip(lp, lp[1:] + lp[:1])}

    def free(chain) -> bool:
        return not any(frozenset(e) in claimed for e in zip(chain[:-1].tolist(), chain[1:].tolist()))

    for (verts, edges), lp in zip(cycles, loops):
        if frozenset(lp) in done:
            continue
        whole = len(lp) <= MAX_LOOP
        if reference is None:
            if whole:
                out.append(HoleLoop(_fill_cycle(mesh, verts, edges, fo, None, None)[0], lp, _NO_POINTS))
            continue
        lp = np.asarray(lp)
        # fill edge a -> b runs along the mesh half-edge b -> a
        rim = np.array([on_rim[(int(b), int(a))] for a, b in zip(lp, np.roll(lp, -1))])
        if rim.all():                    # an opening the reference has too: never closed
            out.append(HoleLoop(None, lp.tolist(), _NO_POINTS))
            continue
        if not rim.any():
            if whole and not loose_piece(mesh, fo[edges], verts):
                out.append(HoleLoop(_fill_cycle(mesh, verts, edges, fo, reference, facing_radius)[0], lp.tolist(),
                                    _NO_POINTS))
            continue
        across = _across(mesh, he, fo) if across is None else across
        for run in circular_runs(~rim):                    # edges run[0] .. run[-1]: vertices lp[run[0] .. run[-1] + 1]
            chain = lp[np.r_[run, (run[-1] + 1) % len(lp)]]
            if not on_target.intersection(chain.tolist()) or not free(chain):
                continue
            # closed along the reference's rim from the chain's end back to its start, to
            # within half the gap the gate allows a new open edge to be off that rim
            path = _rim_path(mesh, reference, int(chain[0]), int(chain[-1]), gap, tol=gap / 2)
            if path is None:
                unclosed.append(chain)
            elif (fill := _chain_fill(mesh, reference, facing_radius, [chain], [path], across)) is not None:
                out.append(fill)
    # a chain the rim does not close back to itself may close through other chains: a band
    # cut across a sheet leaves a chain on each side, joined along the rim at both ends; the
    # others may lie off the target, or be what is left of a sheet: a loose face's outline
    if reference is None:
        return out
    others = [c for c in _loose_chains(mesh, he, on_rim, seen) if free(c)]
    touching = [c for c in others if on_target.intersection(c.tolist())]
    mine = len(unclosed) + len(touching)
    if not mine:
        return out
    pool = unclosed + touching + [c for c in others if not on_target.intersection(c.tolist())]
    across = _across(mesh, he, fo) if across is None else across
    bridged = set()
    for cycle, paths in _bridges(mesh, reference, pool, gap):
        if min(cycle) >= mine:                 # no chain of this target in it
            continue
        if (fill := _chain_fill(mesh, reference, facing_radius, [pool[c] for c in cycle], paths, across)) is not None:
            out.append(fill)
            bridged.update(cycle)
    for c, chain in enumerate(unclosed):       # else along the rim its own part leaves, else the chord
        if c in bridged:
            continue
        path = _rim_path(mesh, reference, int(chain[0]), int(chain[-1]), gap, tol=gap / 2, own_part=True)
        if (fill := _chain_fill(mesh, reference, facing_radius, [chain], [np.zeros((0, 3)) if path is None else path],
                                across)) is not None:
            out.append(fill)
    return out


def _loose_chains(mesh: PolyMesh, he: np.ndarray, on_rim: dict, seen: set) -> list:
    """The hole chains (runs of edges the reference does not share, in fill orientation) of
    the open loops not among `seen` (frozensets of loop vertices), a loose face's outline
    included (fill_loops leaves it out: filled alone, it would be its reversed twin)."""
    chains = []
    for verts, _ in rim_cycles(mesh, he):
        lp = verts[::-1]
        if frozenset(lp.tolist()) in seen:
            continue
        rim = np.array([on_rim[(int(b), int(a))] for a, b in zip(lp, np.roll(lp, -1))])
        if rim.all() or not rim.any():
            continue
        chains += [lp[np.r_[run, (run[-1] + 1) % len(lp)]] for run in circular_runs(~rim)]
    return chains


def _chain_fill(mesh: PolyMesh, reference, facing_radius: float, chains: list, paths: list,
                across: dict) -> HoleLoop | None:
    """The HoleLoop (triangles, polygon, rim points) of the polygon chain 0, path 0, chain 1, path 1, ...:
    chains of mesh vertices in fill orientation, each followed by the reference rim points
    (numbered after the mesh's vertices, in order) that lead to the next chain's start.  A
    chain that ends where the next one starts (two rims pinched at a vertex) has it once
    (None when fewer than 3 are left)."""
    n_v = mesh.n_vertices
    poly, adj, k = [], [], 0
    for chain, path in zip(chains, paths):
        poly += [np.asarray(chain), n_v + k + np.arange(len(path))]
        # the normal across each chain edge (fill a -> b is the mesh half-edge b -> a); the rim: none
        adj += [across[(int(b), int(a))] for a, b in zip(chain[:-1], chain[1:])]
        adj += [np.zeros(3)] * (len(path) + 1)
        k += len(path)
    poly, adj = np.concatenate(poly), np.array(adj)       # adj[i]: the edge poly[i] -> poly[i + 1]
    keep = poly != np.roll(poly, -1)
    poly, adj = poly[keep], adj[keep]
    if len(poly) < 3:
        return None
    extra = np.concatenate(paths)
    P = np.concatenate([mesh.vertices, extra])[poly]
    tris = poly[triangulate_loop(P, adj, mesh_chords(mesh, poly), reference, facing_radius)]
    return HoleLoop(tris, poly.tolist(), extra)


def _bridges(mesh: PolyMesh, reference, chains: list, gap: float) -> list:
    """Cycles of hole chains joined along the reference's rim (ours): from each chain's end,
    the reference's open rim is followed, on the side the mesh does not cover (half of it or
    more farther than gap / 2 from the mesh), to the first start of another chain; a cycle
    that comes back to its first chain is one polygon to fill (a strip cut across: the cut's
    two sides).  Returns [(indices into chains, the rim points after each)]."""
    if len(chains) < 2:
        return []
    loops, tree, which, at = reference.rim_loops()
    if tree is None:
        return []
    V = mesh.vertices
    (ds, i_s), (de, i_e) = tree.query(V[[c[0] for c in chains]]), tree.query(V[[c[-1] for c in chains]])
    tris, _ = triangulate(mesh)
    succ = {}
    for k in range(len(chains)):
        if de[k] > gap:
            continue
        L, j = which[i_e[k]], at[i_e[k]]
        n = len(loops[L])
        best = None
        for step in (1, -1):
            starts = [(((at[i_s[m]] - j) * step) % n, m) for m in range(len(chains))
                      if ds[m] <= gap and which[i_s[m]] == L]
            if not starts:
                continue
            steps, m = min(starts)
            if m == k:                             # back to its own start first: the bite, refused
                continue
            pts = reference.mesh.vertices[loops[L][(j + step * np.arange(steps + 1)) % n]]
            free = _uncovered(pts[1:-1], V, tris, gap)
            if free >= 0.5 and (best is None or free > best[0]):
                best = (free, m, pts[_douglas_peucker(pts, gap / 2)][1:-1])
        if best is not None:
            succ[k] = best[1:]
    used, out = set(), []
    for k in succ:
        cycle, cur = [k], succ[k][0]
        while cur != k and cur in succ and cur not in cycle:
            cycle.append(cur)
            cur = succ[cur][0]
        if cur != k or used.intersection(cycle):
            continue
        used.update(cycle)
        out.append((cycle, [succ[c][1] for c in cycle]))
    return out
