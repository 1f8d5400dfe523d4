"""Alg. 2, damage-region extraction: broken-point clusters -> (target, context) face groups.

Each cluster's points are mapped to their nearest faces (the seeds); seeds that are not
face-connected are linked by shortest paths on the face-adjacency graph; the target is the
seeds grown by w_B rings and the context the w_ctx rings around it.  Groups whose target or
context overlap are merged (union-find) and re-linked, so every output target is one
connected patch and the groups are pairwise disjoint.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from configs import RegionConfig
from polymesh import PolyMesh
from polymesh.proximity import closest_points_on_triangles
from polymesh import graph
from polymesh.triangulate import triangle_normals, triangulate


@dataclass
class DamageGroup:
    target: np.ndarray    # sorted face ids, one connected patch
    context: np.ndarray   # sorted face ids, w_ctx rings around the target

    def to_json(self) -> dict:
        return {"target_faces": self.target.tolist(), "context_faces": self.context.tolist()}


def nearest_faces(mesh: PolyMesh, points: np.ndarray, k: int = 16, normals: np.ndarray | None = None,
                  same_side: np.ndarray | None = None) -> np.ndarray:
    """The polygon face nearest to each point: exact point-triangle distances over the k
    triangles with the nearest centroids.  Where `same_side` is set, only faces whose normal
    agrees with the point's (reference) normal count, when there is one among the k: a point
    on a hole in a thin plate belongs to the hole's rim, not to the plate's other side."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tris, face_of = triangulate(mesh)
    v = mesh.vertices
    tree = mesh.cached("centroid_tree", lambda: cKDTree(v[tris].mean(axis=1)))
    k = min(k, len(tris))
    _, cand = tree.query(points, k=k)
    cand = cand.reshape(len(points), k)
    flat = cand.reshape(-1)
    rep = np.repeat(points, k, axis=0)
    cp = closest_points_on_triangles(rep, v[tris[flat, 0]], v[tris[flat, 1]], v[tris[flat, 2]])
    dist = np.linalg.norm(cp - rep, axis=1).reshape(len(points), k)
    if normals is not None and same_side is not None and same_side.any():
        agree = np.einsum("ikj,ij->ik", triangle_normals(mesh)[cand], normals) > 0
        use = same_side & agree.any(axis=1)
        dist = np.where(use[:, None] & ~agree, np.inf, dist)
    best = cand[np.arange(len(points)), np.argmin(dist, axis=1)]
    return face_of[best]


def link_seeds(mesh: PolyMesh, seeds: np.ndarray) -> list[np.ndarray]:
    """Join seed components by shortest face paths; seeds in different mesh components
    cannot be joined and come back as separate connected sets."""
    comps = graph.connected_components(mesh, seeds)
    linked = []
    while comps:
        cur = comps.pop(0)
        while comps:
            others = np.concatenate(comps)
            path = graph.shortest_path(mesh, cur, others)
            if path is None:
                break
            end = path[-1]
            j = next(i for i, c in enumerate(comps) if end in c)
            cur = np.union1d(np.union1d(cur, path), comps.pop(j))
        linked.append(np.sort(cur))
        # components unreachable from `cur` stay in `comps` and start their own set
    return linked


def _context(mesh: PolyMesh, target: np.ndarray, w_ctx: int) -> np.ndarray:
    return np.setdiff1d(graph.grow(mesh, target, w_ctx), target)


class _UnionFind:
    def __init__(self, n):
        self.parent = list(range(n))

    def find(self, i):
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def union(self, i, j):
        self.parent[self.find(i)] = self.find(j)


def merge_groups(mesh: PolyMesh, targets: list[np.ndarray], cfg: RegionConfig) -> list[DamageGroup]:
    """Merge groups whose target or context overlap until all are disjoint and connected."""
    n_faces = mesh.n_faces
    while True:
        groups = [DamageGroup(t, _context(mesh, t, cfg.w_ctx)) for t in targets]
        owner = np.full(n_faces, -1, dtype=np.int64)
        uf = _UnionFind(len(groups))
        for i, g in enumerate(groups):
            faces = np.concatenate([g.target, g.context])
            for j in np.unique(owner[faces][owner[faces] >= 0]):
                uf.union(i, int(j))
            owner[faces] = i
        roots = {}
        for i in range(len(groups)):
            roots.setdefault(uf.find(i), []).append(i)
        if len(roots) == len(groups):
            return sorted(groups, key=lambda g: int(g.target[0]))
        merged = []
        for members in roots.values():
            t = np.unique(np.concatenate([targets[i] for i in members]))
            merged.extend(link_seeds(mesh, t))
        targets = merged


