"""The graft (ours, a classical repairer beside the Liepa fill): the reference's own surface
over a hole, cut out, stitched to the hole's rim, fitted and simplified.

Liepa's fill spans a hole with as little area as it can and then moves its vertices onto the
reference; where the hole wraps round a corner (a beam's end lost) that cuts the corner, and
the detector sees the chamfer.  The reference has the corner.  For every hole loop of the
target (`holes.target_loops`: closed loops and loops at a border, closed along the
reference's rim):

1. the reference triangles the mesh does not cover (a centre and three inner points each
   farther than a fraction of the gap from mesh surface facing the same way; the inner
   points twice that far from the triangle's own edges, so that a small triangle's
   neighbour across the rim does not cover it) near the loop,
   in connected pieces (reference vertices welded by position), and the pieces that reach
   the loop kept;
2. pieces of covered reference enclosed by them (a small part of the mesh lying over the
   hole's surface; at the reference's rim, a notch another part covers) added, so that what
   is cut out has one outline per hole loop;
3. each outline stitched to its loop by a zipper strip (the cheapest walk along both, by
   dynamic programming), wound as the loop's fill; an outline that does not lie along one of
   the loops means the piece is not that hole's surface, and the graft gives no candidate;
4. the strip's edges that run off the reference split onto it, as Liepa's fills are;
5. simplified: interior vertices collapsed into a neighbour wherever no face around them
   turns by more than `flat_deg` (flat regions and along creases), the loop never moved;
   then, over the face budget, decimated on the reference (`fit.decimate_on`), an outline
   left open along the reference's rim sliding along it.

Two candidates: the piece less its ring along the loop, then the piece as cut.  `rebuild`:
the target removed first and the loops it leaves grafted (a region that a fill rebuilt
badly, seen through as a chamfer).  The gate decides either way.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from configs import GateConfig
from polymesh import PolyMesh
from polymesh.collapse import collapse_flat
from polymesh.facing import inverted_faces
from polymesh.graph import (face_adjacency, open_half_edges, rim_cycles, triangle_outlines, triangle_pinches,
                            unique_pairs)
from polymesh.proximity import TriangleIndex, mesh_index, segment_distance, segments_along

from .fit import FIT_TOLERANCE, decimate_on, decimation_tolerance, fit_strip
from .gate import Patch, fill_room, patch_area
from .holes import circular_runs, fill_new_openings, loose_piece, target_loops
from .liepa import triangulate_loop

FLAT_DEG = 2.0     # a collapse may turn no face by more than this (degrees)
SMALL_HOLE = 8     # a second outline along a loop is closed only up to this many vertices
STRIP_REACH = 0.05  # a strip triangle's distance from the reference counts up to this (unit frame)


@dataclass
class GraftResult:
    """The grafts made (best first), or none and one line saying why."""
    patches: list[Patch] = field(default_factory=list)
    why: str = ""

    @classmethod
    def refused(cls, why: str) -> "GraftResult":
        return cls([], why)


def _inner_points(P: np.ndarray, clear: float) -> np.ndarray:
    """Per triangle (t, 3, 3), a point towards each corner (t, 3, 3): a fifth of the way from
    the corner to the centre, or farther, up to the centre, until it lies twice `clear` from
    both edges at that corner.  Mesh surface within `clear` of one then overlaps the
    triangle there; a face that only meets the triangle at that corner or along an edge (a
    small triangle's coplanar neighbour across the hole's rim) does not reach it."""
    c = P.mean(1, keepdims=True)
    e = np.roll(P, -1, 1) - P                              # edge i: corner i -> i + 1
    area2 = np.linalg.norm(np.cross(e[:, 0], e[:, 1]), axis=1)[:, None]
    h = area2 / np.maximum(np.linalg.norm(e, axis=2), 1e-30) / 3      # centre's distance to edge i
    near_corner = np.minimum(h, np.roll(h, 1, 1))          # to the two edges at corner i
    t = np.clip(2.0 * clear / np.maximum(near_corner, 1e-30), 0.2, 1.0)[..., None]
    return P + t * (c - P)


def _pieces(adj, sub: np.ndarray) -> np.ndarray:
    """Labels of the pieces of the triangles `sub` (ids into the face adjacency `adj`)."""
    return connected_components(adj[sub][:, sub], directed=False)[1]


def zipper(A: np.ndarray, PA: np.ndarray, B: np.ndarray, PB: np.ndarray, reference=None,
           distance=None, closed: bool = True, thin: float | None = None,
           facing_radius: float | None = None) -> np.ndarray:
    """The strip of triangles between loop A (ids, wound as its fill: (a_i, a_i+1) in a
    triangle) and outline B (ids, wound as the triangles inside it), both closed, from a_0
    and B's vertex nearest it (`closed=False`: two open chains, a_0 beside b_0 and the last
    beside the last): the cheapest walk (dynamic programming over how far along each), a
    triangle costing its area (in squared mean edges), and with a `reference` also the
    largest distance from it of its centre and edge midpoints (in steps of
    fit.FIT_TOLERANCE) and 100 if it is turned away from it (the gate's facing test) and no
    thinner than `thin` (twice its area over its longest edge)."""
    if closed:
        k = int(np.argmin(np.linalg.norm(PB - PA[0], axis=1)))
        B, PB = np.roll(B, -k), np.roll(PB, -k, axis=0)
        A, PA, B, PB = np.r_[A, A[:1]], np.r_[PA, PA[:1]], np.r_[B, B[:1]], np.r_[PB, PB[:1]]
    n, m = len(A) - 1, len(B) - 1                 # edges along each
    ii, jj = np.meshgrid(np.arange(n), np.arange(m + 1), indexing="ij")
    # step along A at (i, j): (a_i, a_i+1, b_j); along B: (a_i, b_j+1, b_j)
    ta = np.stack([PA[ii], PA[ii + 1], PB[jj]], 2).reshape(-1, 3, 3)
    ii2, jj2 = np.meshgrid(np.arange(n + 1), np.arange(m), indexing="ij")
    tb = np.stack([PA[ii2], PB[jj2 + 1], PB[jj2]], 2).reshape(-1, 3, 3)
    tri = np.concatenate([ta, tb])
    ea, eb = np.linalg.norm(np.diff(PA, axis=0), axis=1), np.linalg.norm(np.diff(PB, axis=0), axis=1)
    scale = np.mean(ea) ** 2 + 1e-30
    cost = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) / scale
    # only triangles spanning no more than the loops' own gap and edges (times 1.5) are
    # judged (a long loop has n x m of them); where those leave no walk, all are
    tb0 = len(ta)
    span = np.maximum(np.linalg.norm(tri[:, 0] - tri[:, 2], axis=1), np.linalg.norm(tri[:, 1] - tri[:, 2], axis=1))
    span[tb0:] = np.maximum(np.linalg.norm(tri[tb0:, 0] - tri[tb0:, 1], axis=1),
                            np.linalg.norm(tri[tb0:, 0] - tri[tb0:, 2], axis=1))
    longest = max(ea.max(initial=0.0), eb.max(initial=0.0))
    apart = max(np.linalg.norm(PA[:, None] - PB[None], axis=2).min(1).max(),
                np.linalg.norm(PB[:, None] - PA[None], axis=2).min(1).max())
    judged = np.zeros(len(tri), bool)
    measure = distance or (lambda q: reference.distance(q, STRIP_REACH))
    # each triangle is probed at its centre and its edges' midpoints; an edge is shared by up
    # to four triangles of the grid (a loop's or the outline's edge by every triangle on it),
    # so each midpoint is measured once: the edges (a_i, b_j), then A's, then B's
    mid = np.concatenate([((PA[:, None] + PB[None]) / 2).reshape(-1, 3), (PA[:-1] + PA[1:]) / 2,
                          (PB[:-1] + PB[1:]) / 2])
    at = np.full(len(mid), np.nan)
    diag = lambda i, j: i * (m + 1) + j  # noqa: E731
    a_edge, b_edge = (n + 1) * (m + 1), (n + 1) * (m + 1) + n
    ia, ja, ib, jb = ii.ravel(), jj.ravel(), ii2.ravel(), jj2.ravel()
    mids = np.concatenate([np.stack([a_edge + ia, diag(ia + 1, ja), diag(ia, ja)], 1),
                           np.stack([diag(ib, jb + 1), b_edge + jb, diag(ib, jb)], 1)])
    for todo in (span <= 1.5 * (apart + longest), np.ones(len(tri), bool)):
        new = todo & ~judged
        if reference is not None and new.any():
            t3 = tri[new]
            want = np.unique(mids[new])
            want = want[np.isnan(at[want])]
            at[want] = measure(mid[want])
            d = at[mids[new]].max(1)
            # the cost counts the distance up to STRIP_REACH: past it at a midpoint, the
            # centre cannot change it
            short = np.flatnonzero(d < STRIP_REACH)
            d[short] = np.maximum(measure(t3[short].mean(1)), d[short])
            flat = PolyMesh(tri[new].reshape(-1, 3), np.arange(3 * int(new.sum())).reshape(-1, 3))
            # a sliver thinner than `thin` (the jitter between a loop vertex and the
            # reference's corner under it, which _stitch snaps into one) faces by noise
            cost[new] += np.floor(np.minimum(d, STRIP_REACH) / FIT_TOLERANCE) + \
                100.0 * inverted_faces(flat, reference, facing_radius, thin)
        judged |= todo
        step = _walk(np.where(judged, cost, np.inf), n, m, tb0)
        if step is not None:
            break
    tris = []
    i, j = n, m
    while i > 0 or j > 0:
        if step[i, j] == 1:
            i -= 1
            tris.append((A[i], A[i + 1], B[j]))
        else:
            j -= 1
            tris.append((A[i], B[j + 1], B[j]))
    return np.array(tris[::-1], dtype=np.int64).reshape(-1, 3)


def _walk(cost: np.ndarray, n: int, m: int, tb0: int) -> np.ndarray | None:
    """zipper's programme: per cell (i, j) (i edges of A and j of B walked) the last step
    of the cheapest walk there (1: along A, 2: along B); None when (n, m) is out of reach."""
    ca = cost[:tb0].reshape(n, m + 1)
    cb = cost[tb0:].reshape(n + 1, m)
    best = np.full((n + 1, m + 1), np.inf)
    step = np.zeros((n + 1, m + 1), np.int8)
    best[0, 0] = 0.0
    for i in range(n + 1):
        for j in range(m + 1):
            if i > 0 and best[i - 1, j] + ca[i - 1, j] < best[i, j]:
                best[i, j], step[i, j] = best[i - 1, j] + ca[i - 1, j], 1
            if j > 0 and best[i, j - 1] + cb[i, j - 1] < best[i, j]:
                best[i, j], step[i, j] = best[i, j - 1] + cb[i, j - 1], 2
    return step if np.isfinite(best[n, m]) else None


def graft_candidates(mesh: PolyMesh, target: np.ndarray, reference, gate: GateConfig, rebuild: bool = False,
                     closed: set | None = None, flat_deg: float = FLAT_DEG) -> list[Patch]:
    """The grafts over the target's hole loops (`rebuild`: over the loops the target's
    removal leaves; the target is then not in the patch), best first: the cut-out piece less
    its ring along the loop (the strip then spans one reference triangle, not a sliver the
    jitter turns), then the piece as cut; [] when no loop gets one.  `closed`: loops another
    patch of the round already closes (hole mode)."""
    return grafts(mesh, target, reference, gate, rebuild, closed, flat_deg).patches


def graft(mesh: PolyMesh, target: np.ndarray, reference, gate: GateConfig, rebuild: bool = False,
          closed: set | None = None, flat_deg: float = FLAT_DEG) -> Patch | None:
    """The first of graft_candidates, or None."""
    out = grafts(mesh, target, reference, gate, rebuild, closed, flat_deg).patches
    return out[0] if out else None


def grafts(mesh: PolyMesh, target: np.ndarray, reference, gate: GateConfig, rebuild: bool = False,
           closed: set | None = None, flat_deg: float = FLAT_DEG) -> GraftResult:
    """graft_candidates' patches, or one line saying why there are none (the last variant's).

    The target's hole loops first (closed loops, and loops at a border closed along the
    reference's rim); where they give none and a hole runs into the reference's rim (a sheet or
    an open part that lost most of its faces), its chains: the runs of the open cycles along
    the target that are not the reference's rim, each outline of the piece then stitched to
    them where it is not the reference's rim itself."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    gap = gate.reference_gap
    if rebuild:
        keep = np.ones(mesh.n_faces, bool)
        keep[target] = False
        rest = PolyMesh(mesh.vertices, mesh.faces[keep])
        _, lps = fill_new_openings(mesh, rest, reference, gate.facing_radius)
        loops = [(lp, np.zeros((0, 3))) for lp in lps]
        cover = rest
    else:
        loops = [(h.loop, h.rim_points) for h in target_loops(mesh, target, reference, gate)
                 if not h.opening and not (closed and frozenset(h.loop) in closed)]
        if not loops:          # else a loose piece there is a fragment beside the hole, not a part's remains
            loops = [(lp, np.zeros((0, 3))) for lp in _loose_loops(mesh, target, reference, gap)
                     if not (closed and frozenset(lp) in closed)]
        cover = mesh
    if not len(cover.faces):
        return GraftResult.refused("no hole loop")

    # the reference, welded by position (once per reference)
    def welded():
        W, pos = np.unique(reference.mesh.vertices, axis=0, return_inverse=True)
        T = pos.reshape(-1)[reference.tris]
        e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), 1)
        key, count = np.unique(e[:, 0] * len(W) + e[:, 1], return_counts=True)
        return W, T, key[count == 1]              # and the keys of its open edges

    welded_ref = reference.mesh.cached("graft_welded", welded)
    why = "no hole loop"
    if loops:
        n_v = mesh.n_vertices
        extras = [e for _, e in loops]
        Vx = np.concatenate([mesh.vertices] + extras)       # the loops' rim points after the mesh's vertices
        offs = np.cumsum([0] + [len(e) for e in extras])
        chains = []
        for k, (lp, e) in enumerate(loops):
            lp = np.asarray(lp, dtype=np.int64)
            chains.append((np.where(lp >= n_v, lp + offs[k], lp), True))   # each loop's own rim points
        out = _graft(mesh, target, reference, cover, welded_ref, Vx, chains, [frozenset(lp) for lp, _ in loops],
                     rebuild, flat_deg, gate)
        if out.patches:
            return out
        why = out.why
    # every hole chain of the mesh; the target's own are those through one of its vertices
    every = list(zip(*_hole_chains(cover, reference, gap, closed)))
    touch = set(np.unique(mesh.faces[target][mesh.faces[target] >= 0]).tolist())
    own = [(ch, k) for ch, k in every if not touch.isdisjoint(k)]
    if not any(not c for (_, c), _ in own):
        return GraftResult.refused(why)
    # the open edges of the mesh off the target and off every chain: a seam with another part
    # the piece may leave open beside them, as the mesh has it
    he, fo = open_half_edges(cover)
    off = np.ones(cover.n_faces, bool)
    if not rebuild:
        off[target] = False
    on_chain = {frozenset(e) for (ids, c), _ in every for e in _chain_edges(ids, c).tolist()}
    keep = off[fo] & np.array([frozenset(e) not in on_chain for e in he.tolist()], bool)
    seams = (cover.vertices[he[keep, 0]], cover.vertices[he[keep, 1]])
    # the hole's other chains, off the target (what is left of a sheet in other regions): an
    # outline may run along them too
    more = [(ch, k) for ch, k in every if touch.isdisjoint(k)]
    out = _graft(mesh, target, reference, cover, welded_ref, mesh.vertices, [ch for ch, _ in own],
                 [k for _, k in own], rebuild, flat_deg, gate, seams, more)
    return out if out.patches else GraftResult.refused(f"{why}; at the border: {out.why}")


