"""The classical hole fill (Liepa 2003, "Filling holes in meshes"): each boundary loop is
triangulated by dynamic programming over its vertices, minimizing first the largest dihedral
angle (between the new triangles and with the mesh faces along the loop), then the area.
No vertex is added, so the fill is welded exactly to the loop.

Two uses:
- `fill_holes` / `fill_candidates`: the repair pipeline's last resort.  The patch is the target
  unchanged plus the triangles that close every open loop running along it (a hole at the
  region); with a reference the fill is refined and moved onto it, in two ways, and the gate
  picks the first of the candidates that passes.
- `fill_region`: the local-editing baseline.  The target is removed and the exposed loops
  filled (the "Liepa hole filling of the removed region" of the paper's comparison).
"""
from __future__ import annotations

import itertools

import numpy as np
from scipy.sparse import csgraph

from configs import GateConfig
from polymesh import PolyMesh
from polymesh.graph import edge_groups, face_adjacency, open_half_edges, rim_cycles
from polymesh.facing import inverted_faces
from polymesh.proximity import distance_to_triangles
from polymesh.sampling import sample_surface
from polymesh.triangulate import triangulate

from .gate import Patch

MAX_LOOP = 200   # loops longer than this are not filled (O(n^3))
# interior fill edges longer than one of these times the rim's mean edge are split (up to 3
# times); each loop gets the coarsest of them whose fill lies on the reference
REFINE_EDGES = (1.5, 0.75, 0.5)
# ... and then every interior edge whose midpoint lies farther than this from the reference
# is split, its midpoint moved onto it (up to 3 times): a fill the detector cannot tell from
# the reference (a chord across a curved shell reads as a hole at grazing views)
FIT_TOLERANCE = 0.0025
_CHORD_T = np.array([0.25, 0.5, 0.75])    # where a fill chord is checked against the reference
# loops up to this long have every candidate triangle judged by itself (O(n^3) triangles): by
# the gate's facing test (a fill with a triangle turned away from the reference loses to one
# without) and by its centre's distance from the reference (with the chords')
TURN_LOOP = 80


def fill_loops(mesh: PolyMesh, halfedges: np.ndarray, faces_of: np.ndarray, reference=None,
               touching: set | None = None) -> tuple[list, list]:
    """Chain the open half-edges (u -> v) of the faces along holes into simple loops
    (`graph.rim_cycles`: split where rims touch at a vertex) and fill each.  Returns
    (triangles (t, 3) per loop, loop vertex ids per loop); the fill runs each rim edge
    opposite to its mesh face (v -> u).  Loops longer than MAX_LOOP are skipped, and so is
    the outline of a loose face (all its edges open): a fill would be its reversed twin; with
    `touching` (vertex ids), so is every loop with none of them."""
    tris, loops = [], []
    for verts, edges in _cycles(mesh, halfedges, faces_of, touching):
        if len(verts) > MAX_LOOP or _loose_piece(mesh, np.asarray(faces_of)[edges], verts):
            continue
        t, loop = _fill_cycle(mesh, verts, edges, faces_of, reference)
        tris.append(t)
        loops.append(loop)
    return tris, loops


def _cycles(mesh: PolyMesh, halfedges: np.ndarray, faces_of: np.ndarray, touching: set | None) -> list:
    """`graph.rim_cycles` less loose faces' outlines and, with `touching`, the loops with none
    of those vertices."""
    faces_of = np.asarray(faces_of)
    return [(v, e) for v, e in rim_cycles(mesh, halfedges) if len(np.unique(faces_of[e])) > 1
            and (touching is None or not touching.isdisjoint(v.tolist()))]


def _loose_piece(mesh: PolyMesh, faces: np.ndarray, loop: np.ndarray) -> bool:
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


