"""Liepa's programme (Liepa 2003, "Filling holes in meshes"): a boundary loop triangulated by
dynamic programming over its vertices, minimizing first the largest dihedral angle (between
the new triangles and with the mesh faces along the loop), then the area.  No vertex is
added, so the fill is welded exactly to the loop.

Ours: with a reference, the fill's distance from it (its chords', and for short loops each
triangle's, with the gate's facing test) is minimized before the angle.  The loops come from
repair/holes.py; the fills that use them (the `liepa` and `refill` repairers, the editing
baseline) are in repair/fill.py.
"""
from __future__ import annotations

import itertools

import numpy as np

from polymesh import PolyMesh
from polymesh.facing import inverted_faces

from .fit import FIT_TOLERANCE

_CHORD_T = np.array([0.25, 0.5, 0.75])    # where a fill chord is checked against the reference
# loops up to this long have every candidate triangle judged by itself (O(n^3) triangles): by
# the gate's facing test (a fill with a triangle turned away from the reference loses to one
# without) and by its centre's distance from the reference (with the chords')
TURN_LOOP = 80


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1)


def triangulate_loop(P: np.ndarray, adj: np.ndarray | None = None, taken: np.ndarray | None = None,
                     reference=None, facing_radius: float | None = None) -> np.ndarray:
    """Liepa's DP on a polygon P (n, 3) in fill orientation; adj[i] is the normal of the mesh
    face across edge (i, i+1); taken (k, 2), pairs of polygon positions already joined by a
    mesh edge, which no chord of the fill may use (it would make that edge non-manifold),
    unless no fill avoids them all.  With a `reference` (ours), the fill's largest chord
    distance from it, in steps of FIT_TOLERANCE, is minimized first: a chord through the air
    across a band-shaped hole or a fold loses to chords along the surface; for short loops
    each triangle is judged by the gate's facing test at `facing_radius`.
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
        bad = inverted_faces(PolyMesh(P, np.stack([ii, mm, kk], 1)), reference, facing_radius)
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
        return triangulate_loop(P, adj, reference=reference, facing_radius=facing_radius)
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