def _hole_chains(cover: PolyMesh, reference, gap: float, closed: set | None):
    """The hole chains of `cover` (vertex ids, fill orientation: the edge c[i] -> c[i+1] runs
    along an open mesh edge the other way): per open cycle, its runs of edges that are not
    along the reference's rim (the whole cycle, closed, where none is), less the cycles in
    `closed`.  Returns ([(ids, closed)], [the cycle's vertex set, per chain]).  Computed once
    per mesh (every region of a round asks the same mesh)."""
    chains, keys = cover.cached(("graft_hole_chains", id(reference), gap),
                                lambda: _all_hole_chains(cover, reference, gap))
    if not closed:
        return list(chains), list(keys)
    kept = [i for i, k in enumerate(keys) if k not in closed]
    return [chains[i] for i in kept], [keys[i] for i in kept]


def _all_hole_chains(cover: PolyMesh, reference, gap: float):
    """`_hole_chains` with nothing closed."""
    he, fo = open_half_edges(cover)
    if not len(he):
        return [], []
    hole = ~reference.rim_half_edges(cover, gap)
    chains, keys = [], []
    for v, e in rim_cycles(cover, he):
        if not hole[e].any():
            continue
        key = frozenset(v.tolist())
        lp = v[::-1]
        h = hole[e][::-1]                 # fill edge lp[i] -> lp[i+1] runs along mesh edge e[::-1][i]
        h = np.roll(h, -1)
        if h.all():
            chains.append((lp, True))
            keys.append(key)
            continue
        for run in circular_runs(h):
            chains.append((lp[np.r_[run, (run[-1] + 1) % len(lp)]], False))
            keys.append(key)
    return chains, keys