def _fill_cycle(mesh: PolyMesh, verts: np.ndarray, edges: np.ndarray, faces_of: np.ndarray, reference) -> tuple:
    """Liepa's triangles (mesh vertex ids) and the loop (fill orientation) of one rim cycle."""
    loop = verts[::-1]
    # the fill edge loop[i] -> loop[i + 1] runs along the mesh edge edges[::-1][i + 1]:
    # triangulate_loop wants the normal of the face across it
    adj = np.roll(mesh.face_normals()[np.asarray(faces_of)[edges[::-1]]], -1, axis=0)
    t = triangulate_loop(mesh.vertices[loop], adj, mesh_chords(mesh, loop), reference)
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


def fill_new_openings(before: PolyMesh, after: PolyMesh, reference=None) -> tuple[list, list]:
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
    return fill_loops(after, he[new], fo[new], reference)


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1)


def triangulate_loop(P: np.ndarray, adj: np.ndarray | None = None,
                     taken: np.ndarray | None = None, reference=None) -> np.ndarray:
    """Liepa's DP on a polygon P (n, 3) in fill orientation; adj[i] is the normal of the mesh
    face across edge (i, i+1); taken (k, 2), pairs of polygon positions already joined by a
    mesh edge, which no chord of the fill may use (it would make that edge non-manifold),
    unless no fill avoids them all.  With a `reference` (ours), the fill's largest chord
    distance from it, in steps of FIT_TOLERANCE, is minimized first: a chord through the air
    across a band-shaped hole or a fold loses to chords along the surface.
    Returns (n - 2, 3) indices into P."""
    n = len(P)
    D = np.zeros((n, n))
    if reference is not None and n > 3:
        i, k = np.triu_indices(n, 2)
        pts = (P[i][:, None] * (1 - _CHORD_T)[None, :, None] + P[k][:, None] * _CHORD_T[None, :, None])
        d = reference.distance(pts.reshape(-1, 3), 0.05).reshape(len(i), len(_CHORD_T)).max(1)
        D[i, k] = np.floor(np.minimum(d, 0.05) / FIT_TOLERANCE)       # (inf beyond 0.05)
        D[0, n - 1] = 0.0                       # the closing edge is a rim edge
    turn = tdev = None
    if reference is not None and 3 < n <= TURN_LOOP:
        # every triangle (i, m, k), i < m < k: turned away from the reference (the gate's
        # facing test)? how far is its centre from it (in steps)?
        ii, mm, kk = np.array(list(itertools.combinations(range(n), 3))).T
        bad = inverted_faces(PolyMesh(P, np.stack([ii, mm, kk], 1)), reference, GateConfig.facing_radius)
        d = reference.distance((P[ii] + P[mm] + P[kk]) / 3, 0.05)
        turn = np.zeros((n, n, n), bool)
        turn[ii, mm, kk] = bad
        tdev = np.zeros((n, n, n))
        tdev[ii, mm, kk] = np.floor(np.minimum(d, 0.05) / FIT_TOLERANCE)
    banned = np.zeros((n, n), bool)
    if taken is not None and len(taken):
        t = np.sort(np.asarray(taken, dtype=np.int64).reshape(-1, 2), axis=1)
        t = t[(t[:, 1] - t[:, 0] >= 2) & ~((t[:, 0] == 0) & (t[:, 1] == n - 1))]
        banned[t[:, 0], t[:, 1]] = True
    if n == 3:
        return np.array([[0, 1, 2]])
    if adj is None:
        adj = np.zeros((n, 3))
    INF = np.inf
    ang = np.full((n, n), INF)
    area = np.full((n, n), INF)
    top = np.full((n, n, 3), 0.0)        # normal of the triangle on edge (i, k) inside [i..k]
    lam = np.full((n, n), -1, np.int64)
    dev = np.zeros((n, n))               # the largest chord distance (in steps) inside [i..k]
    nturn = np.zeros((n, n), np.int64)   # triangles turned away from the reference inside [i..k]
    for i in range(n - 1):
        ang[i, i + 1] = 0.0
        area[i, i + 1] = 0.0
        top[i, i + 1] = adj[i]
    for L in range(2, n):
        for i in range(0, n - L):
            k = i + L
            ms = np.arange(i + 1, k)
            cr = np.cross(P[ms] - P[i], P[k] - P[i])
            a_t = 0.5 * np.linalg.norm(cr, axis=1)
            n_t = _unit(cr)
            a1 = np.arccos(np.clip((n_t * top[i, ms]).sum(1), -1, 1))
            a2 = np.arccos(np.clip((n_t * top[ms, k]).sum(1), -1, 1))
            # a zero normal (an edge with no face across, or a degenerate triangle) adds no angle
            a1 = np.where(np.abs(top[i, ms]).sum(1) > 0, a1, 0.0)
            a2 = np.where(np.abs(top[ms, k]).sum(1) > 0, a2, 0.0)
            c_ang = np.maximum.reduce([ang[i, ms], ang[ms, k], a1, a2])
            if i == 0 and k == n - 1:           # the closing edge (n-1, 0) is a rim edge too
                a3 = np.arccos(np.clip((n_t * adj[n - 1]).sum(1), -1, 1))
                c_ang = np.maximum(c_ang, np.where(np.abs(adj[n - 1]).sum() > 0, a3, 0.0))
            c_area = area[i, ms] + area[ms, k] + a_t
            c_dev = np.maximum.reduce([dev[i, ms], dev[ms, k], D[i, ms], D[ms, k]])
            c_turn = nturn[i, ms] + nturn[ms, k]
            if turn is not None:
                # a triangle turned away counts as far off the reference as any (20 steps)
                c_dev = np.maximum(c_dev, np.where(turn[i, ms, k], 20.0, tdev[i, ms, k]))
                c_turn = c_turn + turn[i, ms, k]
            best = np.lexsort((c_area, np.round(c_ang, 4), c_turn, c_dev))[0]
            ang[i, k], area[i, k], dev[i, k], nturn[i, k] = c_ang[best], c_area[best], c_dev[best], c_turn[best]
            lam[i, k] = ms[best]
            top[i, k] = n_t[best]
            if banned[i, k]:                    # (the distance first: it is the first key)
                ang[i, k] = area[i, k] = dev[i, k] = INF
    if banned.any() and not np.isfinite(ang[0, n - 1]):
        return triangulate_loop(P, adj, reference=reference)
    out = []
    stack = [(0, n - 1)]
    while stack:
        i, k = stack.pop()
        if k - i < 2:
            continue
        m = lam[i, k]
        out.append((i, m, k))
        stack.append((i, m))
        stack.append((m, k))
    return np.array(out, np.int64)