def seen_inverted(mesh: PolyMesh, clusters, min_points: int = 10) -> np.ndarray:
    """Face ids that the broken points of Alg. 1 say are turned away from the reference (ours):
    the points (not on a hole) mapped to their nearest faces, where at least `min_points` of
    them, and more than twice as many as the rest, carry a reference normal opposite to the
    face's.  This is the detector's own evidence, for faces where the facing test cannot tell
    (the reference is two-sided there); the gate and the next round's detection judge a flip."""
    against = np.zeros(mesh.n_faces)
    agree = np.zeros(mesh.n_faces)
    normals = mesh.face_normals()
    for c in clusters:
        if isinstance(c, np.ndarray) or c.normals is None or c.source != "raster":
            continue
        use = np.ones(len(c.points), bool) if c.hole is None else ~c.hole
        if not use.any():
            continue
        f = nearest_faces(mesh, c.points[use])
        opposed = np.einsum("ij,ij->i", normals[f], c.normals[use]) < 0
        w = c.weights[use]
        against += np.bincount(f[opposed], w[opposed], minlength=mesh.n_faces)
        agree += np.bincount(f[~opposed], w[~opposed], minlength=mesh.n_faces)
    return np.flatnonzero((against >= min_points) & (against > 2 * agree))


def enclose(mesh: PolyMesh, target: np.ndarray) -> np.ndarray:
    """The target plus every face whose edges all border it (ours): removing the target
    would leave such a face hanging by its corners, its outline open, where no fill of the
    target's rim can reach it.  So would a piece whose edges each border the target or are
    open, every vertex of it on the target, and whose open edges run round cracks between it
    and the target only (a fragment an earlier fill left beside its crack; not a face at the
    mesh's outline)."""
    he, face_of = graph.directed_edges(mesh)
    _, inv, counts = graph.edge_groups(mesh)
    target = np.asarray(target, dtype=np.int64)
    n_he = np.bincount(face_of, minlength=mesh.n_faces)
    for _ in range(3):
        inside = np.zeros(mesh.n_faces, bool)
        inside[target] = True
        in_count = np.bincount(inv[inside[face_of]], minlength=len(counts))
        border = (counts[inv] == 2) & (in_count[inv] == 1) & ~inside[face_of]   # the other face is in it
        n_border = np.bincount(face_of[border], minlength=mesh.n_faces)
        add = np.flatnonzero(~inside & (n_he > 0) & (n_border == n_he))
        if not len(add):
            break
        target = np.union1d(target, add)
    inside = np.zeros(mesh.n_faces, bool)
    inside[target] = True
    on = np.zeros(mesh.n_vertices + 1, bool)
    tf = mesh.faces[target]
    on[tf[tf >= 0]] = True
    on[-1] = True                                  # a padded corner (a triangle among quads)
    f = mesh.faces
    cand = ~inside & (n_he > 0) & on[np.where(f >= 0, f, mesh.n_vertices)].all(1)
    if cand.any():
        # per undirected edge: used by a face outside the target that is no candidate?
        other = np.bincount(inv, ~inside[face_of] & ~cand[face_of], minlength=len(counts)) > 0
        ohe, ofo = graph.open_half_edges(mesh)
        cycles = None
        for piece in graph.connected_components(mesh, np.flatnonzero(cand)):
            in_piece = np.zeros(mesh.n_faces, bool)
            in_piece[piece] = True
            if other[inv[in_piece[face_of]]].any():
                continue
            if in_piece[ofo].any():
                cycles = graph.rim_cycles(mesh, ohe) if cycles is None else cycles
                through = [e for _, e in cycles if in_piece[ofo[e]].any()]
                if not through or not all((inside | in_piece)[ofo[e]].all() for e in through):
                    continue
            target = np.union1d(target, piece)
    return target


def extract_regions(mesh: PolyMesh, clusters, cfg: RegionConfig = RegionConfig()) -> list[DamageGroup]:
    """Alg. 2.  `clusters` are detection Clusters, or plain point sets (n, 3), in the frame
    of `mesh`."""
    targets = []
    for c in clusters:
        if isinstance(c, np.ndarray):
            seeds = nearest_faces(mesh, c)
        else:
            seeds = nearest_faces(mesh, c.points, normals=c.normals, same_side=c.hole)
        for linked in link_seeds(mesh, np.unique(seeds)):
            targets.append(enclose(mesh, graph.grow(mesh, linked, cfg.w_B)))
    if not targets:
        return []
    return merge_groups(mesh, targets, cfg)