def _joined(chains: list, keys: list):
    """Chains that meet (what is left of a sheet: faces touching at a corner) joined into one,
    their keys united: an open chain ending where another starts, followed by it; a closed
    chain through a vertex of another chain spliced into it there (the outline of the piece
    runs round both through that vertex)."""
    chains, keys = list(chains), list(keys)

    def join(i, j):
        (a, ca), (b, cb) = chains[i], chains[j]
        if not ca and not cb and b[0] == a[-1]:
            new = np.r_[a, b[1:]]
            return (new[:-1], True) if new[-1] == new[0] else (new, False)
        if cb:
            at = np.flatnonzero(np.isin(a, b))
            if len(at):
                x = int(a[at[0]])
                k = int(np.flatnonzero(b == x)[0])
                loop = np.roll(b, -k)                       # x, ..., back to before x
                return np.r_[a[:at[0] + 1], loop[1:], a[at[0]:]], ca
        return None

    joined = True
    while joined:
        joined = False
        for i in range(len(chains)):
            for j in range(len(chains)):
                if i == j or (new := join(i, j)) is None:
                    continue
                chains[i], keys[i] = new, keys[i] | keys[j]
                del chains[j], keys[j]
                joined = True
                break
            if joined:
                break
    return chains, keys


def _chain_edges(ids: np.ndarray, closed: bool) -> np.ndarray:
    """A chain's edges (k, 2): consecutive entries, and the last back to the first if closed."""
    return np.stack([ids, np.roll(ids, -1, 0)], 1) if closed else np.stack([ids[:-1], ids[1:]], 1)