def refine(vertices: np.ndarray, tris: np.ndarray, max_edge: float, levels: int = 3, split_if=None):
    """Red-green refinement of a fill: every interior edge longer than `max_edge` (or, with
    `split_if(vertices, edges) -> mask`, every interior edge it picks) is split at its midpoint (a triangle with 3 split edges becomes 4, with 2 becomes 3, with 1 becomes 2),
    up to `levels` times.  Rim edges (used by one fill triangle: the loop) are never split, so
    the fill stays welded to the loop with no T-junction; interior chords across the hole get
    vertices that can then be moved onto the surface.  Winding is kept.
    Returns (new vertex coordinates (N, 3), triangles indexing vertices then the new ones)."""
    base = len(vertices)
    allv = np.asarray(vertices, dtype=np.float64)
    cur = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    for _ in range(levels):
        e = np.stack([cur, np.roll(cur, -1, axis=1)], 2).reshape(-1, 2)        # (3T, 2): ab, bc, ca
        key = np.sort(e, 1)
        uniq, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        if split_if is None:
            split = (cnt >= 2) & (np.linalg.norm(allv[uniq[:, 0]] - allv[uniq[:, 1]], axis=1) > max_edge)
        else:
            split = (cnt >= 2) & split_if(allv, uniq)
        if not split.any():
            break
        mid = np.full(len(uniq), -1, np.int64)
        mid[split] = len(allv) + np.arange(int(split.sum()))
        allv = np.concatenate([allv, allv[uniq[split]].mean(1)])
        s = split[inv].reshape(-1, 3)                 # per triangle: ab, bc, ca split?
        m = mid[inv].reshape(-1, 3)
        # rotate each triangle so its split edges come first (1: ab; 2: ab and bc)
        code = s.sum(1)
        r = np.zeros(len(cur), np.int64)
        one = code == 1
        r[one] = np.argmax(s[one], 1)
        two = code == 2
        r[two] = (np.argmin(s[two], 1) + 1) % 3        # the unsplit edge becomes ca
        idx = (r[:, None] + np.arange(3)) % 3
        t = np.take_along_axis(cur, idx, 1)
        mm = np.take_along_axis(m, idx, 1)
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        m0, m1, m2 = mm[:, 0], mm[:, 1], mm[:, 2]
        out = [cur[code == 0]]
        out += [np.stack([a, m0, c], 1)[one], np.stack([m0, b, c], 1)[one]]
        out += [np.stack([a, m0, c], 1)[two], np.stack([m0, b, m1], 1)[two], np.stack([m0, m1, c], 1)[two]]
        three = code == 3
        out += [np.stack([a, m0, m2], 1)[three], np.stack([m0, b, m1], 1)[three],
                np.stack([m2, m1, c], 1)[three], np.stack([m0, m1, m2], 1)[three]]
        cur = np.concatenate(out)
    return allv[base:], cur