def _chain_segments(Vx: np.ndarray, chains: list) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) of every chain's segments, all chains together."""
    segs = [_segments(Vx[ids], c) for ids, c in chains]
    return np.concatenate([a for a, _ in segs]), np.concatenate([b for _, b in segs])


def _segments(P: np.ndarray, closed: bool):
    """A chain's segments (starts, ends), P its positions."""
    e = _chain_edges(P, closed)
    return e[:, 0], e[:, 1]


def _bare(cover: PolyMesh, reference, W: np.ndarray, T: np.ndarray, near: np.ndarray, gap: float) -> np.ndarray:
    """Which reference triangles `near` (ids into the welded reference W[T]) no surface of
    `cover` facing the same way covers (a thin part's other side is no cover): neither their
    centre within gap / 2 of it nor any of their inner points within gap / 4.  Each triangle is
    judged once per cover mesh, however many candidates ask."""
    # the entry holds the reference itself, so no later reference can take its id while it lives
    _, memo = cover.cached(("bare_reference", id(reference), gap), lambda: (reference, np.full(len(T), -1, np.int8)))
    todo = near[memo[near] < 0]
    if len(todo):
        index = mesh_index(cover, gap)            # asked within gap / 2 of low-poly faces
        rn = reference.normals[todo]
        bare = ~index.within(W[T[todo]].mean(1), gap / 2, facing=rn)
        inner = _inner_points(W[T[todo[bare]]], gap / 4).reshape(-1, 3)
        bare[bare] = ~index.within(inner, gap / 4, facing=np.repeat(rn[bare], 3, 0)).reshape(-1, 3).any(1)
        memo[todo] = bare
    return memo[near] == 1