def project_onto(reference, points: np.ndarray, normal: np.ndarray, max_dist: float) -> np.ndarray:
    """Move each point to its closest point on the reference triangles that face the fill's
    side (normal . n > 0; `normal` one for all (3,) or one per point (n, 3)), within
    max_dist; points with none that near stay.  Facing triangles only: a thin shell's far
    side is never chosen over its near one."""
    d, near, _ = reference.index.closest(points, max_dist, facing=normal)
    ok = d <= max_dist
    out = points.copy()
    out[ok] = near[ok]
    return out


def project_along(reference, points: np.ndarray, normal: np.ndarray, max_dist: float) -> np.ndarray:
    """Move each point to the nearer reference hit along +-normal (Embree; `normal` (3,) or
    (n, 3)), within max_dist; points with no hit that near stay."""
    n = len(points)
    normal = np.broadcast_to(normal, (n, 3))
    both = np.concatenate([points, points])
    hit, loc, _ = reference.first_hits(both, np.concatenate([normal, -normal]))
    d = np.where(hit, np.linalg.norm(loc - both, axis=1), np.inf).reshape(2, n)
    side = np.argmin(d, axis=0)
    ok = d[side, np.arange(n)] <= max_dist
    out = points.copy()
    out[ok] = loc.reshape(2, n, 3)[side[ok], np.flatnonzero(ok)]
    return out


PROJECTIONS = ("closest", "normal", "none")


def fill_candidates(mesh: PolyMesh, target: np.ndarray, reference, gap: float = GateConfig.reference_gap,
                    max_off: float = GateConfig.max_off_reference,
                    facing_radius: float = GateConfig.facing_radius, closed: set | None = None) -> list[Patch]:
    """The hole fills the gate chooses among, in this order: refined and moved to the closest
    facing reference point; refined and moved along the fill's normal (better where sheets
    lie close together); the plain fill, no new vertex.  A variant that leaves every loop open
    (all off the reference) is not a candidate.  The loops are found and triangulated once.
    `closed`: loops (frozensets of vertex ids, `Patch.info["loops"]`) that another patch of
    the round already closes, left out here (a hole whose rim runs along two regions)."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    loops = _target_loops(mesh, target, reference, gap)
    if closed:
        loops = [it for it in loops if frozenset(it[1]) not in closed]
    out = []
    ringed = _with_islands(mesh, loops, reference, gap) if reference is not None else loops
    for found in ([ringed, loops] if ringed is not loops else [loops]):
        for how in PROJECTIONS:
            p = _fill(mesh, target, found, reference, how, gap, max_off, facing_radius)
            if p is not None:
                out.append(p)
    return out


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


def _with_islands(mesh: PolyMesh, loops: list, reference, gap: float) -> list:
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
    along = reference.rim_half_edges(mesh, gap)
    loose = _loose_pieces(mesh, he, fo, along)
    if not loose:
        return loops
    V = mesh.vertices
    across = _across(mesh, he, fo)
    out, used, changed = [], set(), False
    for t, lp, extra in loops:
        if t is None:
            out.append((t, lp, extra))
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
            out.append((t, lp, extra))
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
        tri = np.asarray(poly)[triangulate_loop(Vx[poly], adj, taken, reference)]
        if n > 3 and (tri[:, 0] == tri[:, 1]).any() | (tri[:, 1] == tri[:, 2]).any() | (tri[:, 0] == tri[:, 2]).any():
            out.append((t, lp, extra))                   # no fill avoids a cut end's twin
            continue
        out.append((tri, poly, extra))
    return out if changed else loops


def _fit(V: np.ndarray, tris: np.ndarray, loop: np.ndarray, reference, projection: str, factor: float,
         turned=None, tol: float | None = None):
    """One loop's fill refined to the rim's edge length and moved onto the reference (one
    umbrella-smoothing pass in between).  `turned(new vertices, triangles)`, when given, says
    which triangles face away from the reference (moving vertices onto a curved reference
    can fold a small one over): their new vertices get up to 3 more smoothing passes.
    Returns (new vertices, triangles, whether a triangle still faces away: None when not
    judged, no `turned` given or no vertex added)."""
    rim = np.stack([loop, np.roll(loop, -1)], 1)
    edge = np.linalg.norm(V[rim[:, 0]] - V[rim[:, 1]], axis=1).mean()
    a, b, c = V[tris[:, 0]], V[tris[:, 1]], V[tris[:, 2]]
    nrm = np.cross(b - a, c - a).sum(0)             # the fill's area-weighted normal
    new_v, fill = refine(V, tris, max_edge=factor * edge)
    if not len(new_v) or np.linalg.norm(nrm) == 0:
        return new_v, fill, None
    nrm = nrm / np.linalg.norm(nrm)
    reach = 3 * edge
    project = project_onto if projection == "closest" else project_along

    def normals_of(allv, fill, first):
        """The fill's area-weighted normal at each of its vertices from `first` on (the
        whole fill's where a vertex has none): a fill wrapped round a neck faces a different
        way at each vertex, and each looks for the reference facing its own way."""
        a, b, c = allv[fill[:, 0]], allv[fill[:, 1]], allv[fill[:, 2]]
        fn = np.cross(b - a, c - a)
        acc = np.zeros((len(allv) - first, 3))
        for j in range(3):
            sel = fill[:, j] >= first
            np.add.at(acc, fill[sel, j] - first, fn[sel])
        ln = np.linalg.norm(acc, axis=1, keepdims=True)
        return np.where(ln > 0, acc / np.where(ln > 0, ln, 1), nrm)

    vn = normals_of(np.concatenate([V, new_v]), fill, len(V))

    def umbrella(fill, n_new):
        """The fill's directed edges out of new vertices, and each new vertex's degree."""
        e = np.stack([fill, np.roll(fill, -1, axis=1)], 2).reshape(-1, 2)
        e = e[e[:, 0] >= len(V)]
        return e, np.bincount(e[:, 0] - len(V), minlength=n_new)[:, None]

    e, deg = umbrella(fill, len(new_v))

    def smooth(P, which):
        """Each new vertex of `which` to the mean of its neighbours, then onto the reference."""
        allv = np.concatenate([V, P])
        acc = np.zeros_like(P)
        np.add.at(acc, e[:, 0] - len(V), allv[e[:, 1]])
        Q = P.copy()
        Q[which] = np.where(deg > 0, acc / np.maximum(deg, 1), P)[which]
        return project(reference, Q, vn, reach)

    new_v = project(reference, new_v, vn, reach)
    new_v = smooth(new_v, np.arange(len(new_v)))
    if tol is not None:
        # where an interior edge still runs off the curved reference (its midpoint farther
        # than tol), split it and move the midpoint onto the reference; up to 3 times
        def off(P, e):
            return ~reference.within(P[e].mean(1), tol)

        for _ in range(3):
            extra, fill2 = refine(np.concatenate([V, new_v]), fill, 0.0, levels=1, split_if=off)
            if not len(extra):
                break
            vx = normals_of(np.concatenate([V, new_v, extra]), fill2, len(V) + len(new_v))
            new_v = np.concatenate([new_v, project(reference, extra, vx, reach)])
            vn = np.concatenate([vn, vx])
            fill = fill2
        e, deg = umbrella(fill, len(new_v))
    if turned is None:
        return new_v, fill, None
    for _ in range(3):
        bad = turned(new_v, fill)
        vb = np.unique(fill[bad])
        vb = vb[vb >= len(V)] - len(V)
        if not len(vb):
            return new_v, fill, bool(bad.any())
        new_v = smooth(new_v, vb)
    return new_v, fill, bool(turned(new_v, fill).any())


def _simplify(P: np.ndarray, tol: float) -> np.ndarray:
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
    return pts[_simplify(pts, tol)][1:-1]


def _own_part(mesh: PolyMesh, tris: np.ndarray, *verts: int) -> np.ndarray:
    """The triangles (of `triangulate(mesh)`) of the edge-connected parts holding `verts`."""
    labels = _part_labels(mesh)
    _, face_of = triangulate(mesh)
    mine = np.unique(labels[np.flatnonzero((mesh.faces[:, :, None] == np.array(verts)).any(axis=(1, 2)))])
    return tris[np.isin(labels[face_of], mine)]


def _uncovered(points: np.ndarray, V: np.ndarray, tris: np.ndarray, gap: float) -> float:
    """The share of `points` (reference rim points) farther than gap / 2 from the mesh."""
    return float((distance_to_triangles(points, V, tris, max_dist=gap) > gap / 2).mean()) if len(points) else 1.0


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """Maximal circular runs of True in `mask` (not all True), as index arrays in order."""
    n = len(mask)
    start = int(np.flatnonzero(~mask)[0]) + 1         # begin just after a False
    order = (start + np.arange(n)) % n
    m = mask[order]
    cuts = np.flatnonzero(np.diff(np.r_[0, m.astype(np.int8), 0]))
    return [order[a:b] for a, b in zip(cuts[::2], cuts[1::2])]


def _target_loops(mesh: PolyMesh, target: np.ndarray, reference=None,
                  gap: float = GateConfig.reference_gap) -> list:
    """(Liepa triangles, loop vertex ids) of every open loop with an edge on a target face.

    With a `reference`, a loop's edges along the reference's own open edges are where the
    surface ends: a loop made only of them is an opening the reference has too, returned as
    (None, loop, None) and never filled; a loop that mixes them with others is a hole at a
    border (a leaf with a bite out of its outline), and each run of the others is filled as a
    polygon closed along the reference's rim between its ends (`_rim_path`; a straight chord
    where that rim is straight), which stays open.  Returns (triangles, loop, rim points added)
    per loop, the rim points numbered after the mesh's vertices."""
    he, fo = open_half_edges(mesh)
    if len(he) == 0:
        return []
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
        for t, lp in zip(*fill_loops(mesh, he[hole], fo[hole], reference, on_target)):
            if on_target.intersection(lp):
                out.append((t, lp, np.zeros((0, 3))))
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
                out.append((_fill_cycle(mesh, verts, edges, fo, reference)[0], lp, np.zeros((0, 3))))
            continue
        lp = np.asarray(lp)
        # fill edge a -> b runs along the mesh half-edge b -> a
        rim = np.array([on_rim[(int(b), int(a))] for a, b in zip(lp, np.roll(lp, -1))])
        if rim.all():                    # an opening the reference has too: never closed
            out.append((None, lp.tolist(), None))
            continue
        if not rim.any():
            if whole and not _loose_piece(mesh, fo[edges], verts):
                out.append((_fill_cycle(mesh, verts, edges, fo, reference)[0], lp.tolist(), np.zeros((0, 3))))
            continue
        across = _across(mesh, he, fo) if across is None else across
        for run in _runs(~rim):                    # edges run[0] .. run[-1]: vertices lp[run[0] .. run[-1] + 1]
            chain = lp[np.r_[run, (run[-1] + 1) % len(lp)]]
            if not on_target.intersection(chain.tolist()) or not free(chain):
                continue
            # closed along the reference's rim from the chain's end back to its start, to
            # within half the gap the gate allows a new open edge to be off that rim
            path = _rim_path(mesh, reference, int(chain[0]), int(chain[-1]), gap, tol=gap / 2)
            if path is None:
                unclosed.append(chain)
            elif (fill := _chain_fill(mesh, reference, [chain], [path], across)) is not None:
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
        if (fill := _chain_fill(mesh, reference, [pool[c] for c in cycle], paths, across)) is not None:
            out.append(fill)
            bridged.update(cycle)
    for c, chain in enumerate(unclosed):       # else along the rim its own part leaves, else the chord
        if c in bridged:
            continue
        path = _rim_path(mesh, reference, int(chain[0]), int(chain[-1]), gap, tol=gap / 2, own_part=True)
        if (fill := _chain_fill(mesh, reference, [chain], [np.zeros((0, 3)) if path is None else path],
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
        chains += [lp[np.r_[run, (run[-1] + 1) % len(lp)]] for run in _runs(~rim)]
    return chains


def _chain_fill(mesh: PolyMesh, reference, chains: list, paths: list, across: dict) -> tuple:
    """(triangles, polygon, rim points) of the polygon chain 0, path 0, chain 1, path 1, ...:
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
    tris = poly[triangulate_loop(P, adj, mesh_chords(mesh, poly), reference)]
    return tris, poly.tolist(), extra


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
                best = (free, m, pts[_simplify(pts, gap / 2)][1:-1])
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


def fill_holes(mesh: PolyMesh, target: np.ndarray, reference=None, projection: str = "closest",
               gap: float = GateConfig.reference_gap, max_off: float = GateConfig.max_off_reference) -> Patch | None:
    """The target unchanged plus fills of the open loops (holes) that run along it: every loop
    of open edges with at least one edge on a target face.  With a `reference` (a
    ReferenceNormals), each loop's fill is refined to the rim's edge length and its new
    vertices moved onto the reference (`projection` closest / normal; none keeps the plain
    fill), and a loop whose fill lies off the reference (more than `max_off` of it farther
    than `gap`) is left open: that is an opening the reference has too (a barrel's mouth), not
    a hole.  None when no loop is left to fill."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    return _fill(mesh, target, _target_loops(mesh, target, reference, gap), reference, projection, gap, max_off)


def _fill(mesh: PolyMesh, target: np.ndarray, keep: list, reference, projection: str, gap: float,
          max_off: float, facing_radius: float = GateConfig.facing_radius, with_target: bool = True,
          name: str = "liepa") -> Patch | None:
    """fill_holes on loops already found (`_target_loops`); the patch is the target's faces
    and the fills, or (with_target False) the fills alone."""
    fills, news, n_new, skipped = [], [], 0, 0
    n_v = mesh.n_vertices

    def off(Vx, new_v, f) -> bool:
        pts, _ = sample_surface(PolyMesh(np.concatenate([Vx, new_v]), f), 200, np.random.default_rng(0))
        return bool(len(pts)) and (~reference.within(pts, gap)).mean() > max_off

    def turned(Vx, new_v, f) -> np.ndarray:
        """The faces of a fill turned away from the reference (the gate's facing test)."""
        return inverted_faces(PolyMesh(np.concatenate([Vx, new_v]), f), reference, facing_radius)

    done = []
    for t, lp, extra in keep:
        if t is None:                            # an opening (_target_loops)
            skipped += 1
            continue
        Vx = np.concatenate([mesh.vertices, extra])  # the mesh's vertices, then the loop's rim points
        if reference is None or projection == "none":
            new_v, f = np.zeros((0, 3)), t
            if reference is not None and off(Vx, new_v, f):
                skipped += 1
                continue
        else:
            for factor in REFINE_EDGES:          # the coarsest fill that follows the reference
                new_v, f, away = _fit(Vx, t, np.asarray(lp), reference, projection, factor,
                                      lambda nv, ff: turned(Vx, nv, ff), FIT_TOLERANCE)
                if away is None:
                    away = bool(turned(Vx, new_v, f).any())
                if not away and not off(Vx, new_v, f):
                    break
            else:
                skipped += 1
                continue
        done.append(frozenset(lp))
        fills.append(np.where(f >= n_v, f + n_new, f))
        news.append(np.concatenate([extra, new_v]))
        n_new += len(extra) + len(new_v)
    if not fills:
        return None
    fill = np.concatenate(fills)
    new_v = np.concatenate(news)
    k = max(mesh.faces.shape[1], 3)
    base = np.pad(mesh.faces[target if with_target else target[:0]], ((0, 0), (0, k - mesh.faces.shape[1])),
                  constant_values=-1)
    fill = np.pad(fill, ((0, 0), (0, k - 3)), constant_values=-1)
    return Patch(new_v, np.concatenate([base, fill]), name,
                 {"filled_loops": len(fills), "left_open": skipped, "fill_faces": int(len(fill)), "loops": done,
                  "new_vertices": int(len(new_v)), "projection": projection if reference is not None else "none"})


def refill_candidates(mesh: PolyMesh, target: np.ndarray, reference, gap: float = GateConfig.reference_gap,
                      max_off: float = GateConfig.max_off_reference,
                      facing_radius: float = GateConfig.facing_radius) -> list[Patch]:
    """The region rebuilt (ours, the pipeline's classical stand-in where MeshFIM's patches
    fail): the target removed, the loop it leaves filled (Liepa), refined and moved onto the
    reference as for a hole (`fill_candidates`, the same three projections).  For a region
    with nothing to fill and nothing to flip back: a crumpled earlier fill, a patch of faces
    the facing test cannot judge.  Only an interior region: a target that reaches the
    mesh's open edges leaves no closed loop of its own, and gets no candidate."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    _, fo = open_half_edges(mesh)
    if np.isin(fo, target).any():
        return []
    keep = np.ones(mesh.n_faces, bool)
    keep[target] = False
    tris, loops = fill_new_openings(mesh, PolyMesh(mesh.vertices, mesh.faces[keep]), reference)
    if not tris:
        return []
    found = [(t, lp, np.zeros((0, 3))) for t, lp in zip(tris, loops)]
    out = []
    for how in PROJECTIONS:
        p = _fill(mesh, target, found, reference, how, gap, max_off, facing_radius, with_target=False,
                  name="refill")
        if p is not None and p.info["left_open"] == 0:
            out.append(p)
    return out


def fill_region(mesh: PolyMesh, target: np.ndarray) -> Patch | None:
    """Remove the target and fill the loops it leaves (edges it shared with the rest)."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    keep = np.ones(mesh.n_faces, bool)
    keep[target] = False
    rest = PolyMesh(mesh.vertices, mesh.faces[keep])
    tris, _ = fill_new_openings(mesh, rest)      # the exposed rim
    if not tris:
        return None
    fill = np.concatenate(tris)
    return Patch(np.zeros((0, 3)), fill, "liepa-region", {"fill_faces": int(len(fill))})