def _graft(mesh, target, reference, cover, welded_ref, Vx, chains, keys, rebuild, flat_deg, gate: GateConfig,
           seams=None, more=()) -> GraftResult:
    """Cut the piece along the chains (ids into Vx, closed or not), then stitch it (both
    candidates); patches or why not.  `seams`: at a border, the segments (starts, ends) of the
    mesh's open edges a piece's outline may be left open along; `more`: (chain, key) of other
    chains it may be stitched to, those within reach of the chains."""
    W, T, rim_keys = welded_ref
    gap = gate.reference_gap
    cen = reference.mesh.cached("graft_centres", lambda: W[T].mean(1))
    A_all, B_all = _chain_segments(Vx, chains)
    edge = float(np.mean(np.linalg.norm(A_all - B_all, axis=1)))
    c = A_all.mean(0)
    reach = float(np.linalg.norm(A_all - c, axis=1).max()) * 4 + 5 * gap
    # the piece is cut from the reference triangles within `reach` of the chains; at a border,
    # where it runs on to that ball's edge (a sheet or an open part lost all but a face or
    # two), the ball is doubled, up to the whole unit sphere
    while True:
        near = np.flatnonzero(np.linalg.norm(cen - c, axis=1) < reach)
        if not len(near):
            return GraftResult.refused("no reference near the loops")
        bare = _bare(cover, reference, W, T, near, gap)
        if not bare.any():
            return GraftResult.refused("the mesh covers the reference near the loops")
        adj = face_adjacency(PolyMesh(W, T[near]))          # the near triangles across shared edges
        unc = np.flatnonzero(bare)
        ulab = _pieces(adj, unc)                             # pieces of the bare triangles
        d_loop = segment_distance(cen[near[unc]], A_all, B_all)
        seeds = np.unique(ulab[d_loop < max(2 * edge, 2 * gap)])
        if not len(seeds):
            return GraftResult.refused("no uncovered reference along the loops")
        chosen = np.zeros(len(near), bool)
        chosen[unc[np.isin(ulab, seeds)]] = True
        if seams is None or reach > 2.5 or np.linalg.norm(cen[near[chosen]] - c, axis=1).max() < 0.75 * reach:
            break
        reach *= 2
    for ch, k in more:
        if (np.linalg.norm(Vx[ch[0]] - c, axis=1) < reach).any():
            chains, keys = chains + [ch], keys + [k]
    if seams is not None:
        chains, keys = _joined(chains, keys)
        A_all, B_all = _chain_segments(Vx, chains)   # the piece is stitched to the other chains too
    # covered pieces enclosed by the chosen ones (every outline edge of theirs shared with them
    # or the reference's rim: a notch at the rim that another part of the mesh covers, as the
    # yard a sail hangs from covers every other triangle along the sail's top edge)
    cov = np.flatnonzero(~chosen)
    if len(cov):
        clab = _pieces(adj, cov)
        sel_edges = np.sort(np.concatenate([T[near[chosen]][:, [0, 1]], T[near[chosen]][:, [1, 2]],
                                            T[near[chosen]][:, [2, 0]]]), 1)
        sel_keys = np.unique(sel_edges[:, 0] * len(W) + sel_edges[:, 1])   # keys as rim_keys: a*len(W)+b, a < b
        order = np.argsort(clab, kind="stable")         # each piece's triangles in index order
        labels, starts, counts = np.unique(clab[order], return_index=True, return_counts=True)
        for p, a, k in zip(labels, starts, counts):
            members = cov[order[a:a + k]]
            if k > chosen.sum():
                continue
            F = T[near[members]]
            cyc = triangle_outlines(F)
            if not cyc:
                continue
            if (segment_distance(W[np.concatenate(cyc)], A_all, B_all) <= gap / 2).any():
                continue                    # along the hole's rim: the mesh's own faces there
            e0, e1 = np.concatenate(cyc), np.concatenate([np.roll(cy, -1) for cy in cyc])
            ring = np.minimum(e0, e1) * len(W) + np.maximum(e0, e1)
            shared = int(np.isin(ring, sel_keys).sum())
            on_rim = int(np.isin(ring, rim_keys).sum())
            if shared + on_rim == len(ring) and shared >= on_rim:   # not a part of its own
                chosen[members] = True
    # a vertex where two runs of the outline meet (two bare pieces touching at a corner):
    # the near triangles round it join them (up to 3 times)
    for _ in range(3):
        F = T[near[chosen]]
        pinch = triangle_pinches(F)
        if not len(pinch):
            break
        chosen |= np.isin(T[near], pinch).any(1)
    # the ring of the piece along the loops: triangles with a corner within half the gap of one
    corner = np.zeros(len(W), bool)
    used = np.unique(T[near[chosen]])
    corner[used] = segment_distance(W[used], A_all, B_all) <= gap / 2
    inside = chosen & ~corner[T[near]].any(1)
    # the strips' distance from the reference, over its triangles near the loops only
    near_index = TriangleIndex(reference.mesh.vertices, reference.tris[near])
    distance = lambda q: near_index.distance(q, STRIP_REACH)  # noqa: E731
    out, why = [], None
    for piece in ([inside, chosen] if inside.any() and inside.sum() < chosen.sum() else [chosen]):
        p = _stitch(mesh, target, reference, T[near[piece]], W, Vx, chains, keys, rebuild, flat_deg, gate,
                    distance, rim_keys, seams)
        if p.patches:
            out += p.patches
        else:
            why = p.why
    return GraftResult(out) if out else GraftResult.refused(why)


def _loose_loops(mesh: PolyMesh, target: np.ndarray, reference, gap: float) -> list[list]:
    """The outlines (fill orientation) of the loose pieces of the target, all of whose
    vertices lie on their outline: what is left of a part whose other faces are lost.  Liepa
    leaves them (its fill would be their reversed twin); the graft puts the rest of the part
    back where the reference has it.  Only outlines with no edge along the reference's rim."""
    he, fo = open_half_edges(mesh)
    inside = np.zeros(mesh.n_faces, bool)
    inside[target] = True
    on_target = set(he[inside[fo]].ravel().tolist())
    out = []
    for v, e in rim_cycles(mesh, he):
        if on_target.isdisjoint(v.tolist()) or not inside[fo[e]].all():   # the piece is the target's
            continue
        if len(np.unique(fo[e])) > 1 and not loose_piece(mesh, fo[e], v):
            continue
        if not reference.rim_half_edges(mesh, gap)[e].any():
            out.append(v[::-1].tolist())
    return out


def _proper(tris: np.ndarray) -> np.ndarray:
    """The triangles with three distinct corners (those that repeat one, after vertices were
    made one, go)."""
    return tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 2] != tris[:, 0])]


def _manifold(tris: np.ndarray, chains: list) -> bool:
    """No edge of the triangles used twice the same way or by three, and none of the chains'
    edges (ids, closed) used by two (one face of the mesh has each already)."""
    he = np.stack([tris, np.roll(tris, -1, 1)], 2).reshape(-1, 2)
    if len(unique_pairs(he)) < len(he):
        return False
    e, count = unique_pairs(np.sort(he, 1), return_counts=True)
    if count.max(initial=0) > 2:
        return False
    own = np.sort(np.concatenate([_chain_edges(ids, c) for ids, c in chains]), 1)
    m = int(max(e.max(initial=0), own.max(initial=0))) + 1
    return not np.isin(own[:, 0] * m + own[:, 1], (e[:, 0] * m + e[:, 1])[count > 1]).any()


def _stitch(mesh: PolyMesh, target: np.ndarray, reference, F: np.ndarray, W: np.ndarray, Vx: np.ndarray,
            chains: list, keys: list, rebuild: bool, flat_deg: float, gate: GateConfig, distance=None,
            rim_keys=None, seams=None) -> GraftResult:
    """The patch of the reference triangles F (ids into W, welded) stitched to the chains
    (ids into Vx, closed or not), simplified; or why not.  An outline made of the reference's
    own open edges (`rim_keys`, a*len(W)+b for a < b) is where the surface ends: it stays
    open.  At a border (`seams`, segments of the mesh's open edges off the chains): so does
    every run of such edges in an outline, and of edges along the seams, and the runs between
    them are stitched each to the part of a chain it lies along."""
    at_border = seams is not None
    gap = gate.reference_gap
    n_v = mesh.n_vertices
    cyc = triangle_outlines(F)
    if cyc is None:
        return GraftResult.refused("the uncovered reference's outline pinches")
    if not cyc:
        return GraftResult.refused("the uncovered reference is closed")
    runs, open_rim = [], []              # (vertex ids, closed); the vertices left open on the rim
    for cy in cyc:
        a, b = cy, np.roll(cy, -1)
        on = (np.isin(np.minimum(a, b) * len(W) + np.maximum(a, b), rim_keys) if rim_keys is not None
              else np.zeros(len(cy), bool))
        if at_border:
            on |= segments_along(W[a], W[b], seams[0], seams[1], gap / 2)
        if on.all():
            open_rim.append(cy)
        elif not at_border or not on.any():
            runs.append((cy, True))
        else:
            open_rim.append(cy[np.flatnonzero(on | np.roll(on, 1))])
            runs += [(cy[np.r_[r, (r[-1] + 1) % len(cy)]], False) for r in circular_runs(~on)]
    if not runs:
        return GraftResult.refused("the uncovered reference's outline is the reference's own rim")
    # each run along one chain: within 2 gaps and one reference edge of that chain's polyline
    # everywhere (the bare triangles stop short of the rim by up to one of theirs)
    long = float(np.linalg.norm(W[F] - W[np.roll(F, -1, 1)], axis=2).max())
    match = 2 * gap + long
    P = [Vx[ids] for ids, _ in chains]
    segs = [_segments(p, c) for p, (_, c) in zip(P, chains)]
    along = {}
    for cy, closed_run in runs:
        d = [np.max(segment_distance(W[cy], a, b)) for a, b in segs]
        k = int(np.argmin(d))
        if d[k] > match:
            return GraftResult.refused(f"an outline of the uncovered reference ({len(cy)} vertices) lies "
                                       f"{d[k]:.3f} off the nearest loop")
        along.setdefault(k, []).append((cy, closed_run))
    vids, F2 = np.unique(F, return_inverse=True)
    F2 = F2.reshape(-1, 3)
    base = len(Vx)
    newid = np.full(len(W), -1, np.int64)
    newid[vids] = base + np.arange(len(vids))
    strips, holes, stitched, grafted = [], [], [], []
    for k, rs in along.items():
        ids, chain_closed = chains[k]
        cys = [cy for cy, c in rs if c]
        if cys and (not chain_closed or len(cys) < len(rs)):
            return GraftResult.refused("an outline closes where the hole's edges do not")
        if cys:
            # where more than one outline runs along a loop, the longest is stitched to it and
            # the others must be small holes in the cut-out piece (a reference triangle the
            # loop's own faces cover): at most a quarter of its length and SMALL_HOLE vertices,
            # each closed by Liepa's programme
            length = [np.linalg.norm(W[cy] - W[np.roll(cy, -1)], axis=1).sum() for cy in cys]
            o = np.argsort(length)[::-1]
            for i in o[1:]:
                if length[i] > length[o[0]] / 4 or len(cys[i]) > SMALL_HOLE:
                    return GraftResult.refused("two outlines along one loop")
                holes.append(cys[i][::-1])
            cy = cys[o[0]]
            strips.append(zipper(ids, P[k], newid[cy], W[cy], reference, distance, thin=gap / 2,
                                 facing_radius=gate.facing_radius))
            stitched.append(cy)
            grafted.append(keys[k])
            continue
        # runs between stretches of the reference's rim: each along the part of the chain
        # between the chain's vertices nearest its ends, in the chain's direction, no two
        # on one edge of it
        taken = np.zeros(len(ids), bool)
        for cy, _ in rs:
            i0 = int(np.argmin(np.linalg.norm(P[k] - W[cy[0]], axis=1)))
            i1 = int(np.argmin(np.linalg.norm(P[k] - W[cy[-1]], axis=1)))
            if chain_closed and i0 != i1:
                idx = (i0 + np.arange((i1 - i0) % len(ids) + 1)) % len(ids)
            elif not chain_closed and i0 < i1:
                idx = np.arange(i0, i1 + 1)
            else:
                return GraftResult.refused("an outline runs against the hole's edges")
            if taken[idx[:-1]].any():
                return GraftResult.refused("two outlines along one stretch of the hole's edges")
            taken[idx[:-1]] = True
            strips.append(zipper(ids[idx], P[k][idx], newid[cy], W[cy], reference, distance, closed=False,
                                 thin=gap / 2, facing_radius=gate.facing_radius))
            stitched.append(cy)
        grafted.append(keys[k])
    strips += [newid[cy][triangulate_loop(W[cy], reference=reference, facing_radius=gate.facing_radius)]
               for cy in holes]
    allv = np.concatenate([Vx, W[vids]])
    fill = np.concatenate([F2 + base] + strips)
    # an outline vertex and a loop vertex nearest each other within half the gap are one
    # vertex (the reference's corner under the mesh's, offset by noise): the strip between
    # them would be slivers whose facing is noise; the triangles that then repeat a corner go
    ring = np.unique(np.concatenate([ids for ids, _ in chains]))
    rim = np.unique(np.concatenate([newid[cy] for cy in stitched]))
    d, j = cKDTree(allv[ring]).query(allv[rim], distance_upper_bound=gap / 2)
    hit = np.flatnonzero(np.isfinite(d))
    back = cKDTree(allv[rim]).query(allv[ring[j[hit]]])[1]
    mutual = hit[back == hit]
    same = np.arange(len(allv))
    same[rim[mutual]] = ring[j[mutual]]
    snapped = _proper(same[fill])
    if _manifold(snapped, chains):                          # else the strips as they were
        fill = snapped
    allv, fill = fit_strip(allv, fill, reference)
    fixed = np.zeros(len(allv), bool)
    fixed[:base] = True
    if open_rim:                                  # the outline left open stays as the reference has it
        fixed[newid[np.concatenate(open_rim)]] = True
    fill = collapse_flat(allv, fill, fixed, flat_deg)
    # against a dense reference the piece has its density: decimated into the face budget,
    # each collapse kept as near the reference as the mesh's own faces there are
    room = fill_room(mesh, target, patch_area(allv, fill), not rebuild, gate)
    # (a sheet's piece left open along the reference's rim is decimated however dense: no
    # loop runs round its hole for a fill to close)
    if gate.graft_density > 0 and len(fill) > gate.graft_density * max(room, 1) and not open_rim:
        return GraftResult.refused(f"the graft has {len(fill)} triangles where it is not flat, over "
                                   f"{gate.graft_density:g} times the {room} the face budget leaves")
    decimated = len(fill) > room
    if decimated:
        slide, rim = None, None
        if open_rim:
            # the outline left open may go along the reference's rim too: a sheet's rim kept
            # vertex for vertex holds the patch at the reference's density however flat it is
            slide = np.zeros(len(allv), bool)
            slide[newid[np.concatenate(open_rim)]] = True
            fixed[base:] = False
            k = rim_keys[np.isin(rim_keys // len(W), vids)]         # the rim's edges at the piece
            rim = (W[k // len(W)], W[k % len(W)])
        # a sheet rebuilt with no loop round it has nothing to size it by but its area in the
        # target's faces (one or two left of the sheet: a guess): it is decimated as far as
        # the reference allows
        fill = decimate_on(reference, allv, fill, fixed, room if slide is None else 1,
                           decimation_tolerance(reference, mesh, target, gap), slide, rim)
    # a grafted vertex where a loop vertex is (the reference's corner under the mesh's) is that
    # vertex, and the strip triangles that then repeat a corner go
    d, j = cKDTree(Vx[ring]).query(allv[base:], distance_upper_bound=gate.tau_weld)
    same = np.arange(len(allv))
    hit = np.isfinite(d)
    same[base + np.flatnonzero(hit)] = ring[j[hit]]
    fill = _proper(same[fill])
    # renumber: the mesh's vertices, then the used rim points and grafted vertices
    used = np.unique(fill[fill >= n_v])
    remap = np.full(len(allv), -1, np.int64)
    remap[:n_v] = np.arange(n_v)
    remap[used] = n_v + np.arange(len(used))
    fill = remap[fill]
    new_v = allv[used]
    k = max(mesh.faces.shape[1], 3)
    rows = np.pad(fill, ((0, 0), (0, k - 3)), constant_values=-1)
    if not rebuild:
        rows = np.concatenate([np.pad(mesh.faces[target], ((0, 0), (0, k - mesh.faces.shape[1])),
                                      constant_values=-1), rows])
    return GraftResult([Patch(new_v, rows, "regraft" if rebuild else "graft",
                 {"grafted_loops": len(grafted), "loops": grafted if not rebuild else [],
                  "at_border": at_border, "reference_triangles": int(len(F)), "fill_faces": int(len(fill)),
                  "new_vertices": int(len(new_v)), "decimated": bool(decimated)})])
